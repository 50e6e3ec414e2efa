"""What a `Schedule` sees of a step: the trainer's tools (`Trainer`) and its sites (`Site`).

`AdversarialTrainer` and `Perturbation` satisfy these protocols by their shape, without
inheriting from them, so `mat.schedule` names them without importing `mat.trainer` or
`mat.perturbation` (which import it): the imports of `mat` go one way. A plugin's schedule may
use exactly these members; the trainer has more, which are its own.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import torch

# The user's forward on the current batch: the scalar task loss, or (loss, logits).
Closure = Callable[[], "torch.Tensor | tuple[torch.Tensor, torch.Tensor]"]


class Site(Protocol):
    """What a schedule reads and calls on one site (a `mat.Perturbation`)."""

    @property
    def method(self) -> str:
        """The method's registry name, for errors ("" for an unregistered class)."""

    @property
    def config(self) -> Any:
        """The method's config; schedules read their own fields of it (`weight`, ...)."""

    @property
    def clean_start(self) -> bool:
        """Whether an ascent's pass 0 adds zeros, so its loss is the clean loss."""

    @property
    def persistent(self) -> bool:
        """Whether delta carries over from batch to batch (granularity "universal")."""

    def arm(self, clean: bool = False) -> None:
        """Start adding delta (zeros if `clean`) in the next forwards."""

    def disarm(self) -> None:
        """Add nothing in the next forwards: the hook an exact no-op."""


class Trainer(Protocol):
    """The tools a schedule's `run` has of `mat.AdversarialTrainer` (see its methods)."""

    @property
    def sites(self) -> Mapping[str, Site]:
        """The sites, by name."""

    @property
    def share(self) -> float:
        """This batch's share of the optimizer step: the factor of every term a schedule adds."""

    def forward(self, closure: Closure, need_logits: bool) -> tuple[torch.Tensor, Any]:
        """Run the closure: its loss (checked finite) and logits (None if not returned)."""

    def backward(self, total: torch.Tensor, weight: float) -> None:
        """Backpropagate `weight` * total (through the loss scaler or the caller's backward)."""

    def update(self, weight: float, only_persistent: bool = False) -> None:
        """Step the deltas from the last backward of a loss weighted by `weight`."""

    def ascend(self, objective: torch.Tensor, times: float = 1.0) -> bool:
        """Step the deltas along the gradient of `times` * objective, no parameter gradient;
        False when one was not finite."""

    def norms(self) -> dict[str, tuple[float, float]]:
        """Per site, the mean group norm of what this pass added: absolute and relative."""

    def no_sync(self, active: bool = True) -> contextlib.AbstractContextManager:
        """The model's DDP `no_sync()`, for every forward+backward but a step's last."""

    def frozen_bn(self, active: bool = True) -> contextlib.AbstractContextManager:
        """Batch-norm running statistics restored on exit, for the extra passes."""
