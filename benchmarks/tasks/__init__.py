"""Tasks: the built-in dialgrid, real DialFRED data, and any a plugin registers.

>>> from benchmarks.tasks import create_task
>>> create_task("dialgrid").presets
('quick', 'quick-template', 'quick-large-unseen', 'standard', 'tiny')
"""

from mat.shared import lazy

__getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)
