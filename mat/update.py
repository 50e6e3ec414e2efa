"""The MAT update of the paper, on plain tensors.

For one site, with g the gradient of the loss E with respect to delta and t the number of
*updates* so far (not of forward calls):

    m_t   = rho1 * m_{t-1} + (1 - rho1) * g
    v_t   = rho2 * v_{t-1} + (1 - rho2) * g^2
    m_hat = m_t / (1 - rho1^t)          v_hat = v_t / (1 - rho2^t)
    D_t   = eta * m_hat / sqrt(v_hat + eps_div)
    delta <- Proj_{||delta|| <= eps}(delta + alpha * D_t / ||D_t||_F)

The norms are per group: per sample (all axes but the first) for "sample", per position (the
last axis) for "token", over the whole tensor for "universal".

With `radius="relative"`, alpha and eps of a group are multiplied by r, the norm of the site's
clean output y over the same group (a sample's ||y_b||_F, a position's ||y_bl||; for
"universal", the mean ||y_bl|| over positions), detached: alpha r and eps r.
"""

from __future__ import annotations

import torch

from mat.config import MomentConfig


def group_dims(granularity: str, ndim: int) -> tuple[int, ...]:
    """The axes one norm is taken over, for a delta with `ndim` axes.

    Args:
        granularity: "sample" (all axes but the first), "token" (the last) or "universal" (all).
        ndim: delta's number of axes.

    >>> group_dims("sample", 3), group_dims("token", 3), group_dims("universal", 1)
    ((1, 2), (2,), (0,))
    """
    if granularity == "sample":
        return tuple(range(1, ndim))
    if granularity == "token":
        return (ndim - 1,)
    return tuple(range(ndim))


def group_norm(x: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """Frobenius norm of x over `dims`, kept broadcastable against x.

    Args:
        x: the tensor.
        dims: the axes of one group (`group_dims`); () is each entry's absolute value.
    """
    if not dims:  # a (B,) delta: each sample is one number
        return x.abs()
    return torch.linalg.vector_norm(x, dim=dims, keepdim=True)


def project_(delta: torch.Tensor, eps: float | torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """Project each group of delta onto the eps-ball, in place: times min(1, eps / norm); eps
    is one radius or one per group (broadcastable to delta).

    Args:
        delta: the tensor to project, in place.
        eps: the radius, or one per group.
        dims: the axes of one group (`group_dims`).
    """
    norm = group_norm(delta, dims)
    tiny = torch.finfo(delta.dtype).tiny  # a zero group stays zero instead of 0/0
    return delta.mul_((eps / norm.clamp_min(tiny)).clamp(max=1.0))


@torch.no_grad()
def moment_update_(
    delta: torch.Tensor,
    m: torch.Tensor,
    v: torch.Tensor,
    grad: torch.Tensor,
    t: int,
    config: MomentConfig,
    scale: torch.Tensor | None = None,
) -> None:
    """One MAT step, in place on delta, m and v. `t` is the 1-based count of this update.
    `scale` (r per group, broadcastable to delta) multiplies alpha and eps: the relative radius.

    m and v keep their raw (uncorrected) values; the bias-corrected ones are temporaries, so the
    correction never compounds from one step to the next (HLSM-MAT overwrote them).

    Args:
        delta: the perturbation, updated in place.
        m: the first moment, shaped like delta, updated in place.
        v: the second moment, shaped like delta, updated in place.
        grad: g, the gradient of the loss with respect to delta.
        t: the 1-based count of this update, for the bias correction.
        config: the site's `MomentConfig` (betas, lr, eps_div, step_size, eps, granularity).
        scale: r per group for a relative radius; None for an absolute one.

    >>> d, m, v = torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1, 2)
    >>> moment_update_(d, m, v, torch.tensor([[3.0, 4.0]]), 1, MomentConfig(eps=10.0))
    >>> [round(x, 4) for x in d[0].tolist()]  # D_1 = sign(g) here, then normalised to length 1
    [0.7071, 0.7071]
    """
    rho1, rho2 = config.betas
    m.mul_(rho1).add_(grad, alpha=1.0 - rho1)
    v.mul_(rho2).addcmul_(grad, grad, value=1.0 - rho2)
    m_hat = m / (1.0 - rho1**t)
    v_hat = v / (1.0 - rho2**t)
    direction = m_hat.mul_(config.lr).div_(v_hat.add_(config.eps_div).sqrt_())  # D_t
    dims = group_dims(config.granularity, delta.ndim)
    # The step has length alpha whatever eta is: eta only scales D_t, and the norm divides it out.
    tiny = torch.finfo(direction.dtype).tiny
    direction.div_(group_norm(direction, dims).clamp_min(tiny))
    if scale is None:
        delta.add_(direction, alpha=config.step_size)
        project_(delta, config.eps, dims)
    else:
        delta.add_(direction.mul_(scale * config.step_size))
        project_(delta, scale * config.eps, dims)


@torch.no_grad()
def normalised_step_(
    delta: torch.Tensor,
    grad: torch.Tensor,
    step: float | torch.Tensor,
    norm: str,
    dims: tuple[int, ...],
    guard: float = 1e-8,
) -> torch.Tensor:
    """delta += step * g / ||g|| per group, in place: the L2 norm (`norm="l2"`), the largest
    absolute entry (`"linf"`, FreeLB's Linf step), or the sign of g (`"sign"`, PGD's Linf step).
    `guard` bounds the norm from below (FreeLB's clamp at 1e-8), so a zero gradient stays put.

    Args:
        delta: the tensor to step, in place.
        grad: g, the gradient with respect to delta.
        step: the step's length, or one per group.
        norm: "l2", "linf" or "sign".
        dims: the axes of one group (`group_dims`).
        guard: the smallest norm divided by.

    >>> d = torch.zeros(1, 2)
    >>> normalised_step_(d, torch.tensor([[3.0, 4.0]]), 0.5, "l2", (1,)).tolist()
    [[0.30000001192092896, 0.4000000059604645]]
    """
    if norm == "sign":
        return delta.add_(grad.sign().mul_(step))
    if norm == "l2":
        size = group_norm(grad, dims)
    else:
        size = grad.abs().amax(dim=dims, keepdim=True) if dims else grad.abs()
    return delta.add_(grad / size.clamp_min(guard) * step)
