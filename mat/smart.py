"""SMART / ALUM (Jiang et al., ACL 2020; Liu et al., 2020): smoothness against the clean logits.

Anchor: namisan/mt-dnn `mt_dnn/perturbation.py` (`SmartPerturbation`). Its schedule
(`mat.SMART_SCHEDULE`): a clean pass (task loss, backpropagated; its logits detached), then
`ascent_steps` probe passes that each take the gradient of the symmetric KL between perturbed
and clean logits, summed over rows as mt-dnn's `stable_kl(..., reduce=False)` is, with respect
to delta alone (`torch.autograd.grad`: no parameter gradients), and a final pass whose
`weight` * symmetric KL (averaged over rows) is backpropagated.

One step moves delta along the gradient normalised per group in `norm_p` (SMART's Algorithm
1: g / ||g||, the inf norm by default, L2, or sign for "l1"), then normalises the sum as mt-dnn
does: delta <- eps * normalise(delta + step_size * g / ||g||), so delta ends with length `eps` in
that norm (mt-dnn's eps is 1, implicitly: it divides by the norm). mt-dnn adds the raw
`step_size * g` instead (`raw_step=True`); the gradient of a KL at the clean point is the
curvature times the tiny start, so on a fitted model that sum points where the random start
did (cosine 1.0000 at step_size up to 10) and SMART is noise plus a KL term. mt-dnn skips the
term when the gradient is not finite; so does the trainer. Where mt-dnn's symmetric criterion
also sends the backward KL's gradient through the clean logits, here the clean logits are
detached (the perturbed prediction is pulled towards the clean one, as in `symmetric_kl`).

With a relative radius every size is a fraction of the group's clean norm r: the start
noise_var * r / sqrt(entries) per entry, the step step_size * r and the length eps * r.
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
    step_size: float = 1e-3  # delta + step_size * g / ||g||, before the normalisation
    eps: float = 1.0  # the length delta is normalised to, in norm_p (mt-dnn: 1)
    norm_p: str = "inf"  # "inf": x / (max |x| + guard); "l2": x / (||x|| + guard); "l1": sign
    granularity: str = "token"  # "token": normalised per position (mt-dnn's norm_level 0);
    # "sample": per sample (norm_level 1)
    ascent_steps: int = 1  # probe passes (mt-dnn's K; ALUM uses 1)
    weight: float = 1.0  # the regulariser's weight (mt-dnn's adv_alpha; ALUM pre-training: 10)
    guard: float = 1e-6  # added to the norm before dividing (mt-dnn's epsilon)
    radius: str = "absolute"  # "relative": eps and step_size times the clean norm r of the
    # group, noise_var times the group's RMS (r / sqrt(entries))
    raw_step: bool = False  # True: mt-dnn's step, delta + step_size * g with g unnormalised

    def __post_init__(self) -> None:
        for field in ("noise_var", "step_size", "eps", "weight", "guard"):
            check_number("SMART", field, getattr(self, field))
        check_choice("SMART", "norm_p", self.norm_p, NORM_PS)
        check_choice("SMART", "granularity", self.granularity, ("token", "sample"))
        check_choice("SMART", "radius", self.radius, RADII)
        if not isinstance(self.raw_step, bool):
            raise ValueError(f"SMART config: raw_step must be true or false, got {self.raw_step!r}")
        if not (isinstance(self.ascent_steps, int) and self.ascent_steps >= 1):
            raise ValueError(
                f"SMART config: ascent_steps must be an int >= 1, got {self.ascent_steps!r}"
            )


class SMART(Perturbation):
    """SMART's perturbation on any module's output (the trainer runs its schedule).

    Args:
        module: the module whose output gets delta.
        seed: seeds the noise delta starts from, drawn from the site's own generator.
        name: the site's name in messages and stats; None is the module's class name.
        config: a `SMARTConfig`, instead of the keywords.
        **options: `SMARTConfig`'s fields (noise_var, step_size, eps, ...), and `budget`.

    >>> emb = torch.nn.Embedding(10, 4)
    >>> pert = SMART(emb, norm_p="l2", eps=0.5)
    >>> with pert.armed():
    ...     emb(torch.tensor([[1, 2]])).pow(2).sum().backward()
    >>> pert.update(), [round(x, 2) for x in pert.delta.norm(dim=-1)[0].tolist()]
    (True, [0.5, 0.5])
    >>> pert.remove()
    """

    method = "smart"
    config_class = SMARTConfig
    schedule = SMART_SCHEDULE
    default_steps = None

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The length delta is normalised to, in L2, and a step of that length: eps =
        step_size = budget, norm_p = "l2".

        Args:
            budget: eps and step_size (fractions of r when relative).
            options: the options given beside it: norm_p l2 only.
        """
        l2_budget_only(cls.__name__, options, "norm_p")
        return {"eps": budget, "step_size": budget, "norm_p": "l2"}

    def _init_delta(self, y: torch.Tensor) -> torch.Tensor:
        noise = self.masked(self.draw(self.shape_for(y), "normal", y.device))
        return noise.mul_(self.config.noise_var * _rms(self._scale, self.entries(noise)))

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        cfg, delta = self.config, self.delta
        assert delta is not None  # update() steps only after a forward made it
        dims = group_dims(cfg.granularity, grad.ndim)
        if not cfg.raw_step:
            # Scaled to O(1) first: a confident model's KL gradient can be 1e-20, below the guard.
            tiny = torch.finfo(grad.dtype).tiny
            grad = grad / grad.abs().amax(dim=dims, keepdim=True).clamp_min(tiny)
            grad = _unit(grad, cfg.norm_p, dims, tiny)
        step = cfg.step_size if scale is None else cfg.step_size * scale
        x = delta + grad * step
        direction = _unit(x, cfg.norm_p, dims, cfg.guard)
        delta.copy_(direction.mul_(cfg.eps if scale is None else cfg.eps * scale))


def _unit(x: torch.Tensor, norm_p: str, dims: tuple[int, ...], guard: float) -> torch.Tensor:
    """x over its norm per group (inf: the largest |entry|; l2; l1: the sign), guard added."""
    if norm_p == "l1":
        return x.sign()
    if norm_p == "l2":
        return x / (group_norm(x, dims) + guard)
    return x / (x.abs().amax(dim=dims, keepdim=True) + guard)


def _rms(scale: torch.Tensor | None, entries: float | torch.Tensor) -> float | torch.Tensor:
    """1, or with a relative radius the group's RMS: r / sqrt(entries per group), the entries
    `Perturbation.entries` counts (a packed sequence's own, not its unpacked row's).

    >>> _rms(None, 4.0), _rms(torch.tensor(6.0), 4.0).item()
    (1.0, 3.0)
    """
    if scale is None:
        return 1.0
    return scale / entries**0.5
