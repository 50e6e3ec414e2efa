"""R3F (Aghajanyan et al., ICLR 2021): noise, and the symmetric KL to the clean logits.

Anchor: fairseq `examples/rxf/rxf_src/sentence_prediction_r3f.py`. No ascent: the "r3f" schedule
runs a clean forward and a noised forward and one backward of clean loss + weight * symmetric KL
(in float32), with gradients through both predictions, as fairseq does (`--eps 1e-5`,
`--noise-type uniform`, `--r3f-lambda 1.0`). A fresh draw each noised forward; training only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mat.config import RADII, check_choice, check_number
from mat.perturbation import Perturbation
from mat.smart import _rms


@dataclass(frozen=True)
class R3FConfig:
    """R3F's hyper-parameters (fairseq's defaults).

    >>> R3FConfig().eps, R3FConfig().noise
    (1e-05, 'uniform')
    """

    eps: float = 1e-5  # uniform: U(-eps, eps) per entry; normal: N(0, eps^2)
    noise: str = "uniform"  # "uniform" or "normal" (fairseq's --noise-type)
    weight: float = 1.0  # lambda, the symmetric KL's weight (fairseq's --r3f-lambda)
    granularity: str = "sample"  # the group r is taken over with a relative radius
    radius: str = "absolute"  # "relative": eps times the group's RMS (r / sqrt(entries))

    def __post_init__(self) -> None:
        check_number("R3F", "eps", self.eps)
        check_number("R3F", "weight", self.weight)
        check_choice("R3F", "noise", self.noise, ("uniform", "normal"))
        check_choice("R3F", "granularity", self.granularity, ("sample", "token"))
        check_choice("R3F", "radius", self.radius, RADII)


class R3F(Perturbation):
    """R3F's noise on any module's output: a fresh draw every armed training forward.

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
    schedule = "r3f"
    default_steps = None

    def _added(self, y: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        noise = self._draw(y.shape, cfg.noise, y.device)
        self._leaf = noise.mul_(cfg.eps * _rms(self._scale, noise, self.granularity))
        return self._leaf

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        # Never reached: the noise is drawn afresh each forward and takes no gradient, so
        # update() returns False before stepping. Nothing to ascend.
        return None
