"""The symmetric-KL consistency term between clean and perturbed predictions."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def symmetric_kl(
    logits: torch.Tensor, target_logits: torch.Tensor, detach_target: bool = True
) -> torch.Tensor:
    """KL(p || q) + KL(q || p), averaged over all leading axes (rows), in float32.

    p = softmax(logits), q = softmax(target_logits) along the last axis. The target is detached
    by default: the term pulls the perturbed prediction towards the clean one, not the other way
    round (HLSM-MAT, SMART). R3F sends the gradient through both (`detach_target=False`).
    float32 as R3F computes it, so it is safe under AMP.

    Args:
        logits: the perturbed pass's logits, classes on the last axis.
        target_logits: the clean pass's, of the same shape.
        detach_target: no gradient through `target_logits`.

    >>> x = torch.tensor([[0.0, 1.0]])
    >>> float(symmetric_kl(x, x))
    0.0
    """
    if logits.shape != target_logits.shape:
        raise ValueError(
            f"symmetric_kl: logits {tuple(logits.shape)} and clean logits "
            f"{tuple(target_logits.shape)} differ in shape"
        )
    p_log = F.log_softmax(logits.float(), dim=-1).reshape(-1, logits.shape[-1])
    target = target_logits.detach() if detach_target else target_logits
    q_log = F.log_softmax(target.float(), dim=-1).reshape(-1, logits.shape[-1])
    rows = p_log.shape[0]
    kl_pq = (p_log.exp() * (p_log - q_log)).sum() / rows
    kl_qp = (q_log.exp() * (q_log - p_log)).sum() / rows
    return kl_pq + kl_qp
