"""The one pluggy plugin manager of dialmat: built-ins and entry points, loaded lazily, and the
source it offers each `mat.shared.registry.Registry` (encoders, methods, tasks, policy variants,
presets, kinds of run).

A registry's `PluginSource(plural, hookspecs, defaults)` adds its hook spec
(`register_<plural>`, in the module `hookspecs`), its entry-point group (`dialmat.<plural>`) and
its built-in plugins here the first time the registry is read; built-ins are registered through
the same hook as third-party plugins. Loading happens on first use, once per new group.
Environment switches (as pytest and llm have):

- `DIALMAT_DISABLE_PLUGIN_AUTOLOAD=1`: load no entry-point plugins (built-ins still load);
- `DIALMAT_LOAD_PLUGINS=a,b`: load only the entry-point plugins named a and b ('' for none).

A plugin that fails to import, raises in its hook, or registers wrongly (a name taken, a bad
value) is reported by plugin and distribution name, with its error, and skipped; the others
still load. `plugin_errors()` lists the failures. A built-in's failure, or that of a plugin
`DIALMAT_LOAD_PLUGINS` names, is an error instead; and those plugins register first, so a
built-in never yields its name to a third party's.

This is `encoders`' because `encoders` is the lowest package that may use pluggy (`mat` needs
torch alone); it imports no torch.

>>> from encoders.create import ENCODERS
>>> source = ENCODERS.sources[0]
>>> source.hook, source.group
('register_encoders', 'dialmat.encoders')
>>> entry = ENCODERS.get("tiny-resnet")
>>> entry.plugin, entry.modality
('encoders.resnet', 'image')
"""

from __future__ import annotations

import functools
import importlib
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from types import ModuleType
from typing import Any

import pluggy

from mat.shared.registry import Register, RegistrationError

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
            _register(pm, name, functools.partial(importlib.import_module, name), None)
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


def _register(pm: PluginManager, name: str, load: Callable[[], Any], dist: str | None) -> None:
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


@dataclass(frozen=True)
class PluginSource:
    """A registry's source: every plugin's `register_<plural>(register)` hook, whose spec is in
    the module `hookspecs`, third parties' declared in the entry-point group `dialmat.<plural>`;
    `defaults` are the built-in plugins (module names)."""

    plural: str
    hookspecs: str
    defaults: tuple[str, ...] = ()

    @property
    def hook(self) -> str:
        return f"register_{self.plural}"

    @property
    def group(self) -> str:
        return f"dialmat.{self.plural}"

    def __call__(self, register: Register) -> None:
        """Hand each plugin's hook its own `register`; a plugin that raises, or registers
        wrongly, is reported and skipped, unless it must load (then the error propagates)."""
        add_hookspecs(importlib.import_module(self.hookspecs), self.group, self.defaults)
        load_plugins()
        pm = plugin_manager()
        impls = getattr(pm.hook, self.hook).get_hookimpls()
        named = [(pm.get_name(impl.plugin) or repr(impl.plugin), impl) for impl in impls]
        # Those that must load first (a stable sort): a built-in never yields to a third party.
        for plugin_name, impl in sorted(named, key=lambda pair: not must_load(pair[0])):
            dist = pm.distributions.get(plugin_name)
            try:
                impl.function(_register_of(register, plugin_name, dist))
            except RegistrationError:  # refused, and the plugin must load: an error
                raise
            except Exception as exc:  # report the plugin, keep the others
                where = f" from distribution {dist!r}" if dist else ""
                report(
                    f"dialmat plugin {plugin_name!r}{where} failed in {self.hook}: "
                    f"{type(exc).__name__}: {exc}"
                )


def _register_of(register: Register, plugin: str, dist: str | None) -> Callable[..., None]:
    """The `register(name, value, description=..., **info)` one plugin's hook is handed."""

    def plugin_register(name: str, value: Any, *, description: str = "", **info: Any) -> None:
        try:
            register(name, value, description=description, plugin=plugin, distribution=dist, **info)
        except RegistrationError as exc:
            if must_load(plugin):
                raise
            report(f"{exc} (skipped)")

    return plugin_register
