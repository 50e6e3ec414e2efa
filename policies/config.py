"""The configs of the policy, its training and the Questioner, as frozen dataclasses.

Defaults are the paper's (E.T.'s sizes and optimiser, CLIP ViT-L/14, DeBERTa-v3-base and
ResNet-50 architectures, MAT at all four sites); a run preset (`benchmarks.presets`) is a named
table of overrides over them, like a variant.

Encoders are named by *role* ("clip-text", "deberta", "clip-image", "resnet", or "words" for the
baseline's trainable word embeddings); `encoders` maps a role to a registered encoder (a role it
does not map is the encoder of that name), so the same variant runs with tiny encoders on a
laptop and with the real ones on a GPU.

>>> cfg = PolicyConfig(**TINY_ENCODERS)
>>> cfg.text, cfg.image, cfg.mat.sites
(('clip-text', 'deberta'), ('clip-image', 'resnet'), ('txt', 'ans', 'img', 'act'))
>>> cfg.encoder_for("deberta"), cfg.mat.txt.eps
('tiny-deberta', 1.0)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar

from encoders.perturbations import get_method  # mat's registry, plugins' methods in it
from mat import MomentConfig, MomentPerturbation, Perturbation
from mat.methods import BUILTINS

WORDS = "words"  # the baseline's text "encoder": trainable word embeddings, as in E.T.
MAT_SITES = ("txt", "ans", "img", "act")  # h_txt, h_ans, h_img, h_act of the paper
JOINS = ("feature", "sequence")

# The tiny encoders of the quick and tiny presets and of the tests, as PolicyConfig overrides.
# The tiny ResNet keeps a 7x7 grid of 56x56 frames (one feature per BabyAI cell), as E.T.'s
# ResNet features are a 7x7 grid: whether an object is in the cell just ahead decides a pickup.
TINY_ENCODERS: dict[str, Any] = {
    "encoders": (
        ("clip-text", "tiny-clip-text"),
        ("deberta", "tiny-deberta"),
        ("clip-image", "tiny-clip-image"),
        ("resnet", "tiny-resnet"),
    ),
    "encoder_options": (("resnet", "output_stride", 8),),
}
PAPER_ARCHS = (  # the paper's encoder architectures; its weights come with the paper preset
    ("clip-text", "arch", "ViT-L-14"),
    ("clip-image", "arch", "ViT-L-14"),
    ("deberta", "arch", "deberta-v3-base"),
    ("resnet", "arch", "resnet50"),
)


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclass(frozen=True)
class MatConfig:
    """The adversarial method in MAPer: which inputs get a delta, the method, and its options.

    `method` is any registered perturbation (`mat.list_perturbations()`, plugins' too) and
    `options` its options for every site, checked against that method's config (its fields,
    and `budget`, the one size every built-in method takes). With "moment" (MAT, the paper)
    each site (txt, ans, img, act) also has its own config, as the paper perturbs each modality
    separately, and `options` apply over all four; a key that is not a field here but is one of
    every site's (`{"eps": 0.3}`) is set on all four (see `policies.overrides`). "random" is
    MAT's control: the same per-site configs, random directions.

    >>> mat = MatConfig(sites=("act",), act=MomentConfig(eps=0.5))
    >>> {site: cfg.eps for site, cfg in mat.on().items()}
    {'act': 0.5}
    >>> MatConfig(method="freelb", options=(("budget", 0.01),)).site_config("txt").max_norm
    0.01
    """

    BROADCAST: ClassVar[tuple[str, ...]] = MAT_SITES

    sites: tuple[str, ...] = MAT_SITES  # the sites that get a delta; () is no MAT
    method: str = "moment"  # a registered perturbation method (mat.list_perturbations())
    steps: int | None = None  # passes of the ascent methods (moment, random, freelb, pgd, fgm):
    # one clean pass + steps-1 perturbed; None is the method's own (3; FGM's 2). 3 is two MAT
    # updates, the fewest at which the moments act: after one (t=1), m_hat = g and
    # v_hat = g^2, so the step is sign(g) normalised whatever the betas (dialmat-fgm is that).
    # smart, r3f and neftune run their own schedules and do not read it
    txt: MomentConfig = MomentConfig()
    ans: MomentConfig = MomentConfig()
    img: MomentConfig = MomentConfig()
    act: MomentConfig = MomentConfig()
    options: tuple[tuple[str, Any], ...] = ()  # the method's options for every site, e.g.
    # (("budget", 0.003), ("radius", "relative")); over the per-site configs for MAT

    def __post_init__(self) -> None:
        unknown = [s for s in self.sites if s not in MAT_SITES]
        _check(not unknown, f"unknown MAT sites {unknown}; valid: {', '.join(MAT_SITES)}")
        _check(len(set(self.sites)) == len(self.sites), f"a MAT site is named twice: {self.sites}")
        _check(
            self.steps is None or self.steps >= 2,
            "mat.steps counts the clean pass too: it must be >= 2 (or null: the method's own)",
        )
        try:  # a plugin's options get the checks a built-in's get
            self._configs  # noqa: B018 (made here, once, and kept for the run)
        except KeyError as exc:  # did-you-mean and every method, as a config error
            raise ValueError(f"mat.method: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"mat.options ({self.method!r}): {exc}") from None

    def _mat_site(self, factory: type[MomentPerturbation], site: str) -> MomentConfig:
        """MAT's config at `site` (MAT's or its random control's: `factory.make_config`): the
        site's own, with `options` over it. A field both set (to different values; a site's at
        its default sets nothing) is an error, not a silent win."""
        base, options = getattr(self, site), dict(self.options)
        default = MomentConfig()
        for key, value in factory.expand_options(options).items():
            mine = getattr(base, key)
            if mine != getattr(default, key) and mine != value:
                via = key if key in options else "budget"
                raise ValueError(
                    f"mat.options sets {key}={value!r} (by {via}) at every site, and "
                    f"mat.{site}.{key} is {mine!r} (a preset's or a --set): set MAT's {key} in "
                    f"one place (policy.mat.{key} sets every site's)"
                )
        return factory.make_config(options, base=base)

    def on(self) -> dict[str, Any]:
        """The config every site that is on gets, in `sites` order (see `site_config`)."""
        return dict(self._configs)

    def site_config(self, site: str) -> Any:
        """The config `method` gets at `site`, `options` applied: MAT's per-site one for
        "moment" and every method built on it ("random"), the method's `config_class` for
        others, or None for a plugin whose factory is not a `mat.Perturbation` class (its
        options go in as keywords)."""
        if site not in self._configs:
            raise KeyError(f"MAT site {site!r} is not on; on: {', '.join(self.sites) or 'none'}")
        return self._configs[site]

    @functools.cached_property  # not a field: equality and the JSON see the fields alone
    def _configs(self) -> dict[str, Any]:
        """Every site's config, made once: checked when the config is made, built from after."""
        if not self.sites:  # no MAT: no method to look up
            return {}
        # A built-in's factory is known without reading the plugins (none may take its name),
        # so a config of one, the class defaults made at import among them, loads no plugin.
        builtin = BUILTINS.get(self.method)
        factory = builtin[0] if builtin else get_method(self.method).factory
        if not (isinstance(factory, type) and issubclass(factory, Perturbation)):
            return dict.fromkeys(self.sites)
        if issubclass(factory, MomentPerturbation):
            return {site: self._mat_site(factory, site) for site in self.sites}
        return dict.fromkeys(self.sites, factory.make_config(dict(self.options)))


@dataclass(frozen=True)
class PolicyConfig:
    """MAPer: which encoders feed it, where MAT perturbs, and the transformer's size."""

    text: tuple[str, ...] = ("clip-text", "deberta")  # roles of the instruction/answer encoders
    image: tuple[str, ...] = ("clip-image", "resnet")  # roles of the frame encoders
    join: str = "feature"  # "feature": [h_a; h_b] per token, as the paper writes it;
    # "sequence": h_a tokens then h_b tokens, as the reference code does
    answers: str = "tokens"  # "tokens": each QA statement token by token, like the
    # instruction; "pooled": one sentence vector per statement (CLIP's way; ~3x cheaper)
    image_grid: bool = True  # also feed each image encoder's grid/patch features (flattened),
    # as E.T. feeds ResNet's 7x7 grid: pooled features lose where things are
    grid_attention: bool = False  # also pool each frame's grid cells by attention from the
    # language (see MAPer's ImageInput; ours); False is the paper's plain [h_cimg; h_res]
    mat: MatConfig = MatConfig()
    encoders: tuple[tuple[str, str], ...] = ()  # role -> registered encoder name
    encoder_options: tuple[tuple[str, str, Any], ...] = PAPER_ARCHS  # (role, option, value)
    d_model: int = 768  # E.T.'s width
    layers: int = 2
    heads: int = 12
    ff: int = 768
    dropout: float = 0.1  # transformer dropout after attention and MLP (E.T.: 0.1)
    attention_dropout: float = 0.1  # on the attention weights (E.T.: 0.1); on CPU, > 0 makes
    # attention take its unfused path and draw a (B, heads, S, S) mask every layer
    input_dropout: float = 0.3  # on the projected inputs (E.T.'s visual dropout)
    max_len: int = 512  # longest position the sinusoidal encoding is built for
    words_dim: int = 768  # width of the word embeddings of the `words` role

    def __post_init__(self) -> None:
        _check(self.join in JOINS, f"join must be one of {JOINS}, got {self.join!r}")
        _check(
            self.answers in ("tokens", "pooled"),
            f"answers must be 'tokens' or 'pooled', got {self.answers!r}",
        )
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

    def encoder_for(self, role: str) -> str:
        """The registered encoder that plays `role` (a name that is not a role is itself)."""
        return dict(self.encoders).get(role, role)

    def options_for(self, role: str) -> dict[str, Any]:
        """The options its encoder is built with (`create_encoder(name, **options)`)."""
        return {key: value for r, key, value in self.encoder_options if r == role}


@dataclass(frozen=True)
class TrainConfig:
    """Imitation training of the performer (AdamW, a step schedule, clipping); E.T.'s values."""

    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.33
    milestones: tuple[float, ...] = (0.5,)  # fractions of training where lr is multiplied by
    gamma: float = 0.1  # this (E.T.: x0.1 at epoch 10 of 20)
    grad_clip: float = 1.0
    answer_rate: float = 0.5  # chance each stored answer is in a training sample's input, so
    # the performer learns both to use answers and to act without them (DialFRED trains on
    # one copy of each subgoal per QA combination)
    object_weight: float = 1.0  # weight of the object cross-entropy on interaction steps
    max_demos: int = 0  # train on at most this many demos (0: all), the same for every run
    checkpoint_every: int = 50  # optimizer steps between resumable checkpoints
    seed: int = 0

    def __post_init__(self) -> None:
        _check(self.epochs >= 1 and self.batch_size >= 1, "epochs and batch_size must be >= 1")
        _check(self.lr > 0 and self.grad_clip > 0, "lr and grad_clip must be > 0")
        _check(0.0 <= self.answer_rate <= 1.0, "answer_rate must be in [0, 1]")
        _check(all(0 < m < 1 for m in self.milestones), "milestones are fractions in (0, 1)")
        _check(self.checkpoint_every >= 1, "checkpoint_every must be >= 1")
        _check(self.max_demos >= 0, f"max_demos must be >= 0 (0: all), got {self.max_demos}")


@dataclass(frozen=True)
class QuestionerConfig:
    """DialFRED's Questioner: LSTM encoder, attention decoder, supervised then actor-critic."""

    embed: int = 256  # width of the word and choice-token embeddings
    hidden: int = 512  # width of the LSTM encoder and decoder
    pretrain_epochs: int = 10  # supervised epochs on each demo's necessary question
    pretrain_lr: float = 3e-3
    rl_episodes: int = 1000  # episodes of actor-critic against the frozen performer
    rl_batch: int = 32  # episodes stepped together; one update per batch
    rl_lr: float = 1e-3
    gamma: float = 0.99  # the return's discount
    entropy: float = 0.01  # weight of the entropy bonus
    value_weight: float = 0.5  # weight of the critic's loss
    ask_every: int = 5  # performer steps between questions, after the one at the start
    max_questions: int = 100  # per episode
    reward_success: float = 1.0  # DialFRED's rewards: the episode succeeded,
    reward_valid: float = -0.05  # each valid question asked,
    reward_invalid: float = -0.1  # each invalid one,
    reward_step: float = -0.01  # and each performer step
    seed: int = 0

    def __post_init__(self) -> None:
        _check(self.rl_batch >= 1 and self.ask_every >= 1, "rl_batch and ask_every must be >= 1")
