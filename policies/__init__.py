"""The reference policy: MAPer (the performer) and the Questioner, the variants (DialMAT, the
baseline, the paper's ablations), training with MAT, online episodes, and robust accuracy.

This package never sees a task: demonstrations come in as `Demo`s and environments are duck-typed
(see `policies.online`), so the built-in task, DialFRED or a user's own feed it alike. The exports
are listed once, in `policies/__init__.pyi`, and imported on first use (`mat.shared.lazy`).

>>> import policies
>>> policies.make_config("dialmat-mat-action").mat.sites
('act',)
>>> "baseline" in [v.name for v in policies.variant_infos()]
True
"""

from mat.shared import lazy

__getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)
