"""R3F (Aghajanyan et al., ICLR 2021): noise, and the symmetric KL to the clean logits.

Anchor: fairseq `examples/rxf/rxf_src/sentence_prediction_r3f.py`. No ascent: its schedule
(`mat.R3F_SCHEDULE`) runs a clean forward and a noised forward and one backward of clean loss
+ weight * symmetric KL (in float32), with gradients through both predictions, as fairseq does
(`--eps 1e-5`, `--noise-type uniform`, `--r3f-lambda 1.0`). The noised forward starts from the
detached output, as fairseq's `token_embeddings.detach().clone() + noise`: through the noised
copy the KL trains the network above the site and nothing at or below it (which it reaches
through the clean prediction only); `detach=False` sends it there too. A fresh draw each noised
forward; training only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from mat.config import RADII, check_choice, check_number
from mat.perturbation import Perturbation
from mat.schedule import R3F_SCHEDULE
from mat.smart import _rms
from mat.update import group_dims

SIZES = ("entry", "group")


class _ZeroGradient(torch.autograd.Function):
    """The identity forward, a zero gradient backward: a detach that keeps the graph."""

    @staticmethod
    def forward(ctx: Any, y: torch.Tensor) -> torch.Tensor:
        return y.view_as(y)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(grad)


@dataclass(frozen=True)
class R3FConfig:
    """R3F's hyper-parameters (fairseq's defaults).

    >>> R3FConfig().eps, R3FConfig().noise, R3FConfig().detach
    (1e-05, 'uniform', True)
    """

    eps: float = 1e-5  # uniform: U(-eps, eps) per entry; normal: N(0, eps^2)
    noise: str = "uniform"  # "uniform" or "normal" (fairseq's --noise-type)
    weight: float = 1.0  # lambda, the symmetric KL's weight (fairseq's --r3f-lambda)
    granularity: str = "sample"  # the group r and `size="group"` are taken over
    radius: str = "absolute"  # "relative": eps times the group's RMS (r / sqrt(entries)), or
    # with size "group" times r
    size: str = "entry"  # "entry": eps sizes each entry (fairseq); "group": eps is the expected
    # norm of a group's noise, its real entries n sharing it (bound eps sqrt(3 / n), std
    # eps / sqrt(n)): what budget= sets
    detach: bool = True  # the noised pass adds the noise to the detached output (fairseq)

    def __post_init__(self) -> None:
        check_number("R3F", "eps", self.eps)
        check_number("R3F", "weight", self.weight)
        check_choice("R3F", "noise", self.noise, ("uniform", "normal"))
        check_choice("R3F", "granularity", self.granularity, ("sample", "token"))
        check_choice("R3F", "radius", self.radius, RADII)
        check_choice("R3F", "size", self.size, SIZES)
        if not isinstance(self.detach, bool):
            raise ValueError(f"R3F config: detach must be true or false, got {self.detach!r}")


class R3F(Perturbation):
    """R3F's noise on any module's output: a fresh draw every armed training forward.

    Args:
        module: the module whose output gets the noise.
        seed: seeds the noise, drawn from the site's own generator.
        name: the site's name in messages and stats; None is the module's class name.
        config: an `R3FConfig`, instead of the keywords.
        **options: `R3FConfig`'s fields (eps, noise, weight, ...), and `budget`.

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = R3F(emb, eps=0.1)
    >>> with pert.armed():
    ...     noisy = emb(torch.tensor([[1, 2]]))
    >>> bool((noisy - emb.weight[[1, 2]]).abs().max() <= 0.1)
    True
    >>> pert.remove()
    """

    method = "r3f"
    config_class = R3FConfig
    schedule = R3F_SCHEDULE
    default_steps = None

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The noise's expected norm per group: eps = budget, size = "group".

        Args:
            budget: the noise's expected norm per group (a fraction of r when relative).
            options: the options given beside it: size "group" only.
        """
        if options.get("size", "group") != "group":
            raise ValueError(
                "R3F: budget= is the noise's norm per group, and size='entry' sizes each entry; "
                "leave size out (budget sets 'group'), or give eps without a budget"
            )
        return {"eps": budget, "size": "group"}

    def _base(self, y: torch.Tensor) -> torch.Tensor:
        # Not y.detach(): the graph stays connected (DDP with find_unused_parameters, which
        # the Hugging Face Trainer turns on, would otherwise see the site's parameters unused
        # in the last forward and then get their gradient from the clean one), the gradient
        # that flows back is zero: what fairseq's detach() gives, parameter by parameter.
        return _ZeroGradient.apply(y) if self.config.detach else y

    def _added(self, y: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        noise = self.draw(y.shape, cfg.noise, y.device)
        if cfg.size == "entry":
            size = cfg.eps * _rms(self._scale, self.entries(noise))
        else:
            spread = 3**0.5 if cfg.noise == "uniform" else 1.0  # U(-1, 1)'s RMS is 1 / sqrt(3)
            size = cfg.eps * spread / self._real_entries(y).sqrt()
            size = size if self._scale is None else size * self._scale
        self._leaf = noise.mul_(size)
        return self._leaf

    def _real_entries(self, y: torch.Tensor) -> torch.Tensor:
        """n: each group's real (unpadded) entries, broadcastable against y."""
        ones = torch.ones_like(y, dtype=torch.float32)
        if self._pass_mask is not None:
            ones = ones * self._pass_mask
        dims = group_dims(self.granularity, y.ndim)
        return ones.sum(dim=dims, keepdim=True).clamp_min(1.0)

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        # Never reached: the noise is drawn afresh each forward and takes no gradient, so
        # update() returns False before stepping. Nothing to ascend.
        return None
