"""Run presets: which data, which encoders, how long to train, for every variant alike.

A preset names the task's data preset and the base configs a variant's overrides apply to.
`--set section.field=value` changes one field (sections: policy, train, questioner, run).

>>> p = run_preset("quick", {"train.epochs": 3})
>>> p.train.epochs, p.task_preset
(3, 'quick')
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mat import PerturbationConfig
from policies.config import QuestionerConfig, TrainConfig, replace


@dataclass(frozen=True)
class RunPreset:
    name: str
    task: str = "dialgrid"
    task_preset: str = "quick"
    policy: dict[str, Any] = field(default_factory=dict)  # PolicyConfig overrides, every variant
    train: TrainConfig = TrainConfig()
    questioner: QuestionerConfig = QuestionerConfig()
    eval_envs: int = 64  # episodes stepped together in online evaluation
    description: str = ""


PRESETS = {
    "quick": RunPreset(
        "quick",
        task_preset="quick",
        # Within 15 minutes for 7 variants x 3 seeds on 2 cores, even when the machine runs
        # 20-30% slow: one pooled vector per answer (the answers' tokens cost 3x), no dropout
        # on the attention weights (on CPU that alone draws a (B, heads, S, S) mask per layer),
        # 3 epochs, 3 of Questioner pretraining and 32 RL episodes (two updates).
        # MAT's radius 0.3 was chosen on pseudo_valid, at 4 epochs (SR 0.342, against 0.336 at
        # 1.0, 0.314 at 3.0 and 0.336 without MAT; 3 seeds each, within noise of each other).
        policy={
            "answers": "pooled",
            "attention_dropout": 0.0,
            "mat": PerturbationConfig(eps=0.3, step_size=0.3),
        },
        train=TrainConfig(epochs=3),
        questioner=QuestionerConfig(pretrain_epochs=3, rl_episodes=32, rl_batch=16),
        description="the embedded default: tiny encoders, single-room BabyAI levels, CPU minutes",
    ),
    "standard": RunPreset(
        "standard",
        task_preset="standard",
        policy={"d_model": 128, "heads": 4, "ff": 256},
        train=TrainConfig(epochs=20),
        questioner=QuestionerConfig(rl_episodes=1024),
        description="multi-room BabyAI levels, more data, a wider model: hours on CPU",
    ),
    "paper": RunPreset(
        "paper",
        task_preset="standard",
        policy={
            # The paper's encoders, from local weights only (nothing downloads at run time).
            "encoders": (
                ("clip-text", "clip-text"),
                ("deberta", "deberta"),
                ("clip-image", "clip-image"),
                ("resnet", "resnet"),
            ),
            "encoder_options": (
                ("clip-text", "arch", "ViT-L-14"),
                ("clip-text", "pretrained", "openai"),
                ("clip-image", "arch", "ViT-L-14"),
                ("clip-image", "pretrained", "openai"),
                ("deberta", "arch", "deberta-v3-base"),
                ("deberta", "pretrained", True),
                ("resnet", "arch", "resnet50"),
                ("resnet", "pretrained", True),
            ),
            # E.T.'s sizes: width 768, 12 heads, 2 layers, visual dropout 0.3.
            "d_model": 768,
            "heads": 12,
            "ff": 768,
            "layers": 2,
            "words_dim": 768,
            "input_dropout": 0.3,
        },
        train=TrainConfig(epochs=20, batch_size=8, lr=1e-4, weight_decay=0.33, milestones=(0.5,)),
        questioner=QuestionerConfig(embed=256, hidden=512, pretrain_epochs=10, rl_episodes=1000),
        description="CLIP ViT-L/14, DeBERTa-v3-base, ResNet-50 from local weights, E.T. sizes; GPU",
    ),
    "tiny": RunPreset(
        "tiny",
        task_preset="tiny",
        policy={"d_model": 16, "heads": 2, "ff": 32, "layers": 1},
        train=TrainConfig(epochs=2, batch_size=4, checkpoint_every=2),
        questioner=QuestionerConfig(pretrain_epochs=2, rl_episodes=8, rl_batch=4),
        eval_envs=4,
        description="seconds: for tests and smoke runs",
    ),
}


def run_preset(name: str, overrides: dict[str, Any] | None = None) -> RunPreset:
    """The named preset with `section.field` overrides applied (each checked by name)."""
    if name not in PRESETS:
        from encoders.plugins import unknown_name

        raise KeyError(unknown_name("preset", name, PRESETS))
    preset = PRESETS[name]
    sections: dict[str, dict[str, Any]] = {}
    for key, value in (overrides or {}).items():
        section, dot, fieldname = key.partition(".")
        if not dot or section not in ("policy", "train", "questioner", "run"):
            raise ValueError(
                f"override {key!r}: write section.field with section one of policy, train, "
                f"questioner, run (e.g. train.epochs=4, policy.d_model=32)"
            )
        sections.setdefault(section, {})[fieldname] = value
    if "policy" in sections:
        merged = {**preset.policy, **sections["policy"]}
        preset = dataclasses.replace(preset, policy=merged)
    from policies.config import PolicyConfig

    replace(PolicyConfig(), preset.policy, "policy")  # checks names and values now
    if "train" in sections:
        preset = dataclasses.replace(
            preset, train=replace(preset.train, sections["train"], "train")
        )
    if "questioner" in sections:
        q = replace(preset.questioner, sections["questioner"], "questioner")
        preset = dataclasses.replace(preset, questioner=q)
    if "run" in sections:
        allowed = {"eval_envs"}
        bad = sorted(set(sections["run"]) - allowed)
        if bad:
            raise ValueError(f"run config has no field {', '.join(bad)}; valid: eval_envs")
        preset = dataclasses.replace(preset, **sections["run"])
    return preset


def check_weights(preset: RunPreset, variants) -> None:
    """Build every encoder a preset's variants need, so that missing pretrained weights fail
    now, naming the encoder and where they were looked for, not after data and training."""
    from policies.data import Vocab
    from policies.features import Featurizer
    from policies.variants import make_config

    if not any(key == "pretrained" for _, key, _ in preset.policy.get("encoder_options", ())):
        return
    seen = set()
    for variant in variants:
        config = make_config(variant, **preset.policy)
        key = (config.text, config.image, config.encoders, config.encoder_options)
        if key not in seen:
            seen.add(key)
            Featurizer(config, Vocab(("<pad>", "<unk>")))
