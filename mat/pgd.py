"""PGD and FGM on embeddings: signed or L2-normalised ascent steps, projected onto an eps-ball.

Anchor: the FGM/PGD idiom of NLP competitions (e.g. KKenny0/sohu2021 `advesarial.py`:
`FGM.attack(epsilon=1.)`, `PGD(epsilon=1., alpha=0.3)`, K=3). Those perturb the embedding
*weight table* with one norm over the whole table; here the perturbation is on the module's
output with a norm per sample (or position), and the parameter gradients are averaged over the
passes like FreeLB's (the idiom keeps the clean gradient and adds the last pass's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from mat.config import RADII, check_choice, check_number, l2_budget_only
from mat.perturbation import Perturbation
from mat.update import group_dims, normalised_step_, project_


@dataclass(frozen=True)
class PGDConfig:
    """PGD's hyper-parameters (defaults: the idiom's epsilon 1.0, alpha 0.3, L2).

    >>> PGDConfig().step, FGMConfig(eps=2.0).step  # FGM's is its eps
    (0.3, 2.0)
    """

    eps: float = 1.0  # radius of the ball (l2: per group; linf: per entry)
    step_size: float | None = 0.3  # alpha: l2, alpha * g / ||g||; linf, alpha * sign(g);
    # None is eps
    norm: str = "l2"  # "l2" (L2-normalised steps) or "linf" (signed steps, clamped)
    granularity: str = "sample"  # "sample" or "token"
    radius: str = "absolute"  # "relative" (l2 only): eps and step_size times the clean norm r

    def __post_init__(self) -> None:
        kind = type(self).__name__.removesuffix("Config")  # PGD, or FGM for its subclass
        check_number(kind, "eps", self.eps)
        if self.step_size is not None:  # None: a step of length eps
            check_number(kind, "step_size", self.step_size)
        check_choice(kind, "norm", self.norm, ("l2", "linf"))
        check_choice(kind, "granularity", self.granularity, ("sample", "token"))
        check_choice(kind, "radius", self.radius, RADII)
        if self.radius == "relative" and self.norm != "l2":
            raise ValueError(f"{kind} config: radius 'relative' needs norm 'l2' (a norm r scales)")

    @property
    def step(self) -> float:
        """The step's length: step_size, or eps where it is None (FGM's default)."""
        return self.eps if self.step_size is None else self.step_size


@dataclass(frozen=True)
class FGMConfig(PGDConfig):
    """FGM: one step of length eps (the idiom's r = epsilon * g / ||g||), K = 2 passes.

    `step_size` None (the default) is eps, whatever eps is (the idiom has no step of its own).

    >>> FGMConfig(eps=2.0).step, FGMConfig(eps=2.0, step_size=0.5).step
    (2.0, 0.5)
    """

    step_size: float | None = None  # None: one step of length eps, whatever eps is


class PGD(Perturbation):
    """Projected gradient ascent on a module's output, from zero.

    Args:
        module: the module whose output gets delta.
        seed: seeds the site's own generator (PGD starts at zero and draws nothing).
        name: the site's name in messages and stats; None is the module's class name.
        config: a `PGDConfig` (`FGMConfig` for FGM), instead of the keywords.
        **options: the config's fields (eps, step_size, norm, ...), and `budget`.

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = PGD(emb, eps=0.2, step_size=0.5, norm="linf")
    >>> with pert.armed():
    ...     emb(torch.tensor([[1]])).sum().backward()
    >>> pert.update(), pert.delta.abs().max().item()  # a 0.5 signed step, clamped to 0.2
    (True, 0.20000000298023224)
    >>> pert.remove()
    """

    method = "pgd"
    config_class = PGDConfig
    step_fraction: ClassVar[float] = 0.3  # step_size / eps under budget= (the idiom's 0.3 / 1)

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The ball and the idiom's step: eps = budget, step_size = 0.3 budget (PGD; FGM's
        one step is the budget itself).

        Args:
            budget: the ball's radius eps (a fraction of r when relative).
            options: the options given beside it: an L2 norm only.
        """
        l2_budget_only(cls.__name__, options)
        return {"eps": budget, "step_size": cls.step_fraction * budget}

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        cfg, delta = self.config, self.delta
        assert delta is not None  # update() steps only after a forward made it
        dims = group_dims(cfg.granularity, delta.ndim)
        if cfg.norm == "linf":
            normalised_step_(delta, grad, cfg.step, "sign", dims)
            delta.clamp_(-cfg.eps, cfg.eps)
            return
        step = cfg.step if scale is None else cfg.step * scale
        normalised_step_(delta, grad, step, "l2", dims)
        project_(delta, cfg.eps if scale is None else cfg.eps * scale, dims)


class FGM(PGD):
    """FGM: PGD with one step (K = 2 passes: clean, then perturbed) of length eps.

    Args:
        module: the module whose output gets delta.
        seed: seeds the site's own generator (FGM draws nothing from it).
        name: the site's name in messages and stats; None is the module's class name.
        config: an `FGMConfig`, instead of the keywords.
        **options: `FGMConfig`'s fields (eps, norm, ...), and `budget`.
    """

    method = "fgm"
    config_class = FGMConfig
    default_steps = 2
    step_fraction = 1.0
