"""Typed config trees: overrides merged in at any depth, and configs rebuilt from their JSON.

Every config of a run is a frozen dataclass whose fields are plain values, tuples or more
frozen dataclasses. `apply` merges a nested mapping of overrides into one: a mapping given
for a dataclass field merges into that field's value (its other fields are kept), anything
else replaces the value after a type check against the field's annotation. Keys may be dotted
(`{"mat.txt.eps": 0.3}` is `{"mat": {"txt": {"eps": 0.3}}}`), and a dataclass may name fields
that a key it does not have falls through to (`BROADCAST`): `MatConfig`'s `{"eps": 0.3}` sets
the radius of all four sites. Errors name the full dotted path, the expected type or the valid
keys, with close matches.

>>> from mat import MomentConfig
>>> cfg = apply(MomentConfig(eps=0.3, step_size=0.3), {"eps": 0.5})
>>> cfg.eps, cfg.step_size
(0.5, 0.3)
>>> from_data(MomentConfig, to_data(cfg)) == cfg
True
>>> parse_assignments(["train.epochs=4", "policy.mat.txt.eps=0.3"])
{'train': {'epochs': 4}, 'policy': {'mat': {'txt': {'eps': 0.3}}}}
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any


class ConfigError(ValueError):
    """An override or a saved config that does not fit the config tree (path, type, value)."""


def apply(config: Any, overrides: Mapping[str, Any], path: str = "") -> Any:
    """`config` (a dataclass instance) with the nested, possibly dotted, `overrides` merged in.

    A key for every site (`BROADCAST`) is applied before the sites' own keys, so a site's own
    value wins whatever the order they were written in.
    """
    if not overrides:
        return config
    hints = _hints(type(config))
    changes: dict[str, Any] = {}
    items = sorted(_nest(overrides, path).items(), key=lambda kv: kv[0] in hints)
    for key, value in items:
        where = _join(path, key)
        if key not in hints:
            targets = _broadcast_targets(type(config), key)
            if not targets:
                raise ConfigError(_unknown(where, key, _valid_keys(type(config))))
            try:
                for target in targets:  # a field of every site: set it on each of them
                    current = changes.get(target, getattr(config, target))
                    changes[target] = apply(current, {key: value}, _join(path, target))
            except ConfigError as exc:
                raise ConfigError(f"{where} (every site): {exc}") from None
            continue
        current = changes.get(key, getattr(config, key))
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            changes[key] = apply(current, value, where)
        elif _row_keys(hints[key]) and isinstance(value, Mapping):
            changes[key] = _merge_rows(current, value, hints[key], where)
        else:
            changes[key] = coerce(value, hints[key], where)
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path or type(config).__name__}: {exc}") from None


def check_keys(cls: type, overrides: Mapping[str, Any], path: str = "") -> None:
    """Every key of `overrides` is a field of the `cls` tree and every value has its type.

    What a table of overrides (a variant, a preset) can be checked for on its own, before it
    is known what it will be applied over; the values together are checked by `apply`.
    """
    hints = _hints(cls)
    for key, value in _nest(overrides, path).items():
        where = _join(path, key)
        if key not in hints:
            targets = _broadcast_targets(cls, key)
            if not targets:
                raise ConfigError(_unknown(where, key, _valid_keys(cls)))
            check_keys(hints[targets[0]], {key: value}, path)
        elif dataclasses.is_dataclass(hints[key]) and isinstance(value, Mapping):
            check_keys(hints[key], value, where)
        elif _row_keys(hints[key]) and isinstance(value, Mapping):
            _merge_rows((), value, hints[key], where)
        else:
            coerce(value, hints[key], where)


def differences(a: Any, b: Any, path: str = "") -> list[str]:
    """The dotted paths where two JSON trees (`to_data` of two configs) differ.

    >>> differences({"train": {"epochs": 3, "lr": 0.1}}, {"train": {"epochs": 4, "lr": 0.1}})
    ['train.epochs']
    """
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for key in sorted(set(a) | set(b)):
            out += differences(a.get(key), b.get(key), _join(path, key))
        return out
    return [] if a == b else [path]


def from_data(cls: type, data: Any, path: str = "") -> Any:
    """The `cls` instance that `to_data` wrote (JSON lists become tuples, dicts dataclasses).

    A key the class has no field for is an error, naming it; a missing one takes the default.
    """
    return coerce(data, cls, path)


def to_data(config: Any) -> Any:
    """Plain JSON-ready data of a config tree (dataclasses -> dicts, tuples -> lists)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: to_data(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [to_data(v) for v in config]
    if isinstance(config, Mapping):
        return {k: to_data(v) for k, v in config.items()}
    return config


def coerce(value: Any, hint: Any, path: str) -> Any:
    """`value` as the annotation `hint` wants it, or a `ConfigError` naming `path`."""
    if hint is Any:
        return _frozen(value)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return coerce(value, arm, path)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0]
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(_wrong(path or "config", hint.__name__ + " (a JSON object)", value))
        hints = _hints(hint)
        unknown = [k for k in value if k not in hints]
        if unknown:
            raise ConfigError(_unknown(_join(path, unknown[0]), unknown[0], hints))
        fields = {k: coerce(v, hints[k], _join(path, k)) for k, v in value.items()}
        try:
            return hint(**fields)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{path or hint.__name__}: {exc}") from None
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(_wrong(path, _name(hint), value))
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(_wrong(path, _name(hint), value))
        return tuple(coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(_wrong(path, "float", value))
        return float(value)
    if hint in (int, str, bool):
        if isinstance(value, bool) != (hint is bool) or not isinstance(value, hint):
            raise ConfigError(_wrong(path, hint.__name__, value))
        return value
    return value


def parse_assignments(pairs: Iterable[str]) -> dict[str, Any]:
    """`--set` arguments (`a.b.c=VALUE`) as one nested mapping; VALUE is JSON or a bare word.

    A value that starts like JSON (`{`, `[`, `"`) must be valid JSON: the error says so.
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(
                f"--set wants KEY=VALUE with a dotted KEY (train.epochs=4), got {pair!r}"
            )
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            if text.strip()[:1] in ("{", "[", '"'):
                raise ConfigError(f"--set {key}: malformed JSON {text!r} ({exc})") from None
            value = text  # a bare word: policy.answers=pooled
        _merge_into(out, _nest({key: value}, ""))
    return out


def merge(*tables: Mapping[str, Any]) -> dict[str, Any]:
    """Nested override tables merged left to right (a later leaf wins; mappings merge).

    >>> merge({"train": {"epochs": 8, "lr": 1e-3}}, {"train.epochs": 3})
    {'train': {'epochs': 3, 'lr': 0.001}}
    """
    out: dict[str, Any] = {}
    for table in tables:
        _merge_into(out, _nest(table, ""))
    return out


def _nest(overrides: Mapping[str, Any], path: str) -> dict[str, Any]:
    """Dotted keys split into nested mappings, merged with the undotted ones."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"{path or 'config'}: override keys are field names, got {key!r}")
        head, _, rest = key.partition(".")
        _merge_into(out, {head: {rest: value} if rest else value})
    return {k: _nest(v, _join(path, k)) if _is_nested(v) else v for k, v in out.items()}


def _is_nested(value: Any) -> bool:
    return isinstance(value, Mapping) and any("." in str(k) for k in value)


def _merge_into(out: dict[str, Any], new: Mapping[str, Any]) -> None:
    for key, value in new.items():
        if isinstance(value, Mapping):  # copied, never shared: later merges write into it
            if not isinstance(out.get(key), dict):
                out[key] = {}
            _merge_into(out[key], value)
        else:
            out[key] = value


def _broadcast_targets(cls: type, key: str) -> list[str]:
    """The fields of `cls` that a key it does not have falls through to (see `BROADCAST`)."""
    hints = _hints(cls)
    return [f for f in getattr(cls, "BROADCAST", ()) if key in _hints(hints[f])]


def _valid_keys(cls: type) -> list[str]:
    """Its fields, and the keys of every site where it broadcasts."""
    hints = _hints(cls)
    extra = [k for f in getattr(cls, "BROADCAST", ())[:1] for k in _hints(hints[f])]
    return [*hints, *extra]


def _row_keys(hint: Any) -> int:
    """How many leading items key each row of a `tuple[tuple[key, ..., value], ...]` field
    (`encoders`: role -> name; `encoder_options`: role -> option -> value); 0 for others."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) is not tuple or len(args) != 2 or args[1] is not Ellipsis:
        return 0
    inner = typing.get_args(args[0])
    if typing.get_origin(args[0]) is not tuple or len(inner) < 2 or Ellipsis in inner:
        return 0
    return len(inner) - 1


def _merge_rows(rows: tuple, value: Mapping[str, Any], hint: Any, path: str) -> tuple:
    """Keyed rows with a nested mapping merged in: a row whose keys match takes the new value,
    others are kept, new ones are appended (`{"resnet": {"output_stride": 16}}`)."""
    keys = _row_keys(hint)
    table = {tuple(row[:keys]): row[keys] for row in rows}

    def leaves(node: Any, depth: int, where: str):
        if depth == keys:
            yield (), node
            return
        if not isinstance(node, Mapping):
            raise ConfigError(_wrong(where, f"{keys - depth} more level(s) of keys", node))
        for key, child in node.items():
            for rest, leaf in leaves(child, depth + 1, _join(where, str(key))):
                yield (key, *rest), leaf

    for key, leaf in leaves(value, 0, path):
        table[key] = leaf
    return coerce([[*key, leaf] for key, leaf in table.items()], hint, path)


_HINTS: dict[type, dict[str, Any]] = {}  # a class's annotations do not change; resolving is slow


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        names = {f.name for f in dataclasses.fields(cls)}
        _HINTS[cls] = {k: v for k, v in typing.get_type_hints(cls).items() if k in names}
    return _HINTS[cls]


def _frozen(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_frozen(v) for v in value)
    return value


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _unknown(where: str, key: str, valid: Iterable[str]) -> str:
    valid = sorted(valid)
    close = difflib.get_close_matches(key, valid, n=3, cutoff=0.6)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    return f"unknown config key {where!r}.{hint} Valid keys there: {', '.join(valid)}"


def _wrong(path: str, expected: str, value: Any) -> str:
    return f"{path} must be {expected}, got {value!r} ({type(value).__name__})"


def _name(hint: Any) -> str:
    return str(hint).replace("typing.", "")
