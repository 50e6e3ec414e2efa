"""The one registry class of dialmat (perturbation methods, encoders, tasks, policy variants,
presets, kinds of run) and the one wording of an unknown name, lm-eval's.

A `Registry` holds a kind of thing ("encoder"): the entries registered in this process
(`register`, e.g. mat's built-in methods) and those its *sources* hand over when it is read. A
source is a callable given a `register` function; the plugin manager (`encoders.plugins`) is
one, which calls each plugin's `register_<plural>(register)` hook. Every registration goes
through the same checks: the registry's `check`, the keywords it takes, and a name taken twice
(naming both registrants); a wrong one raises the registry's `RegistrationError`. What then
happens to a plugin that registers wrongly (reported and skipped, or an error) is the plugin
layer's policy, not the registry's. Reading an unknown name suggests close matches and lists
every name. The standard library alone: no torch, no pluggy.

>>> colours = Registry("colour", info={"hex": ""})
>>> colours.register("red", 1, description="warm", plugin="demo", hex="#f00")
>>> colours.get("red").hex, colours.names()
('#f00', ['red'])
>>> colours.get("rde")
Traceback (most recent call last):
...
mat.shared.registry.UnknownNameError: Unknown colour 'rde'. Did you mean: red? Available: red
"""

from __future__ import annotations

import copy
import difflib
import fnmatch
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any


class RegistrationError(ValueError):
    """Something registered wrongly (a name taken twice, an unknown keyword, a bad value)."""


class UnknownNameError(KeyError):
    """A name nothing registered; the message names close matches and every name."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass(frozen=True)
class Entry:
    """One registration; the extra keywords it was registered with read as attributes too."""

    name: str
    value: Any  # a factory (encoders, tasks, methods), a table of overrides (variants), a preset
    description: str
    plugin: str  # who registered it: a plugin's name, or e.g. "mat" for mat's built-ins
    distribution: str | None  # the installed distribution it came from, if any
    info: Mapping[str, Any] = field(default_factory=dict)  # e.g. modality, label, paper

    def __getattr__(self, key: str) -> Any:
        info = self.__dict__.get("info", {})
        if key in info:
            return info[key]
        raise AttributeError(f"{type(self).__name__} {self.name!r} has no {key!r}")


# What a source is handed: `register(name, value, description=..., plugin=..., **info)`, the
# registry's own `Registry.register`, adding to what that read collects.
Register = Callable[..., None]
Source = Callable[[Register], None]


class Registry:
    """Names -> entries of one `kind`: those `register`ed in this process, then those each of
    `sources` registers when the registry is read (asked again on every read).

    `info` gives the other registration keywords and their defaults (any other keyword is
    refused); `check` validates each entry and raises ValueError, TypeError or KeyError naming
    what is wrong (`require_callable` for registries of factories). `errors`: the registry's
    own (registration, unknown name) error classes; `entry`: the class of its entries.
    """

    def __init__(
        self,
        kind: str,
        *,
        check: Callable[[Entry], None] | None = None,
        info: Mapping[str, Any] | None = None,
        errors: tuple[type[RegistrationError], type[UnknownNameError]] = (
            RegistrationError,
            UnknownNameError,
        ),
        entry: type[Entry] = Entry,
        sources: Collection[Source] = (),
    ) -> None:
        self.kind, self.check, self.info, self.entry = kind, check, dict(info or {}), entry
        self.registration_error, self.unknown_error = errors
        self.sources: list[Source] = list(sources)
        self._held: dict[str, Entry] = {}

    def register(
        self,
        name: str,
        value: Any,
        *,
        description: str = "",
        plugin: str,
        distribution: str | None = None,
        **info: Any,
    ) -> None:
        """Add an entry for this process, through the checks every registration passes."""
        unknown = sorted(set(info) - set(self.info))
        if unknown:
            raise self.registration_error(
                f"plugin {plugin!r} registers {self.kind} {name!r} with unknown keyword "
                f"{', '.join(unknown)}; valid: {', '.join(['description', *self.info])}"
            )
        entry = self.entry(name, value, description, plugin, distribution, {**self.info, **info})
        if self.check is not None:
            try:
                self.check(entry)
            except (ValueError, TypeError, KeyError) as exc:
                message = exc.args[0] if isinstance(exc, KeyError) else exc
                raise self.registration_error(
                    f"plugin {plugin!r} registers {self.kind} {name!r} wrongly: {message}"
                ) from None
        if name in self._held:
            raise self.registration_error(
                f"{self.kind} {name!r} is registered twice: by plugin "
                f"{self._held[name].plugin!r} and by plugin {plugin!r}; rename one of them"
            )
        self._held[name] = entry

    def unregister(self, name: str) -> Entry:
        """Remove an entry `register` added (a source's come back on the next read)."""
        return self._held.pop(name)

    def add_source(self, source: Source) -> None:
        """Ask `source(register)` for more entries on every read (once, however often added)."""
        if source not in self.sources:
            self.sources.append(source)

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
        # The sources register into a copy, through the same `register` and its checks.
        reading = copy.copy(self)
        reading._held = dict(self._held)
        for source in self.sources:
            source(reading.register)
        return reading._held


def require_callable(entry: Entry) -> None:
    """The check of a registry of factories: the value must build the thing when called."""
    if not callable(entry.value):
        raise TypeError(f"its factory must be callable, got {entry.value!r}")


def unknown_name(kind: str, name: str, names: Collection[str]) -> str:
    """The one wording of an unknown name in dialmat, lm-eval's.

    >>> unknown_name("perturbation", "freelbb", ["freelb", "pgd"])
    "Unknown perturbation 'freelbb'. Did you mean: freelb? Available: freelb, pgd"
    """
    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    return f"Unknown {kind} {name!r}.{hint} Available: {', '.join(sorted(names))}"
