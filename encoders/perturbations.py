"""Perturbation methods from plugins: the pluggy layer over `mat`'s registry.

`mat` needs torch alone, so it cannot read entry points through pluggy itself. This module adds
the registry of perturbation methods to the one plugin manager (hook `register_perturbations`,
entry-point group `dialmat.perturbations`) and hands `mat.registry` a source of the names plugins
register, so `mat.create_perturbation` and `mat.list_perturbations` see them once this module is
imported. It re-exports those lookups (`get_method`, `create_perturbation`, `list_perturbations`:
mat's one registry, with the plugins' methods in it), which is how `policies` reaches them. A
plugin module implements:

    import mat, encoders

    @encoders.hookimpl
    def register_perturbations(register):
        register("my-method", MyPerturbation, description="...")

where `MyPerturbation(module, *, seed, name, **config)` returns a `mat.Perturbation`. A name
that a built-in has, or that two plugins take, or a class with abstract methods left, is
reported naming the plugin and skipped, as a plugin that fails to import is
(`encoders.plugin_errors()`); the others still load.

The lookups are mat's: one registry, one error (with did-you-mean) for built-ins and plugins
alike. The pluggy layer's own registry, which holds the plugins' entries only, is private.

>>> _PLUGINS.hook, _PLUGINS.group
('register_perturbations', 'dialmat.perturbations')
>>> get_method("moment").source
'mat'
"""

from __future__ import annotations

import inspect

from encoders.shared.plugins import hookspec
from encoders.shared.registry import Entry, Registry, require_callable
from mat import registry as mat_registry
from mat.registry import create_perturbation, get_method, list_perturbations

__all__ = ["create_perturbation", "get_method", "list_perturbations"]


@hookspec
def register_perturbations(register):
    """Call register(name, factory, description=...) for each perturbation method; factory is
    called as factory(module, seed=..., name=..., **config) and returns a mat.Perturbation."""


def _check(entry: Entry) -> None:
    require_callable(entry)
    if entry.name in mat_registry.BUILTINS:
        raise ValueError(f"{entry.name!r} is a built-in method of mat; pick another name")
    missing = sorted(getattr(entry.value, "__abstractmethods__", ()))
    if inspect.isclass(entry.value) and missing:  # it would fail only when a run builds it
        raise TypeError(
            f"its class {entry.value.__name__} does not implement {', '.join(missing)} "
            "(mat.Perturbation's abstract methods)"
        )


_PLUGINS = Registry("perturbation", "perturbations", "encoders.perturbations", check=_check)


def _plugin_methods() -> dict[str, mat_registry.Method]:
    return {
        e.name: mat_registry.Method(e.name, e.value, e.description, source=e.plugin)
        for e in _PLUGINS.entries()
    }


mat_registry.add_source(_plugin_methods)
