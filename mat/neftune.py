"""NEFTune (Jain et al., ICLR 2024): uniform noise of magnitude alpha / sqrt(L * d), in training.

Anchor: Hugging Face `transformers/integrations/neftune.py` (`neftune_post_forward_hook`):
`U(-alpha / sqrt(L * d), alpha / sqrt(L * d))` added to the input embeddings while the module is
in training mode, L * d the output's entries per sample (padding included, as there; the noise
itself is masked off padded positions). On packed rows (`set_positions`) L is each sequence's
own length, where that hook takes the row's (all its sequences together). No extra pass: the
"noise" schedule is one forward and one backward. The paper's alpha: 5, 10 or 15.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mat.config import RADII, check_choice, check_number
from mat.perturbation import Perturbation
from mat.schedule import NOISE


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

    Args:
        module: the module whose output gets the noise.
        seed: seeds the noise, drawn from the site's own generator.
        name: the site's name in messages and stats; None is the module's class name.
        config: a `NEFTuneConfig`, instead of the keywords.
        **options: `NEFTuneConfig`'s fields (alpha, radius), and `budget`.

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
    schedule = NOISE
    default_steps = None

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """alpha = budget * sqrt(3): U(-1, 1) * alpha / sqrt(L d) has norm alpha / sqrt(3) over
        a sample's L d entries. L counts padded positions (as Hugging Face's hook does), so a
        padded sample gets less: budget * sqrt(real / all entries); a packed sequence's L is
        its own length, so each gets the budget.

        Args:
            budget: the noise's expected norm per sample (a fraction of r when relative).
            options: the options given beside it (none changes the map).
        """
        return {"alpha": budget * 3**0.5}

    def _added(self, y: torch.Tensor) -> torch.Tensor:
        entries = self.entries(y)  # L d per sample; on packed rows per sequence, (S, 1, 1)
        root = math.sqrt(entries) if isinstance(entries, float) else entries.sqrt()
        magnitude = self.config.alpha / root
        noise = self.draw(y.shape, "uniform", y.device)
        self._leaf = noise.mul_(magnitude if self._scale is None else magnitude * self._scale)
        return self._leaf

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        # Never reached: the noise is drawn afresh each forward and takes no gradient, so
        # update() returns False before stepping. Nothing to ascend.
        return None
