"""SMART / ALUM (Jiang et al., ACL 2020; Liu et al., 2020): smoothness against the clean logits.

Anchor: namisan/mt-dnn `mt_dnn/perturbation.py` (`SmartPerturbation`). Its schedule
(`mat.SMART_SCHEDULE`): a clean pass (task loss, backpropagated; its logits detached), then
`ascent_steps` probe passes that each take the gradient of the symmetric KL between perturbed
and clean logits, summed over rows as mt-dnn's `stable_kl(..., reduce=False)` is, with respect
to delta alone (`torch.autograd.grad`: no parameter gradients), and a final pass whose
`weight` * symmetric KL (averaged over rows) is backpropagated.

One step is mt-dnn's: delta <- normalise(delta + step_size * g), the normalisation per token
(or per sample) by the inf norm (default), L2 norm, or sign ("l1"), so delta ends with length
`eps` in that norm (mt-dnn's eps is 1, implicitly: it divides by the norm). mt-dnn skips the
term when the gradient is not finite; so does the trainer. Where mt-dnn's symmetric criterion
also sends the backward KL's gradient through the clean logits, here the clean logits are
detached (the perturbed prediction is pulled towards the clean one, as in `symmetric_kl`).

With a relative radius every size is in units of the group's clean norm r: the start
noise_var * r / sqrt(entries) per entry, the length eps * r, and the step step_size * r^2 * g.
The step takes r^2 because the gradient scales as 1 / r: scale a model's embeddings by c (and
its next layer by 1 / c) and SMART finds the same direction, c times as long.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mat.config import RADII, check_choice, check_number, l2_budget_only
from mat.perturbation import Perturbation
from mat.schedule import SMART_SCHEDULE
from mat.update import group_dims, group_norm

NORM_PS = ("inf", "l2", "l1")


@dataclass(frozen=True)
class SMARTConfig:
    """SMART's hyper-parameters; the defaults are mt-dnn's (`SmartPerturbation` and
    `--adv_alpha`): noise 1e-5, step 1e-3, inf norm per token, one ascent step, weight 1.

    >>> SMARTConfig().norm_p, SMARTConfig().ascent_steps
    ('inf', 1)
    """

    noise_var: float = 1e-5  # the start: N(0, 1) * noise_var (mt-dnn's name; it is the std)
    step_size: float = 1e-3  # delta + step_size * g, before the normalisation
    eps: float = 1.0  # the length delta is normalised to, in norm_p (mt-dnn: 1)
    norm_p: str = "inf"  # "inf": x / (max |x| + guard); "l2": x / (||x|| + guard); "l1": sign
    granularity: str = "token"  # "token": normalised per position (mt-dnn's norm_level 0);
    # "sample": per sample (norm_level 1)
    ascent_steps: int = 1  # probe passes (mt-dnn's K; ALUM uses 1)
    weight: float = 1.0  # the regulariser's weight (mt-dnn's adv_alpha; ALUM pre-training: 10)
    guard: float = 1e-6  # added to the norm before dividing (mt-dnn's epsilon)
    radius: str = "absolute"  # "relative": eps times the clean norm r of the group, noise_var
    # times the group's RMS (r / sqrt(entries)), and step_size times r^2

    def __post_init__(self) -> None:
        for field in ("noise_var", "step_size", "eps", "weight", "guard"):
            check_number("SMART", field, getattr(self, field))
        check_choice("SMART", "norm_p", self.norm_p, NORM_PS)
        check_choice("SMART", "granularity", self.granularity, ("token", "sample"))
        check_choice("SMART", "radius", self.radius, RADII)
        if not (isinstance(self.ascent_steps, int) and self.ascent_steps >= 1):
            raise ValueError(
                f"SMART config: ascent_steps must be an int >= 1, got {self.ascent_steps!r}"
            )


class SMART(Perturbation):
    """SMART's perturbation on any module's output (the trainer runs its schedule).

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = SMART(emb, norm_p="l2", eps=0.5)
    >>> with pert.armed():
    ...     emb(torch.tensor([[1, 2]])).pow(2).sum().backward()
    >>> pert.update(), [round(x, 3) for x in pert.delta.norm(dim=-1)[0].tolist()]
    (True, [0.5, 0.5])
    >>> pert.remove()
    """

    method = "smart"
    config_class = SMARTConfig
    schedule = SMART_SCHEDULE
    default_steps = None

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The length delta is normalised to, in L2: eps = budget, norm_p = "l2". The step
        keeps its size: only the direction of delta + step_size * g survives normalising."""
        l2_budget_only(cls.__name__, options, "norm_p")
        return {"eps": budget, "norm_p": "l2"}

    def _init_delta(self, y: torch.Tensor) -> torch.Tensor:
        noise = self.masked(self.draw(self.shape_for(y), "normal", y.device))
        return noise.mul_(self.config.noise_var * _rms(self._scale, noise, self.granularity))

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        cfg = self.config
        step = cfg.step_size if scale is None else cfg.step_size * scale.square()
        x = self.delta + grad * step
        dims = group_dims(cfg.granularity, x.ndim)
        if cfg.norm_p == "l1":
            direction = x.sign()
        elif cfg.norm_p == "l2":
            direction = x / (group_norm(x, dims) + cfg.guard)
        else:
            direction = x / (x.abs().amax(dim=dims, keepdim=True) + cfg.guard)
        self.delta.copy_(direction.mul_(cfg.eps if scale is None else cfg.eps * scale))


def _rms(scale: torch.Tensor | None, x: torch.Tensor, granularity: str) -> float | torch.Tensor:
    """1, or with a relative radius the group's RMS: r / sqrt(entries per group)."""
    if scale is None:
        return 1.0
    dims = group_dims(granularity, x.ndim)
    entries = 1
    for d in dims:
        entries *= x.shape[d]
    return scale / entries**0.5
