"""Named variants of the policy: each a documented table of overrides over `PolicyConfig`.

The built-ins are the paper's Table 1 rows plus two more MAT ablations and two controls; they
are registered through the same `register_policies` hook a third party uses (entry-point group
`dialmat.policies`). A registration carries the variant's Table 1 label and, where the paper
has the row, its SR and PWSR; the built-ins register in the table's order. (dialmat-fgm sets
K=2, so under a preset that already runs K=2, such as quick, it is DialMAT itself.)

| variant | text | image | MAT sites |
| --- | --- | --- | --- |
| `baseline` | trainable word embeddings (E.T.) | ResNet | none |
| `dialmat-no-mat` | CLIP text + DeBERTa | CLIP image + ResNet | none |
| `dialmat-clip-text` | CLIP text | CLIP image + ResNet | txt, ans, img, act |
| `dialmat-mat-action` | CLIP text + DeBERTa | CLIP image + ResNet | act |
| `dialmat-mat-text` | CLIP text + DeBERTa | CLIP image + ResNet | txt, ans |
| `dialmat-mat-image` | CLIP text + DeBERTa | CLIP image + ResNet | img |
| `dialmat` | CLIP text + DeBERTa | CLIP image + ResNet | txt, ans, img, act |
| `dialmat-random` | as dialmat | as dialmat | all four, random directions (a control) |
| `dialmat-fgm` | as dialmat | as dialmat | all four, K=2: one update (a control) |
| `dialmat-freelb`, `-smart`, `-r3f`, `-neftune` | as dialmat | as dialmat | all four, that method |

>>> make_config("dialmat-mat-action").mat.sites
('act',)
>>> make_config("baseline").text
('words',)
>>> variant_info("dialmat").label, variant_info("dialmat").paper
('DialMAT', (0.39, 0.23))
"""

from __future__ import annotations

from typing import Any

from encoders.plugins import PluginSource
from mat.shared.registry import Entry, RegistrationError, Registry, UnknownNameError
from policies.config import PolicyConfig
from policies.hookspecs import hookimpl
from policies.overrides import apply, check_keys

NO_MAT = {"mat": {"sites": ()}}
# name, overrides, Table 1 label, the paper's (SR, PWSR) or None, description
BUILTIN: tuple[tuple[str, dict[str, Any], str, tuple[float, float] | None, str], ...] = (
    (
        "baseline",
        {"text": ("words",), "image": ("resnet",), **NO_MAT},
        "Baseline",
        (0.31, 0.19),
        "DialFRED's performer: E.T. with trainable word embeddings and ResNet frames, no MAT",
    ),
    ("dialmat-no-mat", NO_MAT, "w/o MAT", (0.34, 0.20), "DialMAT without MAT"),
    (
        "dialmat-clip-text",
        {"text": ("clip-text",)},
        "CLIP text encoder",
        (0.35, 0.22),
        "DialMAT with CLIP as the only text encoder (no DeBERTa)",
    ),
    (
        "dialmat-mat-action",
        {"mat": {"sites": ("act",)}},
        "MAT for action",
        (0.36, 0.21),
        "DialMAT with MAT on h_act only",
    ),
    (
        "dialmat-mat-text",
        {"mat": {"sites": ("txt", "ans")}},
        "MAT for text",
        None,
        "DialMAT with MAT on h_txt and h_ans only",
    ),
    (
        "dialmat-mat-image",
        {"mat": {"sites": ("img",)}},
        "MAT for image",
        None,
        "DialMAT with MAT on h_img only",
    ),
    (
        "dialmat",
        {},
        "DialMAT",
        (0.39, 0.23),
        "DialMAT: CLIP + DeBERTa text, CLIP + ResNet frames, MAT on all four inputs",
    ),
    (
        "dialmat-random",
        {"mat": {"direction": "random"}},
        "random direction (control)",
        None,
        "DialMAT's sites, radii and passes, each delta turned to a random direction of the same "
        "norm: is it the adversarial direction that helps, or any noise?",
    ),
    (
        "dialmat-fgm",
        {"mat": {"steps": 2}},
        "one step, K=2 (control)",
        None,
        "DialMAT with one MAT update per batch (sign(g), normalised): is it the moments?",
    ),
    (
        "dialmat-freelb",
        {"mat": {"method": "freelb"}},
        "FreeLB",
        None,
        "DialMAT's sites with FreeLB instead of MAT (K = mat.steps passes; options in mat.options)",
    ),
    (
        "dialmat-smart",
        {"mat": {"method": "smart"}},
        "SMART",
        None,
        "DialMAT's sites with SMART's smoothness term instead of MAT (options in mat.options)",
    ),
    (
        "dialmat-r3f",
        {"mat": {"method": "r3f"}},
        "R3F",
        None,
        "DialMAT's sites with R3F's noise and KL term instead of MAT (options in mat.options)",
    ),
    (
        "dialmat-neftune",
        {"mat": {"method": "neftune"}},
        "NEFTune",
        None,
        "DialMAT's sites with NEFTune's noise instead of MAT (one pass; options in mat.options)",
    ),
)
BUILTIN_VARIANTS = tuple(row[0] for row in BUILTIN)
PAPER_VARIANTS = tuple(row[0] for row in BUILTIN if row[3] is not None)  # Table 1's five rows


class VariantRegistrationError(RegistrationError):
    """A plugin registered a variant wrongly (a name taken, an unknown config field)."""


class UnknownVariantError(UnknownNameError):
    pass


@hookimpl
def register_policies(register):
    for name, overrides, label, paper, description in BUILTIN:
        register(name, overrides, description=description, label=label, paper=paper)


def _check(entry: Entry) -> None:
    paper = entry.paper
    if paper is not None and not (
        isinstance(paper, tuple) and len(paper) == 2 and all(isinstance(x, float) for x in paper)
    ):
        raise ValueError(f"paper must be None or the paper's (SR, PWSR) floats, got {paper!r}")
    if entry.label is not None and not isinstance(entry.label, str):
        raise ValueError(f"label must be a string, got {entry.label!r}")
    check_keys(PolicyConfig, entry.value, "policy")  # every key and type, at registration


VARIANTS = Registry(
    "policy variant",
    sources=[PluginSource("policies", "policies.hookspecs", ("policies.variants",))],
    check=_check,
    info={"label": None, "paper": None},  # optional: the Table 1 row (None: the name), numbers
    errors=(VariantRegistrationError, UnknownVariantError),
)


def variant_infos(pattern: str | None = None) -> list[Entry]:
    """Registrations whose names match the fnmatch `pattern`, in registration order.

    Args:
        pattern: an fnmatch filter on the names; None matches every name.
    """
    return VARIANTS.entries(pattern)


def variant_info(name: str) -> Entry:
    """The registration of one policy variant.

    Args:
        name: a registered variant's name.
    """
    return VARIANTS.get(name)


def make_config(name: str, base: PolicyConfig | None = None, **overrides: Any) -> PolicyConfig:
    """The variant's config: `base` (a preset's) with the variant's overrides, then `overrides`
    (nested or dotted keys, e.g. `**{"mat.txt.eps": 0.3}`).

    Args:
        name: a registered variant's name.
        base: the config the variant's overrides apply to; None is `PolicyConfig()`.
        **overrides: further overrides, applied last: nested or dotted keys.
    """
    config = apply(base or PolicyConfig(), variant_info(name).value, "policy")
    return apply(config, overrides, "policy")
