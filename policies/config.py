"""The configs of the policy, its training and the Questioner, as frozen dataclasses.

Encoders are named by *role* ("clip-text", "deberta", "clip-image", "resnet", or "words" for the
baseline's trainable word embeddings); a preset's `encoders` table maps each role to a registered
encoder, so the same variant runs with tiny encoders on a laptop and with CLIP ViT-L/14,
DeBERTa-v3-base and ResNet-50 on a GPU. A name that is not a role is taken as an encoder name.

>>> cfg = PolicyConfig()
>>> cfg.text, cfg.image, cfg.mat_sites
(('clip-text', 'deberta'), ('clip-image', 'resnet'), ('txt', 'ans', 'img', 'act'))
>>> cfg.encoder_for("deberta")
'tiny-deberta'
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mat import PerturbationConfig

WORDS = "words"  # the baseline's text "encoder": trainable word embeddings, as in E.T.
MAT_SITES = ("txt", "ans", "img", "act")  # h_txt, h_ans, h_img, h_act of the paper
JOINS = ("feature", "sequence")
QUICK_ENCODERS = (  # role -> registered encoder, for the quick preset and tests
    ("clip-text", "tiny-clip-text"),
    ("deberta", "tiny-deberta"),
    ("clip-image", "tiny-clip-image"),
    ("resnet", "tiny-resnet"),
)

# The tiny ResNet keeps a 7x7 grid of 56x56 frames (one feature per BabyAI cell), as E.T.'s
# ResNet features are a 7x7 grid: whether an object is in the cell just ahead decides a pickup.
QUICK_OPTIONS = (("resnet", "output_stride", 8),)


@dataclass(frozen=True)
class PolicyConfig:
    """MAPer: which encoders feed it, where MAT perturbs, and the transformer's size."""

    text: tuple[str, ...] = ("clip-text", "deberta")  # roles of the instruction/answer encoders
    image: tuple[str, ...] = ("clip-image", "resnet")  # roles of the frame encoders
    join: str = "feature"  # "feature": [h_a; h_b] per token, as the paper writes it;
    # "sequence": h_a tokens then h_b tokens, as the reference code does
    answers: str = "tokens"  # "tokens": each QA statement token by token, like the
    # instruction; "pooled": one sentence vector per statement (CLIP's way; ~3x cheaper)
    image_grid: bool = True  # also feed each image encoder's grid/patch features (flattened):
    # pooled features of a small frame lose where things are, which a navigating agent needs
    grid_attention: bool = True  # also pool each frame's grid cells by attention from the
    # language (see MAPer's ImageInput); False is the paper's plain [h_cimg; h_res] projection
    mat_sites: tuple[str, ...] = MAT_SITES  # which of h_txt, h_ans, h_img, h_act get a delta
    mat: PerturbationConfig = field(default_factory=lambda: PerturbationConfig(eps=1.0))
    mat_steps: int = 2  # AdversarialTrainer ascent passes: one clean pass + K-1 perturbed
    encoders: tuple[tuple[str, str], ...] = QUICK_ENCODERS  # role -> encoder name
    encoder_options: tuple[tuple[str, str, Any], ...] = QUICK_OPTIONS  # (role, option, value)
    d_model: int = 64
    layers: int = 2
    heads: int = 4
    ff: int = 128
    dropout: float = 0.1  # transformer dropout after attention and MLP (E.T.: 0.1)
    attention_dropout: float = 0.1  # on the attention weights (E.T.: 0.1); on CPU, > 0 makes
    # attention take its unfused path and draw a (B, heads, S, S) mask every layer
    input_dropout: float = 0.1  # on the projected inputs (E.T.'s visual dropout is 0.3)
    max_len: int = 512  # longest position the sinusoidal encoding is built for
    words_dim: int = 64  # width of the word embeddings of the `words` role

    def __post_init__(self) -> None:
        _check(self.join in JOINS, f"join must be one of {JOINS}, got {self.join!r}")
        _check(
            self.answers in ("tokens", "pooled"),
            f"answers must be 'tokens' or 'pooled', got {self.answers!r}",
        )
        unknown = sorted(set(self.mat_sites) - set(MAT_SITES))
        _check(not unknown, f"unknown MAT sites {unknown}; valid: {', '.join(MAT_SITES)}")
        _check(bool(self.text), "text needs at least one encoder role")
        _check(bool(self.image), "image needs at least one encoder role")
        _check(WORDS not in self.image, f"{WORDS!r} is a text role, not an image one")
        _check(
            WORDS not in self.text or len(self.text) == 1,
            f"{WORDS!r} (trainable word embeddings) stands alone, got text={self.text}",
        )
        _check(self.d_model % self.heads == 0, "d_model must be a multiple of heads")
        _check(
            all(0.0 <= p < 1.0 for p in (self.dropout, self.attention_dropout, self.input_dropout)),
            "dropout, attention_dropout and input_dropout must be in [0, 1)",
        )
        _check(self.mat_steps >= 2, "mat_steps counts the clean pass too: it must be >= 2")
        if isinstance(self.mat, dict):
            object.__setattr__(self, "mat", PerturbationConfig(**self.mat))

    def encoder_for(self, role: str) -> str:
        """The registered encoder that plays `role` (a name that is not a role is itself)."""
        return dict(self.encoders).get(role, role)

    def options_for(self, role: str) -> dict[str, Any]:
        """The options its encoder is built with (`create_encoder(name, **options)`)."""
        return {key: value for r, key, value in self.encoder_options if r == role}


@dataclass(frozen=True)
class TrainConfig:
    """Imitation training of the performer (AdamW, a step schedule, clipping)."""

    epochs: int = 8
    batch_size: int = 32
    lr: float = 1e-3  # E.T. uses 1e-4 at width 768; the quick preset's width-64 model wants more
    weight_decay: float = 0.01
    milestones: tuple[float, ...] = (0.75,)  # fractions of training where lr is multiplied by
    gamma: float = 0.1  # this (E.T.: x0.1 at epoch 10 of 20)
    grad_clip: float = 1.0
    answer_rate: float = 0.5  # chance each stored answer is in a training sample's input, so
    # the performer learns both to use answers and to act without them (DialFRED trains on
    # one copy of each subgoal per QA combination)
    object_weight: float = 1.0  # weight of the object cross-entropy on interaction steps
    select_by: str = "val_loss"  # model selection on pseudo_valid: "val_loss" (teacher-forced)
    checkpoint_every: int = 50  # optimizer steps between resumable checkpoints
    seed: int = 0

    def __post_init__(self) -> None:
        _check(self.epochs >= 1 and self.batch_size >= 1, "epochs and batch_size must be >= 1")
        _check(self.lr > 0 and self.grad_clip > 0, "lr and grad_clip must be > 0")
        _check(0.0 <= self.answer_rate <= 1.0, "answer_rate must be in [0, 1]")
        _check(all(0 < m < 1 for m in self.milestones), "milestones are fractions in (0, 1)")
        _check(self.select_by == "val_loss", f"select_by: only 'val_loss', got {self.select_by!r}")


@dataclass(frozen=True)
class QuestionerConfig:
    """DialFRED's Questioner: LSTM encoder, attention decoder, supervised then actor-critic."""

    embed: int = 32
    hidden: int = 64
    pretrain_epochs: int = 6
    pretrain_lr: float = 3e-3
    rl_episodes: int = 256  # episodes of actor-critic against the frozen performer
    rl_batch: int = 32  # episodes stepped together; one update per batch
    rl_lr: float = 1e-3
    gamma: float = 0.99
    entropy: float = 0.01
    value_weight: float = 0.5
    ask_every: int = 5  # performer steps between questions, after the one at the start
    max_questions: int = 100
    # DialFRED's rewards
    reward_success: float = 1.0
    reward_valid: float = -0.05
    reward_invalid: float = -0.1
    reward_step: float = -0.01
    seed: int = 0


def replace(config: Any, overrides: dict[str, Any], what: str) -> Any:
    """`dataclasses.replace` that names the config, the unknown key and the valid ones.

    >>> replace(TrainConfig(), {"epochs": 2}, "train").epochs
    2
    """
    names = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise ValueError(
            f"{what} config has no field {', '.join(unknown)}; valid: {', '.join(names)}"
        )
    values = {}
    for key, value in overrides.items():
        current = getattr(config, key)
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        if isinstance(current, PerturbationConfig) and isinstance(value, dict):
            value = dataclasses.replace(current, **value)
        _check_type(what, key, current, value)
        values[key] = value
    return dataclasses.replace(config, **values)


def _check_type(what: str, key: str, current: Any, value: Any) -> None:
    """A value of the field's own type (an int where a float goes is fine)."""
    if isinstance(current, bool) or isinstance(value, bool):
        ok = isinstance(value, type(current))
    elif isinstance(current, float):
        ok = isinstance(value, (int, float))
    else:
        ok = isinstance(value, type(current))
    if not ok:
        raise ValueError(
            f"{what} config: {key} must be of type {type(current).__name__} (like {current!r}), "
            f"got {value!r}"
        )


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(f"policy config: {message}")
