"""MAT's hyper-parameters (`MomentConfig`), and the checks every method's config shares."""

from __future__ import annotations

import math
from dataclasses import dataclass

GRANULARITIES = ("sample", "token", "universal")
RADII = ("absolute", "relative")
DIRECTIONS = ("moment", "random")


@dataclass(frozen=True)
class MomentConfig:
    """MAT's options for one site; see `MomentPerturbation` for the update.

    >>> MomentConfig(eps=0.5).granularity
    'sample'
    """

    eps: float = 1.0  # radius of the L2 (Frobenius) ball delta is projected onto
    step_size: float = 1.0  # alpha: length of each step D_t / ||D_t||_F (1.0 is the paper)
    lr: float = 1.0  # eta: cancels under the unit-norm step; kept so the maths reads like the paper
    betas: tuple[float, float] = (0.9, 0.999)  # rho1, rho2: moment smoothing, as in Adam
    eps_div: float = (
        1e-8  # inside sqrt(v_hat + eps_div), as the paper writes it (Adam puts it outside)
    )
    granularity: str = "sample"  # "sample": one delta per sample, reset per batch (the paper)
    # "token": like "sample" but the norm and the ball are per position (per last-axis vector)
    # "universal": one vector over the feature axis, shared by every sample and position, kept
    # across batches (the reference DialMAT code)
    init_std: float = 0.0  # >0: a fresh delta starts at N(0, init_std^2), drawn from the site's own
    # generator and projected into the ball; 0 starts at zero (the paper, HLSM-MAT, DialMAT)
    radius: str = "absolute"  # "absolute": eps and step_size are lengths (the paper); "relative":
    # fractions of the norm of the site's clean output, per group (sample, position; for
    # "universal" the mean norm of a position), so a model cannot outgrow the perturbation by
    # scaling its embeddings up
    direction: str = "moment"  # "moment": the paper's update; "random": a control that takes the
    # moment update's delta and keeps only its norm, per group, along a random Gaussian direction
    # (the site's generator), so it asks whether the adversarial direction or any noise helps

    def __post_init__(self) -> None:
        for field in ("eps", "step_size", "lr", "eps_div"):
            check_number("MAT", field, getattr(self, field))
        check_choice("MAT", "granularity", self.granularity, GRANULARITIES)
        betas = self.betas if isinstance(self.betas, (tuple, list)) else ()
        numbers = all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in betas)
        if len(betas) != 2 or not (numbers and all(0.0 <= b < 1.0 for b in betas)):
            raise ValueError(f"MAT config: betas must be two numbers in [0, 1), got {self.betas!r}")
        check_choice("MAT", "radius", self.radius, RADII)
        check_choice("MAT", "direction", self.direction, DIRECTIONS)
        check_number("MAT", "init_std", self.init_std, strict=False)
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))


def check_choice(method: str, field: str, value: object, valid: tuple[str, ...]) -> None:
    """A config field that must be one of `valid`: an error naming the method and the field."""
    if value not in valid:
        raise ValueError(f"{method} config: unknown {field} {value!r}; valid: {', '.join(valid)}")


def check_number(
    method: str, field: str, value: object, minimum: float = 0.0, strict: bool = True
) -> None:
    """A config field that must be a finite number above (or, not strict, at least) `minimum`.

    Every numeric option of every method comes through here: an infinite radius or step is
    refused with the others, since its first step would make delta (and the loss) NaN.

    >>> check_number("FreeLB", "adv_lr", float("inf"))
    Traceback (most recent call last):
    ...
    ValueError: FreeLB config: adv_lr must be a number > 0 and finite, got inf
    """
    ok = (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (value > minimum if strict else value >= minimum)
    )
    if not ok:
        sign = ">" if strict else ">="
        raise ValueError(
            f"{method} config: {field} must be a number {sign} {minimum:g} and finite, "
            f"got {value!r}"
        )


def l2_budget_only(method: str, options: dict, field: str = "norm") -> None:
    """budget= is an L2 norm per group; a Linf ball (or an inf-norm step) has none to map."""
    if options.get(field, "l2") != "l2":
        raise ValueError(
            f"{method}: budget= is an L2 norm per group, and {field}={options[field]!r} is "
            f"not; set that norm's own sizes instead, or use {field}='l2'"
        )
