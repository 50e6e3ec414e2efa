"""FreeLB (Zhu et al., ICLR 2020): K ascent passes from a random start in an L2 or Linf ball.

Anchor: zhuchen03/FreeLB, `huggingface-transformers/examples/run_glue_freelb.py`. Its loop is
AdversarialTrainer's ascent schedule: K forward/backward passes, every pass's loss / K
backpropagated (parameter gradients are the mean over the passes: the "free large batch"), and
the delta updated between passes. Unlike MAT, pass 0 already carries the random start.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mat.config import RADII, check_choice, check_number, l2_budget_only
from mat.perturbation import Perturbation
from mat.update import group_dims, normalised_step_, project_

NORMS = ("l2", "linf")


@dataclass(frozen=True)
class FreeLBConfig:
    """FreeLB's hyper-parameters; the defaults are its MNLI run (launch/run_glue.sh: adv-lr
    4e-2, adv-init-mag 8e-2, K=3) with its default unbounded ball (max_norm 0).

    >>> FreeLBConfig().adv_lr, FreeLBConfig(norm="linf").norm
    (0.04, 'linf')
    """

    adv_lr: float = 0.04  # length of each step adv_lr * g / ||g|| (FreeLB's --adv-lr)
    init_mag: float = 0.08  # l2: U(-1, 1) * init_mag / sqrt(L * d) per sample, L the real
    # positions (FreeLB's --adv-init-mag); linf: U(-init_mag, init_mag); 0 starts at zero
    max_norm: float = 0.0  # radius of the ball delta is projected onto (l2: rescaled, linf:
    # clamped); 0 is unbounded (FreeLB's --adv-max-norm)
    norm: str = "l2"  # "l2" or "linf": the norm of the step, the start and the ball
    granularity: str = "sample"  # "sample": one norm per sample (FreeLB); "token": per position
    radius: str = "absolute"  # "relative" (l2 only): adv_lr, init_mag, max_norm are fractions of
    # the clean output's norm per group

    def __post_init__(self) -> None:
        check_number("FreeLB", "adv_lr", self.adv_lr)
        check_number("FreeLB", "init_mag", self.init_mag, strict=False)
        check_number("FreeLB", "max_norm", self.max_norm, strict=False)
        check_choice("FreeLB", "norm", self.norm, NORMS)
        check_choice("FreeLB", "granularity", self.granularity, ("sample", "token"))
        check_choice("FreeLB", "radius", self.radius, RADII)
        if self.radius == "relative" and self.norm != "l2":
            raise ValueError("FreeLB config: radius 'relative' needs norm 'l2' (a norm r scales)")


class FreeLB(Perturbation):
    """FreeLB on any module's output: a random start, then normalised ascent steps.

    Args:
        module: the module whose output gets delta.
        seed: seeds the random start, drawn from the site's own generator.
        name: the site's name in messages and stats; None is the module's class name.
        config: a `FreeLBConfig`, instead of the keywords.
        **options: `FreeLBConfig`'s fields (adv_lr, init_mag, max_norm, ...), and `budget`.

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = FreeLB(emb, adv_lr=0.1, init_mag=0.0, max_norm=0.05)
    >>> with pert.armed():
    ...     emb(torch.tensor([[1, 2]])).pow(2).sum().backward()
    >>> pert.update(), round(pert.delta.norm().item(), 4)  # a 0.1 step, projected onto 0.05
    (True, 0.05)
    >>> pert.remove()
    """

    method = "freelb"
    config_class = FreeLBConfig
    clean_start = False  # pass 0 uses the random start (a clean pass only when init_mag = 0)

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The ball, the step, and a start whose expected norm is the budget: max_norm = adv_lr
        = budget, init_mag = budget * sqrt(3) (a U(-1, 1) draw's RMS is 1 / sqrt(3)).

        Args:
            budget: the ball's radius (a fraction of r when relative).
            options: the options given beside it: an L2 norm, and max_norm not 0.
        """
        l2_budget_only(cls.__name__, options)
        if options.get("max_norm", budget) == 0:
            raise ValueError(
                "FreeLB: budget= is the ball's radius, and max_norm=0 leaves it unbounded; "
                "leave max_norm out, or give adv_lr and init_mag without a budget"
            )
        return {"adv_lr": budget, "max_norm": budget, "init_mag": budget * 3**0.5}

    def _init_delta(self, y: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        shape = self.shape_for(y)
        if cfg.init_mag == 0:
            return torch.zeros(shape, dtype=torch.float32, device=y.device)
        delta = self.masked(self.draw(shape, "uniform", y.device))
        if cfg.norm == "linf":
            return delta.mul_(cfg.init_mag)
        # FreeLB divides by sqrt(L * d): the count of a group's real entries.
        dims = group_dims(cfg.granularity, delta.ndim)
        ones = self.masked(torch.ones(shape, device=y.device))
        count = ones.sum(dim=dims, keepdim=True).clamp_min(1.0)
        magnitude = cfg.init_mag / count.sqrt()
        if self._scale is not None:
            magnitude = magnitude * self._scale
        return delta.mul_(magnitude)

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        cfg, delta = self.config, self.delta
        assert delta is not None  # update() steps only after a forward made it
        dims = group_dims(cfg.granularity, delta.ndim)
        step = cfg.adv_lr if scale is None else cfg.adv_lr * scale
        normalised_step_(delta, grad, step, cfg.norm, dims)
        if cfg.max_norm > 0:
            if cfg.norm == "linf":
                delta.clamp_(-cfg.max_norm, cfg.max_norm)
            else:
                project_(delta, cfg.max_norm if scale is None else cfg.max_norm * scale, dims)
