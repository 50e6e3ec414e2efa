"""Named variants of the policy: each a documented table of overrides over `PolicyConfig`.

The built-ins are the paper's Table 1 rows plus two more MAT ablations; they are registered
through the same `register_policies` hook a third party uses (entry-point group
`dialmat.policies`).

| variant | text | image | MAT sites |
| --- | --- | --- | --- |
| `baseline` | trainable word embeddings (E.T.) | ResNet | none |
| `dialmat-no-mat` | CLIP text + DeBERTa | CLIP image + ResNet | none |
| `dialmat-clip-text` | CLIP text | CLIP image + ResNet | txt, ans, img, act |
| `dialmat-mat-action` | CLIP text + DeBERTa | CLIP image + ResNet | act |
| `dialmat-mat-text` | CLIP text + DeBERTa | CLIP image + ResNet | txt, ans |
| `dialmat-mat-image` | CLIP text + DeBERTa | CLIP image + ResNet | img |
| `dialmat` | CLIP text + DeBERTa | CLIP image + ResNet | txt, ans, img, act |

>>> make_config("dialmat-mat-action").mat_sites
('act',)
>>> make_config("baseline").text
('words',)
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from typing import Any

from encoders.hookspecs import hookimpl
from encoders.plugins import add_hookspecs, call_register_hook, check_unique, unknown_name
from policies import hookspecs
from policies.config import PolicyConfig, replace

add_hookspecs(hookspecs, "dialmat.policies", ("policies.variants",))

PAPER_ROWS = (  # Table 1 of the paper, in its order, with its labels
    ("baseline", "Baseline"),
    ("dialmat-no-mat", "w/o MAT"),
    ("dialmat-clip-text", "CLIP text encoder"),
    ("dialmat-mat-action", "MAT for action"),
    ("dialmat", "DialMAT"),
)

BUILTIN = {
    "baseline": (
        {"text": ("words",), "image": ("resnet",), "mat_sites": ()},
        "DialFRED's performer: E.T. with trainable word embeddings and ResNet frames, no MAT",
    ),
    "dialmat-no-mat": ({"mat_sites": ()}, "DialMAT without MAT (the paper's 'w/o MAT')"),
    "dialmat-clip-text": (
        {"text": ("clip-text",)},
        "DialMAT with CLIP as the only text encoder (no DeBERTa)",
    ),
    "dialmat-mat-action": ({"mat_sites": ("act",)}, "DialMAT with MAT on h_act only"),
    "dialmat-mat-text": ({"mat_sites": ("txt", "ans")}, "DialMAT with MAT on h_txt and h_ans only"),
    "dialmat-mat-image": ({"mat_sites": ("img",)}, "DialMAT with MAT on h_img only"),
    "dialmat": ({}, "DialMAT: CLIP + DeBERTa text, CLIP + ResNet frames, MAT on all four inputs"),
}


@dataclass(frozen=True)
class VariantInfo:
    name: str
    overrides: dict[str, Any]
    description: str
    plugin: str
    distribution: str | None


class VariantRegistrationError(ValueError):
    """A plugin registered a variant wrongly (a name taken, an unknown config field)."""


class UnknownVariantError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@hookimpl
def register_policies(register):
    for name, (overrides, description) in BUILTIN.items():
        register(name, overrides, description=description)


def _collect() -> dict[str, VariantInfo]:
    found: dict[str, VariantInfo] = {}

    def make_register(plugin: str, dist: str | None):
        def register(name: str, overrides: dict[str, Any], *, description: str = "") -> None:
            check_unique(found, "policy variant", name, plugin, VariantRegistrationError)
            try:
                replace(PolicyConfig(), dict(overrides), f"variant {name!r}")
            except (KeyError, ValueError, TypeError) as exc:
                raise VariantRegistrationError(
                    f"plugin {plugin!r} registers variant {name!r} with bad overrides: {exc}"
                ) from None
            found[name] = VariantInfo(name, dict(overrides), description, plugin, dist)

        return register

    call_register_hook("register_policies", make_register, VariantRegistrationError)
    return found


def variant_infos(pattern: str | None = None) -> list[VariantInfo]:
    """Registrations whose names match the fnmatch `pattern`, sorted by name."""
    infos = _collect()
    return [infos[n] for n in sorted(infos) if pattern is None or fnmatch.fnmatchcase(n, pattern)]


def variant_info(name: str) -> VariantInfo:
    infos = _collect()
    if name not in infos:
        raise UnknownVariantError(unknown_name("policy variant", name, infos))
    return infos[name]


def make_config(name: str, base: PolicyConfig | None = None, **overrides: Any) -> PolicyConfig:
    """The variant's config: `base` (a preset's) with the variant's overrides, then `overrides`."""
    config = replace(base or PolicyConfig(), variant_info(name).overrides, f"variant {name!r}")
    return replace(config, overrides, "policy") if overrides else config
