"""Keep batch-norm running statistics as they were, across the extra adversarial passes."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

_STATS = ("running_mean", "running_var", "num_batches_tracked")


@contextlib.contextmanager
def frozen_batchnorm_stats(model: nn.Module | None) -> Iterator[None]:
    """Restore every batch-norm layer's running statistics on exit.

    Snapshot-and-restore works for any momentum (including the cumulative `momentum=None`) and
    any torch version, unlike toggling `track_running_stats`. The normalisation itself still
    uses batch statistics, as in any training-mode pass.

    Args:
        model: the module whose batch-norm layers (itself included) are restored; None: none.

    >>> bn = nn.BatchNorm1d(2)
    >>> with frozen_batchnorm_stats(bn):
    ...     _ = bn(torch.randn(4, 2))
    >>> bn.running_mean.tolist(), int(bn.num_batches_tracked)
    ([0.0, 0.0], 0)
    """
    if model is None:
        yield
        return
    saved = []
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            for stat in _STATS:
                buf = getattr(module, stat, None)
                if buf is not None:
                    saved.append((buf, buf.detach().clone()))
    try:
        yield
    finally:
        with torch.no_grad():
            for buf, value in saved:
                buf.copy_(value)
