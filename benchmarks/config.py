"""One typed config per run, resolved once from a preset, a variant and overrides.

`resolve` is the only place a (preset, variant, overrides) triple becomes a config: the
`RunConfig` it returns is validated, written whole to the run's `run.json` (and to an
ablation's `results.json`), and passed down as it is; workers receive it, never a preset name
to resolve again. The order is: the defaults (the paper's), the preset's table, the variant's
table (over `policy`), the preset's table for that variant (`arms`: the decisive preset gives
each method its own budget this way), then the overrides (`--set`, nested or dotted, merged
into what is there: a sibling field is never reset).

>>> cfg = resolve("quick", "dialmat", seed=1, overrides={"policy.mat.txt.eps": 0.5})
>>> cfg.policy.mat.txt.eps, cfg.policy.mat.txt.step_size, cfg.policy.mat.ans.eps
(0.5, 0.3, 0.3)
>>> cfg.train.seed, cfg.task.preset
(1, 'quick')
>>> from policies.overrides import from_data, to_data
>>> from_data(RunConfig, to_data(cfg)) == cfg
True
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from encoders.plugins import PluginSource
from mat.shared.registry import Entry, RegistrationError, Registry, UnknownNameError
from policies.config import PolicyConfig, QuestionerConfig, TrainConfig
from policies.overrides import ConfigError, apply, check_keys, merge
from policies.variants import BUILTIN_VARIANTS, make_config


@dataclass(frozen=True)
class TaskConfig:
    """Which registered task, and which of its data presets (`dialmat data --preset`)."""

    name: str = "dialgrid"
    preset: str = "standard"


@dataclass(frozen=True)
class EvalConfig:
    """Online evaluation, and the robust accuracy measured beside it (`policies.robust`).

    Every arm is attacked at the same radii, whatever it trained with, so that arms compare at
    one radius; `robust_radii=()` turns the measurement off.
    """

    envs: int = 64  # episodes stepped together (one batched policy forward per tick)
    robust_radii: tuple[float, ...] = (0.001, 0.003, 0.01, 0.03, 0.1)  # L2 PGD radii, as
    # fractions of each sample's clean norm r at each input projection: from below the decisive
    # preset's training radius (0.003) to where clean training loses a quarter of its accuracy
    attack_steps: int = 3  # PGD steps of 2.5 radius / steps: 3 costs 0.7x of 5; on quick's
    # DialMAT and w/o MAT, 10 lowered the accuracy at 0.1 r by 0.009, elsewhere by <= 0.0003
    attack_batch: int = 64  # demos attacked together, of similar lengths

    def __post_init__(self) -> None:
        if self.envs < 1:
            raise ValueError(f"envs must be >= 1, got {self.envs}")
        if any(
            not isinstance(r, float | int) or isinstance(r, bool) or not r > 0
            for r in self.robust_radii
        ) or len(set(self.robust_radii)) != len(self.robust_radii):
            raise ValueError(
                f"eval.robust_radii must be distinct numbers > 0 (fractions of the clean norm; "
                f"the clean point is always measured), or [] for none, got {self.robust_radii}"
            )
        if list(self.robust_radii) != sorted(self.robust_radii):
            raise ValueError(f"eval.robust_radii must ascend, got {self.robust_radii}")
        if self.attack_steps < 1 or self.attack_batch < 1:
            raise ValueError(
                f"eval.attack_steps and eval.attack_batch must be >= 1, got "
                f"{self.attack_steps} and {self.attack_batch}"
            )


@dataclass(frozen=True)
class RunConfig:
    """Everything one run is: what `run.json` records and what must match to resume it."""

    variant: str
    preset: str
    seed: int = 0  # of the performer's and the Questioner's weights and training streams
    task: TaskConfig = TaskConfig()
    data: str = ""  # the dataset folder; resolve() puts the default one (under DIALMAT_HOME)
    policy: PolicyConfig = PolicyConfig()
    train: TrainConfig = TrainConfig()
    questioner: QuestionerConfig = QuestionerConfig()
    eval: EvalConfig = EvalConfig()


SEED_FLAG = "--seed (ablate: --seeds)"
FIXED = {  # fields that resolve's own arguments set -> the flags that give them
    "variant": "--variant (ablate: --variants)",
    "preset": "--preset",
    "seed": SEED_FLAG,
    "train.seed": SEED_FLAG,
    "questioner.seed": SEED_FLAG,
}


class PresetRegistrationError(RegistrationError):
    """A plugin registered a preset wrongly (a name taken, an unknown config field)."""


class UnknownPresetError(UnknownNameError):
    pass


def _check_preset(entry: Entry) -> None:
    seeds = entry.seeds
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an int >= 1, got {seeds!r}")
    variants = entry.variants
    if (
        not isinstance(variants, tuple)
        or not variants
        or not all(isinstance(v, str) for v in variants)
    ):
        raise ValueError(f"variants must be a non-empty tuple of names, got {variants!r}")
    from benchmarks.kinds.registry import get_kind  # its plugins: once a preset is read

    config_class = get_kind(entry.kind).config_class  # an unknown kind fails here
    check_keys(config_class, entry.value)  # every key and type, at registration
    arms = entry.arms
    if not isinstance(arms, dict) or not all(isinstance(v, dict) for v in arms.values()):
        raise ValueError(f"arms must map variant names to override tables, got {arms!r}")
    stray = sorted(set(arms) - set(variants))
    if stray:
        raise ValueError(
            f"arms names variants the preset does not run: {', '.join(stray)}; its variants: "
            f"{', '.join(variants)}"
        )
    references = entry.references
    if not isinstance(references, tuple) or not set(references) <= set(variants):
        raise ValueError(
            f"references must be a tuple of the preset's variants ({', '.join(variants)}), got "
            f"{references!r}"
        )
    for variant, table in arms.items():
        try:
            check_keys(config_class, table)
        except ConfigError as exc:
            raise ValueError(f"arms[{variant!r}]: {exc}") from None


PRESETS = Registry(
    "preset",
    sources=[
        PluginSource(
            "presets",
            "benchmarks.hookspecs",
            ("benchmarks.presets", "benchmarks.kinds.text.presets"),
        )
    ],
    check=_check_preset,
    # optional: how many seeds, and which variants, an ablation runs by default, overrides of
    # the preset's own for some of them (e.g. each method at its own budget), and the arms its
    # ablation compares every other with (() for its kind's default: for the embodied kind
    # w/o MAT and the baseline), and the kind of run it is (benchmarks.kinds)
    info={
        "seeds": 3,
        "variants": BUILTIN_VARIANTS,
        "arms": {},
        "references": (),
        "kind": "embodied",
    },
    errors=(PresetRegistrationError, UnknownPresetError),
)


def preset_info(name: str) -> Entry:
    """The registration of a preset: `.value` its overrides, `.seeds`, `.variants` (an
    ablation's defaults), `.arms` (per variant, overrides over the preset's), `.references`
    (what its ablation compares with by default; () for the runner's), `.description`.

    Args:
        name: a registered preset's name.

    >>> preset_info("quick").seeds, preset_info("quick").value["train"]["epochs"]
    (3, 3)
    """
    return PRESETS.get(name)


def resolve(
    preset: str,
    variant: str,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
) -> RunConfig:
    """The run's config: defaults, then the preset, the variant, the preset's table for that
    variant (its `arms`, if it has one) and `overrides` (see above).

    Args:
        preset: the preset's name (one of the embodied kind).
        variant: the policy variant's name.
        seed: the run's seed (also the training's and the Questioner's).
        overrides: nested or dotted keys over the config, applied last; None for none.
    """
    info = preset_info(preset)
    if info.kind != "embodied":
        raise ConfigError(
            f"preset {preset!r} is of the {info.kind} kind, not a policy's: run it with dialmat "
            "ablate (its kind resolves its runs)"
        )
    config = apply(RunConfig(variant, preset), info.value)
    config = dataclasses.replace(config, policy=make_config(variant, config.policy))
    if variant in info.arms:
        config = apply(config, info.arms[variant])
    overrides = merge(overrides or {})
    refuse_fixed(overrides, FIXED)
    config = apply(config, overrides)
    config = dataclasses.replace(
        config,
        seed=seed,
        train=dataclasses.replace(config.train, seed=seed),
        questioner=dataclasses.replace(config.questioner, seed=seed),
    )
    if not config.data:
        config = dataclasses.replace(config, data=str(default_data(config.task)))
    return config


def home() -> Path:
    """Where shared data and the feature cache live (DIALMAT_HOME, default ~/.cache/dialmat)."""
    return Path(os.environ.get("DIALMAT_HOME", Path.home() / ".cache" / "dialmat"))


def default_data(task: TaskConfig) -> Path:
    return home() / "data" / f"{task.name}-{task.preset}"


def refuse_fixed(overrides: Mapping[str, Any], fixed: Mapping[str, str]) -> None:
    """A resolver's own arguments (seed, arm, preset) are not overrides: each one `overrides`
    sets is refused, naming the flag (`fixed`: field -> flag) that gives it."""
    for key, flag in fixed.items():
        if has_field(overrides, key):
            raise ConfigError(f"{key} is not an override: give it with {flag}")


def has_field(overrides: Mapping[str, Any], dotted: str) -> bool:
    """Whether the nested `overrides` set the field at `dotted`."""
    node: Any = overrides
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True
