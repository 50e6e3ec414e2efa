"""Perturbation methods from plugins: the plugin manager as a source of `mat`'s one registry.

`mat` needs torch alone, so it cannot read entry points through pluggy itself. This module adds
the hook `register_perturbations` (entry-point group `dialmat.perturbations`) to the one plugin
manager, and the plugin manager as a source of `mat.methods.METHODS`, so `mat.create_perturbation`
and `mat.list_perturbations` see the plugins' methods once this module is imported. It
re-exports those lookups (`get_method`, `create_perturbation`, `list_perturbations`), which is
how `policies` reaches them. A plugin module implements:

    import mat, encoders

    @encoders.hookimpl
    def register_perturbations(register):
        register("my-method", MyPerturbation, description="...")

where `MyPerturbation(module, *, seed, name, **options)` returns a `mat.Perturbation`. A name
that a built-in has, or that two plugins take, or a class with abstract methods left, is
reported naming the plugin and skipped, as a plugin that fails to import is
(`encoders.plugin_errors()`); the others still load.

>>> PLUGINS.hook, PLUGINS.group
('register_perturbations', 'dialmat.perturbations')
>>> PLUGINS in METHODS.sources, get_method("moment").source
(True, 'mat')
"""

from __future__ import annotations

from encoders.plugins import PluginSource, hookspec
from mat.methods import METHODS, create_perturbation, get_method, list_perturbations
from mat.shared.registry import Register

__all__ = ["create_perturbation", "get_method", "list_perturbations"]


@hookspec
def register_perturbations(register: Register) -> None:
    """Call register(name, factory, description=...) for each perturbation method; factory is
    called as factory(module, seed=..., name=..., **options) and returns a mat.Perturbation."""


PLUGINS = PluginSource("perturbations", "encoders.perturbations")
METHODS.add_source(PLUGINS)
