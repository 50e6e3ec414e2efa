"""AdversarialTrainer: the passes, backward calls and delta updates of one training step."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from mat.batchnorm import frozen_batchnorm_stats
from mat.perturbation import Perturbation
from mat.schedule import MODES, Schedule
from mat.steps import Closure  # re-exported: its home was here

__all__ = [
    "MODES",
    "TRAINER_OPTIONS",
    "AdversarialTrainer",
    "Closure",
    "LossNotFiniteError",
    "StepStats",
]

# AdversarialTrainer's options that a user sets, the same words wherever a method is configured:
# its keywords, the run config's `mat.steps`, and the Hugging Face trainer's `trainer_options`.
# (sites, model, scaler and backward are what an integration that builds the trainer supplies.)
TRAINER_OPTIONS = ("steps", "mode", "clean_weight", "kl_weight", "freeze_bn")
NEUTRAL = {("clean_weight", 1.0), ("kl_weight", 0.0)}  # options that change nothing when given


class LossNotFiniteError(FloatingPointError, ValueError):
    """A pass of `AdversarialTrainer.step` met a NaN or infinite loss: the closure's, or the
    objective a schedule backpropagates (the loss plus a KL term). Raised before that
    backward, so no NaN or inf reaches a parameter's gradient from it (what earlier passes of
    the step backpropagated stays in `.grad`). A ValueError too: a diverged model, a bad batch
    or a perturbation too large for the model is the user's to fix, and is reported as such."""


@dataclass(frozen=True)
class StepStats:
    """What one `AdversarialTrainer.step` did (floats are detached Python numbers)."""

    clean_loss: float | None
    """The clean pass's task loss (ascent mode's pass 0, with a zero delta; SMART's and R3F's
    first forward); None where there is no clean pass: free mode, NEFTune, and FreeLB (its pass
    0 carries the random start)."""
    adv_loss: float
    """The mean task loss of the perturbed passes (ascent: 1..K-1, or all K without a clean
    pass; SMART: its probes and final pass; R3F: the noised pass; free mode, NEFTune: the one
    pass)."""
    losses: tuple[float, ...]
    """Every forward's task loss, in order: `losses[0] == clean_loss` when there is one."""
    kl: float | None
    """The mean symmetric-KL term over the perturbed passes that had one (`kl_weight` > 0;
    SMART's and R3F's final term, unweighted); None when there was none."""
    delta_norm: dict[str, float]
    """Per site: the mean group norm of what the hook added in the pass the step reports (the
    last perturbed one; padded positions add nothing and count nothing): the realised budget.
    MAT: at most the site's radius `eps`. 0.0 where the step has no perturbed pass to report
    (SMART when a probe's gradient was not finite and the term was dropped)."""
    delta_norm_relative: dict[str, float]
    """Per site: the same, each group's norm divided by r, the clean output's norm over that
    group (a sample's, a position's), then averaged: the budget relative to r."""
    skipped: dict[str, int]
    """Per site: updates skipped in this step because the delta's gradient was not finite."""
    passes: int
    """Forwards run (ascent: K; free mode and NEFTune: 1; SMART: 2 + its probes; R3F: 2).
    Backwards: the same in ascent and free mode, 1 for R3F and NEFTune, and for SMART one
    plus a delta-only gradient per probe."""

    @property
    def loss(self) -> float:
        """The step's loss for a training log: the clean pass's, the number plain training
        logs for the batch; the perturbed passes' mean where there is no clean pass."""
        return self.adv_loss if self.clean_loss is None else self.clean_loss


class AdversarialTrainer:
    """Runs an adversarial method around a user's forward, for one or several sites at once.

    `closure()` runs the forward on the current batch and returns the scalar task loss, or
    `(loss, logits)` when a term compares with the clean prediction (`needs_logits`: SMART,
    R3F, `kl_weight`). `step(closure)` runs the passes and their backward calls and updates
    every site's delta; the caller then calls `optimizer.step()` and `optimizer.zero_grad()` as
    usual. Parameter gradients are only ever added to, so the caller's gradient accumulation
    survives; nothing calls `zero_grad()` or `retain_graph`.

    The sites' method decides the schedule (`Perturbation.schedule`, a `mat.Schedule`); all
    sites share one, and it reads the options it declares (see `mat.schedule` for the
    built-ins and how to write one):
    - `ASCENT` (moment, random, freelb, pgd, fgm): `steps` = K passes (default: the method's
      own, 3; FGM's 2), `clean_weight` for pass 0, `kl_weight`, and `mode` "ascent" or "free"
      (`FREE`: one pass per batch, the delta carried over; every site "universal").
    - SMART's and R3F's: `clean_weight`; their probes and KL weight are the methods' configs.
    - `NOISE` (neftune): none.
    An option the schedule does not read is an error naming it, the schedule and its options.

    `kl_weight` (ascent) adds weight * symmetric_kl(perturbed logits, clean logits) to each
    perturbed pass (default 0: the paper has no such term; HLSM-MAT used 1.5). `scaler` is a
    `torch.amp.GradScaler`: losses are scaled for backward and delta gradients unscaled; a
    non-finite gradient skips that site's update and is counted. `model` is used for two
    things: under DDP every backward but the last runs in `no_sync()`, so a step costs one
    all-reduce; and `freeze_bn` (default: on when `model` is given) restores its batch-norm
    running statistics after each extra pass, so they move once per batch as in clean training.
    A loss that is not finite stops the step with `LossNotFiniteError` before its backward (the
    delta gradients that overflow under a `scaler` are not that: they skip, as above). A site
    whose module is in eval mode adds nothing (the hook is a no-op there): the first such step
    says so in a warning, once per trainer.
    `freeze_bn=True` without `model` is an error: there would be nothing to freeze. Each site
    takes its key as its `name` (used in error messages); a site name or module given twice is
    an error. `backward` is the caller's own backward, for loops that own it
    (`accelerator.backward`, a `LightningModule`'s `manual_backward`): each pass's weighted
    loss goes to it instead of `.backward()`, and since it scales the loss itself, pass the
    scaler it scales with as `scaler` (its scale divided out of the delta gradients), or none.

    Args:
        sites: the perturbations by name (a mapping or pairs), or one, named by its `name`.
        steps: K, the ascent schedule's passes; None is the method's own.
        mode: "ascent" (K passes a batch) or "free" (one pass, the delta carried over).
        clean_weight: the weight of pass 0, the clean one; None is the schedule's own.
        kl_weight: the symmetric KL's weight in each perturbed pass (ascent); None is 0.
        scaler: a `torch.amp.GradScaler`, or the one the caller's `backward` scales with.
        model: the model, for DDP's `no_sync()` and for `freeze_bn`.
        freeze_bn: restore batch-norm statistics after each extra pass; None is on with `model`.
        backward: the caller's backward, given each pass's weighted loss instead of `.backward()`.

    >>> from mat.moment import MomentPerturbation
    >>> model = nn.Sequential(nn.Embedding(10, 8), nn.Flatten(), nn.Linear(24, 2))
    >>> pert = MomentPerturbation(model[0], eps=0.1)
    >>> trainer = AdversarialTrainer({"tok": pert}, steps=3, mode="ascent")
    >>> x, y = torch.tensor([[1, 2, 3]]), torch.tensor([1])
    >>> stats = trainer.step(lambda: nn.functional.cross_entropy(model(x), y))
    >>> stats.passes, round(stats.delta_norm["tok"], 4), trainer.schedule.describe()
    (3, 0.1, 'ascent K=3')
    """

    def __init__(
        self,
        sites: Mapping[str, Perturbation] | Iterable[tuple[str, Perturbation]] | Perturbation,
        steps: int | None = None,
        mode: str | None = None,
        *,
        clean_weight: float | None = None,
        kl_weight: float | None = None,
        scaler: Any = None,
        model: nn.Module | None = None,
        freeze_bn: bool | None = None,
        backward: Callable[[torch.Tensor], Any] | None = None,
    ) -> None:
        self.sites = _named_sites(sites)
        if backward is not None and not callable(backward):
            raise TypeError(
                f"AdversarialTrainer: backward must be a callable taking the loss (e.g. "
                f"accelerator.backward, LightningModule.manual_backward), got "
                f"{type(backward).__name__}"
            )
        if freeze_bn is not None and not isinstance(freeze_bn, bool):
            raise TypeError(
                f"AdversarialTrainer: freeze_bn must be True, False or None (on when model= is "
                f"given), got {freeze_bn!r}"
            )
        if freeze_bn and model is None:
            raise ValueError(
                "AdversarialTrainer: freeze_bn=True needs model=, the module whose batch-norm "
                "statistics the extra passes must not move"
            )
        self.scaler, self.model, self._backward = scaler, model, backward
        self.share = 1.0  # this batch's share of the optimizer step (`step(share=)`)
        self._forwards = 0  # forwards of the step in progress, for LossNotFiniteError's message
        self._warned_eval = False
        self.freeze_bn = model is not None if freeze_bn is None else freeze_bn
        schedule = _one_schedule(self.sites)
        if not isinstance(schedule, Schedule):
            raise TypeError(
                f"AdversarialTrainer: {type(next(iter(self.sites.values()))).__name__}.schedule "
                f"must be a mat.Schedule instance (e.g. mat.ASCENT), got {schedule!r}"
            )
        # Given means set to something; a weight at its neutral value (clean_weight 1, kl_weight
        # 0) asks for nothing, so a shared option table works for every method.
        given = {"steps": steps, "mode": mode, "clean_weight": clean_weight}
        given = {k: v for k, v in {**given, "kl_weight": kl_weight}.items() if v is not None}
        given = {k: v for k, v in given.items() if (k, v) not in NEUTRAL}
        self.schedule: Schedule = schedule.configure(self.sites, given)

    # What the configured schedule says, for callers that print or check it.

    @property
    def needs_logits(self) -> bool:
        """Whether the closure must return `(loss, logits)` (SMART, R3F, `kl_weight` > 0)."""
        return self.schedule.needs_logits

    @property
    def steps(self) -> int | None:
        """K, the ascent schedule's passes (1 in free mode); None for the other schedules."""
        return getattr(self.schedule, "steps", None)

    @property
    def kl_weight(self) -> float:
        return float(getattr(self.schedule, "kl_weight", 0.0))

    def step(
        self,
        closure: Closure,
        masks: Mapping[str, torch.Tensor | None] | None = None,
        *,
        positions: Mapping[str, torch.Tensor | None] | None = None,
        share: float = 1.0,
    ) -> StepStats:
        """Run the passes for one batch; `masks` maps site names to padding masks for it.

        `positions` maps site names to the batch's position ids (B, L) when rows are packed,
        several sequences to a row (a position id restarting at 0 starts the next): every
        per-sample group is then a sequence's. `share` is this batch's weight in the optimizer
        step under gradient accumulation (1/k for one of k equal micro-batches): the terms the
        schedule adds (SMART's, R3F's and `kl_weight`'s KL) are multiplied by it, as the
        caller divides the closure's task loss, so a window of k batches of b moves the
        parameters as one batch of k*b does. The closure's loss is the caller's to divide.
        Under `backward=accelerator.backward` leave both alone (the loss whole, share 1):
        accelerate divides every loss it is given by its `gradient_accumulation_steps`.

        Args:
            closure: runs the forward on the batch; returns the loss, or `(loss, logits)`.
            masks: per site, a padding mask of its output's leading axes (1 where real).
            positions: per site, the position ids (B, L) of packed rows.
            share: this batch's share of the optimizer step, in (0, 1].
        """
        for what, given in (("masks", masks), ("positions", positions)):
            unknown = sorted(set(given or {}) - set(self.sites))
            if unknown:
                raise KeyError(
                    f"{what} given for unknown sites {unknown}; sites: {sorted(self.sites)}"
                )
        if not (isinstance(share, (int, float)) and 0 < share <= 1):
            raise ValueError(
                f"AdversarialTrainer.step: share must be in (0, 1] (this batch's share of the "
                f"optimizer step), got {share!r}"
            )
        self.share = float(share)
        self._forwards = 0
        self._warn_if_eval()
        skipped_before = {n: p.skipped for n, p in self.sites.items()}
        for name, pert in self.sites.items():
            pert.set_mask((masks or {}).get(name))
            if positions:
                pert.set_positions(positions.get(name))
            if not pert.persistent:
                pert.reset()  # a new batch: per-sample deltas start again
        try:
            done = self.schedule.run(self, closure)
        finally:
            for pert in self.sites.values():
                pert.disarm()
                pert.set_mask(None)
                if positions:
                    pert.set_positions(None)
        losses = [float(x) for x in done.losses]
        kls = [float(x) for x in done.kls]
        clean = losses[0] if done.clean else None
        perturbed = losses if clean is None else losses[1:] or losses
        norms = {n: done.norms.get(n, (0.0, 0.0)) for n in self.sites}
        return StepStats(
            clean_loss=clean,
            adv_loss=sum(perturbed) / len(perturbed),
            losses=tuple(losses),
            kl=sum(kls) / len(kls) if kls else None,
            delta_norm={n: v[0] for n, v in norms.items()},
            delta_norm_relative={n: v[1] for n, v in norms.items()},
            skipped={n: p.skipped - skipped_before[n] for n, p in self.sites.items()},
            passes=len(losses),
        )

    # -- the tools a Schedule runs its passes with -------------------------------------------

    def forward(self, closure: Closure, need_logits: bool) -> tuple[torch.Tensor, Any]:
        """Run the closure; its loss, and its logits (None when it returned the loss alone). A
        loss that is not finite raises `LossNotFiniteError`, before anything backpropagates it.

        Args:
            closure: runs the forward; returns the loss, or `(loss, logits)`.
            need_logits: the logits must come back: a closure that returns none is an error.
        """
        loss, logits = _loss_and_logits(closure(), need_logits)
        self._forwards += 1
        # The loss is read on the host once a pass (a device sync; backward's check of the total
        # follows with little left to wait for): the price of stopping a NaN before its
        # backward spreads it over every parameter's gradient.
        if not bool(torch.isfinite(loss.detach())):
            raise LossNotFiniteError(self._not_finite("the closure returned a loss of", loss))
        return loss, logits

    def backward(self, total: torch.Tensor, weight: float) -> None:
        """Backpropagate `weight` * total: through the caller's `backward` when given (which
        scales the loss itself, as `accelerator.backward` and Lightning's `manual_backward`
        do), else through the loss scaler, when there is one, and `.backward()`. A total that
        is not finite raises `LossNotFiniteError` instead (the loss is, so a term the schedule
        added to it is not: a KL term of logits that are not finite).

        Args:
            total: the pass's objective: its loss and the schedule's terms.
            weight: the pass's weight in the step.
        """
        if not bool(torch.isfinite(total.detach())):
            what = "the loss was finite, but the objective (it and the schedule's terms) is"
            raise LossNotFiniteError(self._not_finite(what, total))
        scaled = total * weight
        if self._backward is not None:
            self._backward(scaled)
            return
        if self.scaler is not None:
            scaled = self.scaler.scale(scaled)
        scaled.backward()

    def update(self, weight: float, only_persistent: bool = False) -> None:
        """Step every site (only the persistent ones, if asked) from the last backward of a
        loss weighted by `weight`.

        Args:
            weight: the weight that backward's loss had, divided out of the delta gradients.
            only_persistent: step only the sites whose delta is kept across batches.
        """
        # Divide out the pass weight and the loss scale: the moments see the gradient of the
        # pass's own objective, the same scale in every pass.
        scale = weight * self._loss_scale()
        sync = dist.is_available() and dist.is_initialized()
        for pert in self.sites.values():
            if only_persistent and not pert.persistent:
                continue
            pert.update(grad_scale=scale, sync=sync)

    def ascend(self, objective: torch.Tensor, times: float = 1.0) -> bool:
        """Step every site along the gradient of `times` * `objective` with respect to its
        delta alone (`torch.autograd.grad`: no parameter gradient, no graph kept). Under a loss
        scaler the objective itself is scaled and `times` applied to the gradient afterwards,
        so a sum over many rows (`times` = rows, the objective their mean) cannot overflow
        fp16. False when a site's gradient was not finite (its update skipped and counted).

        Args:
            objective: a scalar of the deltas (and the model's output).
            times: a factor for the gradient, applied after any loss scaling.
        """
        leaves = {
            n: p._leaf
            for n, p in self.sites.items()
            if p._leaf is not None and p._leaf.requires_grad  # noise-only sites have none
        }
        if not leaves:
            return True
        scale = self._loss_scale()
        if scale == 1.0:
            scaled, grad_scale = objective * times if times != 1.0 else objective, 1.0
        else:
            scaled, grad_scale = objective * scale, scale / times
        grads = torch.autograd.grad(scaled, list(leaves.values()), allow_unused=True)
        sync = dist.is_available() and dist.is_initialized()
        finite = True
        for name, grad in zip(leaves, grads):
            pert = self.sites[name]
            if grad is not None:
                before = pert.skipped
                pert.update(grad_scale=grad_scale, sync=sync, grad=grad)
                finite = finite and pert.skipped == before
        return finite

    def norms(self) -> dict[str, tuple[float, float]]:
        """Per site, the mean group norm of what the current pass added: absolute, and
        relative to the clean output's norm r of the same group."""
        return {name: pert.added_norms() for name, pert in self.sites.items()}

    def no_sync(self, active: bool = True) -> contextlib.AbstractContextManager:
        """The model's DDP `no_sync()` (nothing when `active` is False or there is no DDP).

        Args:
            active: whether to skip the gradient all-reduce at all.
        """
        no_sync = getattr(self.model, "no_sync", None)
        return no_sync() if active and callable(no_sync) else contextlib.nullcontext()

    def frozen_bn(self, active: bool = True) -> contextlib.AbstractContextManager:
        """Batch-norm running statistics restored on exit (with `freeze_bn` and `active`).

        Args:
            active: whether this pass's statistics are to be restored at all.
        """
        return frozen_batchnorm_stats(self.model if self.freeze_bn and active else None)

    def _loss_scale(self) -> float:
        return float(self.scaler.get_scale()) if self.scaler is not None else 1.0

    def _not_finite(self, what: str, value: torch.Tensor) -> str:
        """LossNotFiniteError's message: the value, the forward it came from, and what to do."""
        sites = self.sites.items()
        perturbed = [repr(n) for n, p in sites if p._armed and not p._clean and p.module.training]
        if perturbed:
            where = f"perturbed at {', '.join(perturbed)}"
            fix = "the perturbation is too large for the model: lower the budget (eps, step_size)"
        else:
            where = "the clean pass, nothing perturbed"
            fix = (
                "the model or the batch gives it: check the batch (an empty one's mean loss is "
                "nan) and the learning rate"
            )
        kept = " (what earlier passes backpropagated stays in .grad)" if self._forwards > 1 else ""
        return (
            f"AdversarialTrainer.step: {what} {float(value.detach())} in forward "
            f"{self._forwards} of the step ({where}); stopped before its backward, so it "
            f"reached no gradient{kept}; {fix}"
        )

    def _warn_if_eval(self) -> None:
        # A warning, not a refusal: a module's training flag is its owner's, and one kept in
        # eval mode on purpose (a frozen encoder's) cannot be told from a forgotten
        # model.train(). Either way the hook adds nothing there (eval mode is an exact no-op),
        # so the step's extra passes cost what they always do and perturb nothing: say it once.
        idle = [repr(n) for n, p in self.sites.items() if not p.module.training]
        if idle and not self._warned_eval:
            self._warned_eval = True
            warnings.warn(
                f"AdversarialTrainer.step: site(s) {', '.join(idle)} in eval mode, where the "
                f"hook adds nothing: this step runs the {self.schedule.describe()} schedule's "
                f"passes unperturbed there; call model.train() before step() (warned once)",
                stacklevel=3,
            )


def _loss_and_logits(out: Any, need_logits: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(out, (tuple, list)):
        if len(out) != 2:
            raise TypeError(f"closure must return loss or (loss, logits), got {len(out)} values")
        loss, logits = out
    else:
        loss, logits = out, None
    if not (isinstance(loss, torch.Tensor) and loss.ndim == 0 and loss.is_floating_point()):
        shape = tuple(loss.shape) if isinstance(loss, torch.Tensor) else ""
        raise TypeError(
            f"closure must return a scalar floating-point loss tensor (or (loss, logits)), "
            f"got {type(loss).__name__}{shape}"
        )
    if need_logits and not isinstance(logits, torch.Tensor):
        raise TypeError(
            "this step compares with the clean logits (kl_weight > 0, SMART, R3F): the closure "
            "must return (loss, logits)"
        )
    return loss, logits


def _named_sites(sites: Any) -> dict[str, Perturbation]:
    if isinstance(sites, Perturbation):
        pairs = [(sites.name, sites)]
    elif isinstance(sites, Mapping):
        pairs = list(sites.items())
    else:
        pairs = list(sites)
    if not pairs:
        raise ValueError("AdversarialTrainer needs at least one site (a mat.Perturbation)")
    named: dict[str, Perturbation] = {}
    seen_modules: dict[int, str] = {}
    for name, pert in pairs:
        if not isinstance(pert, Perturbation):
            raise TypeError(
                f"site '{name}': expected a mat.Perturbation (MomentPerturbation, FreeLB, ...), "
                f"got {type(pert).__name__}"
            )
        if name in named:
            raise ValueError(f"site name '{name}' used twice; each site needs its own name")
        other = seen_modules.get(id(pert.module))
        if other is not None:
            raise ValueError(
                f"sites '{other}' and '{name}' perturb the same module "
                f"({type(pert.module).__name__}); give each site its own module"
            )
        seen_modules[id(pert.module)] = name
        pert.name = name
        named[name] = pert
    return named


def _one_schedule(sites: Mapping[str, Perturbation]) -> Any:
    """The schedule every site's method names; an error listing them when they differ."""
    schedules = {n: type(p).schedule for n, p in sites.items()}
    if len(set(schedules.values())) > 1:  # frozen dataclasses: equal when alike
        listed = ", ".join(
            f"{n} ({sites[n].method}: {getattr(s, 'name', s)})" for n, s in schedules.items()
        )
        raise ValueError(f"AdversarialTrainer: the sites differ in schedules: {listed}")
    return next(iter(schedules.values()))
