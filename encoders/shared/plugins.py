"""The one pluggy plugin manager of dialmat: built-ins and entry points, loaded lazily.

Each `encoders.shared.registry.Registry` (encoders, tasks, policy variants, presets) adds its
hook spec, its entry-point group (`dialmat.encoders`, ...) and its built-in plugins here the first
time it is read; built-ins are registered through the same hook as third-party plugins. Loading
happens on first use, once per new group. Environment switches (as pytest and llm have):

- `DIALMAT_DISABLE_PLUGIN_AUTOLOAD=1`: load no entry-point plugins (built-ins still load);
- `DIALMAT_LOAD_PLUGINS=a,b`: load only the entry-point plugins named a and b ('' for none).

A plugin that fails to import, raises in its hook, or registers wrongly (a name taken, a bad
value) is reported by plugin and distribution name, with its error, and skipped; the others
still load. `plugin_errors()` lists the failures. A built-in's failure, or that of a plugin
`DIALMAT_LOAD_PLUGINS` names, is an error instead.
"""

from __future__ import annotations

import importlib
import os
import warnings
from importlib import metadata
from types import ModuleType

import pluggy

PROJECT = "dialmat"

# The markers every dialmat hook is declared (`hookspec`) and implemented (`hookimpl`) with;
# `encoders.hookimpl`, `policies.hookimpl` and `benchmarks.hookimpl` are these.
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class PluginManager(pluggy.PluginManager):
    """pluggy's manager plus where each plugin came from and what failed to load."""

    def __init__(self) -> None:
        super().__init__(PROJECT)
        self.loaded = False
        self.distributions: dict[str, str] = {}  # plugin name -> distribution name
        self.errors: list[str] = []
        self.default_plugins: list[str] = []
        self.groups: list[str] = []
        self.spec_modules: set[str] = set()


_manager = PluginManager()


def plugin_manager() -> PluginManager:
    return _manager


def add_hookspecs(module: ModuleType, group: str, defaults: tuple[str, ...] = ()) -> None:
    """Add a package's hooks, its entry-point group and its built-ins (once; then a no-op)."""
    pm = plugin_manager()
    if module.__name__ in pm.spec_modules:
        return
    pm.spec_modules.add(module.__name__)
    pm.add_hookspecs(module)
    if group not in pm.groups:
        pm.groups.append(group)
    for name in defaults:
        if name not in pm.default_plugins:
            pm.default_plugins.append(name)
    pm.loaded = False  # load again, for the new group and built-ins


def load_plugins() -> None:
    """Register the built-ins and the entry-point plugins, once (idempotent)."""
    pm = plugin_manager()
    if pm.loaded:
        return
    pm.loaded = True
    for name in pm.default_plugins:
        if pm.get_plugin(name) is None:
            _register(pm, name, lambda name=name: importlib.import_module(name), None)
    if os.environ.get("DIALMAT_DISABLE_PLUGIN_AUTOLOAD"):
        return
    only = os.environ.get("DIALMAT_LOAD_PLUGINS")
    allowed = None if only is None else {n.strip() for n in only.split(",") if n.strip()}
    for group in pm.groups:
        for ep in metadata.entry_points(group=group):
            if allowed is not None and ep.name not in allowed:
                continue
            if pm.get_plugin(ep.name) is not None or pm.is_blocked(ep.name):
                continue
            dist = ep.dist.name if ep.dist is not None else None
            _register(pm, ep.name, ep.load, dist)


def _register(pm: PluginManager, name: str, load, dist: str | None) -> None:
    try:
        plugin = load()
    except Exception as exc:  # one broken plugin must not take the others down
        where = f" from distribution {dist!r}" if dist else ""
        report(f"Error importing dialmat plugin {name!r}{where}: {type(exc).__name__}: {exc}")
        return
    pm.register(plugin, name=name)
    if dist:
        pm.distributions[name] = dist


def report(message: str) -> None:
    """A plugin skipped (it failed to import, raised, or registered wrongly): a warning, once
    per message however often the registries are read, and a line of `plugin_errors()`."""
    pm = plugin_manager()
    if message not in pm.errors:
        pm.errors.append(message)
        warnings.warn(message, stacklevel=2)


def must_load(name: str) -> bool:
    """Whether a plugin's failure is an error rather than a warning: a built-in (a bug of
    dialmat's), or one that `DIALMAT_LOAD_PLUGINS` names (the user asked for it)."""
    only = os.environ.get("DIALMAT_LOAD_PLUGINS")
    asked = only is not None and name in {n.strip() for n in only.split(",")}
    return name in plugin_manager().default_plugins or asked


def plugin_errors() -> list[str]:
    """Messages for the plugins that failed to import or to register, in order."""
    load_plugins()
    return list(plugin_manager().errors)


def call_register_hook(hook: str, make_register, reraise: type[Exception]) -> None:
    """Call every plugin's `hook(register)`, with `make_register(plugin, distribution)` handing
    each its own `register`; a plugin that raises is reported and skipped (its `reraise`
    errors, which are the registering code's own, propagate)."""
    load_plugins()
    pm = plugin_manager()
    for impl in getattr(pm.hook, hook).get_hookimpls():
        plugin_name = pm.get_name(impl.plugin) or repr(impl.plugin)
        dist = pm.distributions.get(plugin_name)
        try:
            impl.function(make_register(plugin_name, dist))
        except reraise:
            raise
        except Exception as exc:  # report the plugin, keep the others
            where = f" from distribution {dist!r}" if dist else ""
            report(
                f"dialmat plugin {plugin_name!r}{where} failed in {hook}: "
                f"{type(exc).__name__}: {exc}"
            )
