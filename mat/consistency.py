"""The symmetric-KL consistency term between clean and perturbed predictions."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def symmetric_kl(logits: torch.Tensor, target_logits: torch.Tensor) -> torch.Tensor:
    """KL(p || q) + KL(q || p), averaged over all leading axes (rows), in float32.

    p = softmax(logits), q = softmax(target_logits) along the last axis. The target is detached:
    the term pulls the perturbed prediction towards the clean one, not the other way round
    (HLSM-MAT, SMART and R3F use this term; float32 as R3F does, so it is safe under AMP).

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
    q_log = F.log_softmax(target_logits.detach().float(), dim=-1).reshape(-1, logits.shape[-1])
    rows = p_log.shape[0]
    kl_pq = (p_log.exp() * (p_log - q_log)).sum() / rows
    kl_qp = (q_log.exp() * (q_log - p_log)).sum() / rows
    return kl_pq + kl_qp
