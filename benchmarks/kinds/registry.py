"""Kinds of run by name, filled by plugins through `register_kinds(register)`.

The built-ins (`embodied`: dialgrid's policies; `text`: a pretrained language model fine-tuned
through the Hugging Face Trainer) are plugins too; a third party adds one from an installed
distribution's `dialmat.kinds` entry point.

>>> get_kind("embodied").unit, get_kind("text").unit
('episode', 'example')
"""

from __future__ import annotations

from typing import Any

from benchmarks.kinds.base import RunKind
from encoders.plugins import PluginSource
from mat.shared.registry import Entry, RegistrationError, Registry, UnknownNameError

DEFAULT = "embodied"  # a preset's kind unless it says, and a results.json's that does not


class KindRegistrationError(RegistrationError):
    """A plugin registered a kind wrongly (a name taken twice, not a RunKind)."""


class UnknownKindError(UnknownNameError):
    pass


def _check(entry: Entry) -> None:
    if not isinstance(entry.value, RunKind):
        raise TypeError(f"a kind must be a benchmarks.kinds.RunKind instance, got {entry.value!r}")


KINDS = Registry(
    "kind",
    sources=[
        PluginSource(
            "kinds",
            "benchmarks.kinds.hookspecs",
            ("benchmarks.kinds.embodied", "benchmarks.kinds.text"),
        )
    ],
    check=_check,
    errors=(KindRegistrationError, UnknownKindError),
)


def get_kind(name: str) -> RunKind:
    """The registered kind of run `name`.

    Args:
        name: a registered kind's name, e.g. "embodied".
    """
    return KINDS.get(name).value


def kind_of(results: dict[str, Any]) -> RunKind:
    """The kind of run a results.json holds (one from before kinds: embodied).

    Args:
        results: an ablation's results, as in results.json.
    """
    return get_kind(results.get("kind", DEFAULT))
