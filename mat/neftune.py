"""NEFTune (Jain et al., ICLR 2024): uniform noise of magnitude alpha / sqrt(L * d), in training.

Anchor: Hugging Face `transformers/integrations/neftune.py` (`neftune_post_forward_hook`):
`U(-alpha / sqrt(L * d), alpha / sqrt(L * d))` added to the input embeddings while the module is
in training mode, L * d the output's entries per sample (padding included, as there). No extra
pass: the "noise" schedule is one forward and one backward. The paper's alpha: 5, 10 or 15.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mat.config import RADII, check_choice, check_number
from mat.perturbation import Perturbation


@dataclass(frozen=True)
class NEFTuneConfig:
    """NEFTune's one hyper-parameter (the paper's smallest alpha, 5, by default).

    >>> NEFTuneConfig().alpha
    5.0
    """

    alpha: float = 5.0  # the noise is U(-1, 1) * alpha / sqrt(L * d)
    radius: str = "absolute"  # "relative": times r, the clean output's norm per sample

    def __post_init__(self) -> None:
        check_number("NEFTune", "alpha", self.alpha)
        check_choice("NEFTune", "radius", self.radius, RADII)
        object.__setattr__(self, "alpha", float(self.alpha))


class NEFTune(Perturbation):
    """NEFTune's noise on any module's output: a fresh draw every armed training forward.

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = NEFTune(emb, alpha=2.0)
    >>> with pert.armed():
    ...     noisy = emb(torch.tensor([[1, 2]]))
    >>> bool((noisy - emb.weight[[1, 2]]).abs().max() <= 2.0 / (2 * 4) ** 0.5)
    True
    >>> pert.remove()
    """

    method = "neftune"
    config_class = NEFTuneConfig
    schedule = "noise"
    default_steps = None

    def _added(self, y: torch.Tensor) -> torch.Tensor:
        entries = math.prod(y.shape[1:]) if y.ndim > 1 else 1
        magnitude = self.config.alpha / math.sqrt(entries)
        noise = self._draw(y.shape, "uniform", y.device)
        self._leaf = noise.mul_(magnitude if self._scale is None else magnitude * self._scale)
        return self._leaf

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        # Never reached: the noise is drawn afresh each forward and takes no gradient, so
        # update() returns False before stepping. Nothing to ascend.
        return None
