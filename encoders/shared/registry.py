"""One registry class for everything plugins register: encoders, tasks, policy variants, presets.

A `Registry` is a kind of thing ("encoder"), the hook plugins implement to hand theirs over
(`register_encoders(register)`), the module holding that hook's spec, the entry-point group
third parties declare and the built-in plugins. Its hook spec is added to the one plugin
manager the first time the registry is read, not when a module is imported. Each plugin's
`register(name, value, description=..., **info)` goes through the same checks: a name taken
twice names both plugins; a `check` the registry was given validates each registration. A
plugin that raises or registers wrongly is reported (with its distribution) and skipped, and
the others still register; a built-in never yields to a third party's name. Reading
an unknown name suggests close matches and lists every name.

>>> from encoders.create import ENCODERS
>>> entry = ENCODERS.get("tiny-resnet")
>>> entry.plugin, entry.modality
('encoders.resnet', 'image')
"""

from __future__ import annotations

import difflib
import fnmatch
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from encoders.shared import plugins


class RegistrationError(ValueError):
    """A plugin registered something wrongly (a name taken twice, a bad value)."""


class UnknownNameError(KeyError):
    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass(frozen=True)
class Entry:
    """One registration; the extra keywords it was registered with read as attributes too."""

    name: str
    value: Any  # a factory (encoders, tasks), a table of overrides (variants), a preset
    description: str
    plugin: str  # the plugin that registered it
    distribution: str | None  # the installed distribution it came from, if any
    info: Mapping[str, Any] = field(default_factory=dict)  # e.g. modality, label, paper

    def __getattr__(self, key: str) -> Any:
        info = self.__dict__.get("info", {})
        if key in info:
            return info[key]
        raise AttributeError(f"{type(self).__name__} {self.name!r} has no {key!r}")


class Registry:
    """Names -> entries, filled by the plugins that implement `hook`.

    Plugins implement `register_<plural>(register)` (its spec in the module `hookspecs`) and
    third parties declare them in the entry-point group `dialmat.<plural>`; `defaults` are the
    built-in plugins (module names). `errors`: the registry's own (registration, unknown name)
    error classes. `info` gives the other registration keywords and their defaults (any other
    keyword is refused); `check`
    validates each entry and raises ValueError or TypeError naming what is wrong
    (`require_callable` for registries of factories).
    """

    def __init__(
        self,
        kind: str,
        plural: str,
        hookspecs: str,
        defaults: tuple[str, ...] = (),
        *,
        check: Callable[[Entry], None] | None = None,
        info: Mapping[str, Any] | None = None,
        errors: tuple[type[RegistrationError], type[UnknownNameError]] = (
            RegistrationError,
            UnknownNameError,
        ),
    ) -> None:
        self.kind, self.hookspecs, self.defaults = kind, hookspecs, defaults
        # One convention for every kind: hook register_<plural>, entry points dialmat.<plural>.
        self.hook, self.group = f"register_{plural}", f"dialmat.{plural}"
        self.check, self.info = check, dict(info or {})
        self.registration_error, self.unknown_error = errors

    def entries(self, pattern: str | None = None) -> list[Entry]:
        """The entries whose names match the fnmatch `pattern`, in registration order."""
        found = self._collect()
        return [e for n, e in found.items() if pattern is None or fnmatch.fnmatchcase(n, pattern)]

    def by_name(self, pattern: str | None = None) -> list[Entry]:
        """The entries whose names match `pattern`, sorted by name (as listings show them)."""
        return sorted(self.entries(pattern), key=lambda e: e.name)

    def names(self, pattern: str | None = None) -> list[str]:
        """Registered names, sorted."""
        return [e.name for e in self.by_name(pattern)]

    def get(self, name: str) -> Entry:
        found = self._collect()
        if name not in found:
            raise self.unknown_error(unknown_name(self.kind, name, found))
        return found[name]

    def _collect(self) -> dict[str, Entry]:
        plugins.add_hookspecs(importlib.import_module(self.hookspecs), self.group, self.defaults)
        found: dict[str, Entry] = {}

        def make_register(plugin: str, dist: str | None):
            def register(name: str, value: Any, *, description: str = "", **info: Any) -> None:
                if name in found:
                    first = found[name].plugin
                    clash = (
                        f"{self.kind} {name!r} is registered twice: by plugin {first!r} and by "
                        f"plugin {plugin!r}; rename one of them"
                    )
                    # A third party yields to a built-in whichever registered first (pluggy
                    # calls the plugins registered last first); else the second one yields.
                    if plugins.must_load(plugin) and not plugins.must_load(first):
                        self._refuse(first, clash)
                        del found[name]
                    else:
                        return self._refuse(plugin, clash)
                unknown = sorted(set(info) - set(self.info))
                if unknown:
                    return self._refuse(
                        plugin,
                        f"plugin {plugin!r} registers {self.kind} {name!r} with unknown keyword "
                        f"{', '.join(unknown)}; valid: {', '.join(['description', *self.info])}",
                    )
                entry = Entry(name, value, description, plugin, dist, {**self.info, **info})
                if self.check is not None:
                    try:
                        self.check(entry)
                    except (ValueError, TypeError, KeyError) as exc:
                        message = exc.args[0] if isinstance(exc, KeyError) else exc
                        return self._refuse(
                            plugin,
                            f"plugin {plugin!r} registers {self.kind} {name!r} wrongly: {message}",
                        )
                found[name] = entry

            return register

        plugins.call_register_hook(self.hook, make_register, self.registration_error)
        return found

    def _refuse(self, plugin: str, message: str) -> None:
        """A registration refused: the plugin's name is skipped with a warning, and the rest
        work; an error if the plugin must load (a built-in, or one DIALMAT_LOAD_PLUGINS names)."""
        if plugins.must_load(plugin):
            raise self.registration_error(message)
        plugins.report(f"{message} (skipped)")


def require_callable(entry: Entry) -> None:
    """The check of a registry of factories: the value must build the thing when called."""
    if not callable(entry.value):
        raise TypeError(f"its factory must be callable, got {entry.value!r}")


def unknown_name(kind: str, name: str, names) -> str:
    """lm-eval's message: "Unknown task 'x'. Did you mean: y? Available: ..."."""
    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    return f"Unknown {kind} {name!r}.{hint} Available: {', '.join(sorted(names))}"
