"""AdversarialTrainer: the passes, backward calls and delta updates of one training step."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from mat.batchnorm import frozen_batchnorm_stats
from mat.consistency import symmetric_kl
from mat.perturbation import Perturbation
from mat.update import mean_group_norm

MODES = ("ascent", "free")

Closure = Callable[[], "torch.Tensor | tuple[torch.Tensor, torch.Tensor]"]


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
    """Per site: the mean group norm of what the last pass added (MAT: at most the site's
    radius `eps`, or that fraction of the clean output's norm with a relative radius)."""
    skipped: dict[str, int]
    """Per site: updates skipped in this step because the delta's gradient was not finite."""
    passes: int
    """Forwards run (ascent: K; free mode and NEFTune: 1; SMART: 2 + its ascent steps; R3F:
    2). Backwards: the same in ascent and free mode, 1 for R3F and NEFTune, and for SMART one
    plus a delta-only gradient per probe."""


class AdversarialTrainer:
    """Runs an adversarial method around a user's forward, for one or several sites at once.

    `closure()` runs the forward on the current batch and returns the scalar task loss, or
    `(loss, logits)` when a term compares with the clean prediction (`kl_weight`, SMART, R3F).
    `step(closure)` runs the passes and their backward calls and updates every site's delta;
    the caller then calls `optimizer.step()` and `optimizer.zero_grad()` as usual. Parameter
    gradients are only ever added to, so the caller's gradient accumulation survives; nothing
    calls `zero_grad()` or `retain_graph`.

    The sites' method decides the schedule (`Perturbation.schedule`); all sites share one:
    - "ascent" (MAT, FreeLB, PGD, FGM, random), in `mode`:
      - "ascent" (FreeLB / HLSM-MAT): K = `steps` passes per batch (default: the methods' own,
        3; FGM's 2). Pass 0 adds zeros for MAT and PGD, so its loss is the clean loss and its
        gradient gives the first update (FreeLB's pass 0 carries its random start); pass k uses
        the delta after k updates. Each pass's loss is backpropagated with weight 1/K (pass 0:
        `clean_weight`/K), so parameter gradients are the mean over the passes. Per-sample
        deltas start afresh each batch.
      - "free" (the reference DialMAT code's intent): one pass per batch with the current
        delta, and one update from the gradient that same backward produced: no extra passes.
        It needs a delta that outlives the batch: every site granularity "universal".
    - "smart" (SMART/ALUM): a clean forward, the method's `ascent_steps` probe passes (each:
      symmetric KL of perturbed to clean logits, its gradient taken for the deltas alone, one
      update), a final perturbed forward, and one backward of `clean_weight` * clean loss +
      `weight` * the final symmetric KL (mt-dnn's order: one backward, the clean graph kept).
      A probe gradient that is not finite drops the term for that batch, as mt-dnn does.
    - "r3f": a clean and a noised forward and one backward of clean loss + `weight` *
      symmetric KL, the gradient through both predictions (fairseq's R3F).
    - "noise" (NEFTune): one noised pass, one backward.

    Options: `kl_weight` (ascent schedule) adds weight * symmetric_kl(perturbed logits, clean
    logits) to each perturbed pass (default 0: the paper has no such term; HLSM-MAT used 1.5).
    `scaler` is a `torch.amp.GradScaler`: losses are scaled for backward and delta gradients
    unscaled; a non-finite gradient skips that site's update and is counted. `model` is used
    for two things: under DDP every backward but the last runs in `no_sync()`, so a step costs
    one all-reduce; and `freeze_bn` (default: on when `model` is given) restores its batch-norm
    running statistics after each extra pass, so they move once per batch as in clean training.
    `freeze_bn=True` without `model` is an error: there would be nothing to freeze. Each site
    takes its key as its `name` (used in error messages); a site name or module given twice is
    an error.

    >>> from mat.moment import MomentPerturbation
    >>> model = nn.Sequential(nn.Embedding(10, 8), nn.Flatten(), nn.Linear(24, 2))
    >>> pert = MomentPerturbation(model[0], eps=0.1)
    >>> trainer = AdversarialTrainer({"tok": pert}, steps=3, mode="ascent")
    >>> x, y = torch.tensor([[1, 2, 3]]), torch.tensor([1])
    >>> stats = trainer.step(lambda: nn.functional.cross_entropy(model(x), y))
    >>> stats.passes, round(stats.delta_norm["tok"], 4)
    (3, 0.1)
    """

    def __init__(
        self,
        sites: Mapping[str, Perturbation] | Iterable[tuple[str, Perturbation]] | Perturbation,
        steps: int | None = None,
        mode: str | None = None,
        *,
        clean_weight: float = 1.0,
        kl_weight: float = 0.0,
        scaler: Any = None,
        model: nn.Module | None = None,
        freeze_bn: bool | None = None,
    ) -> None:
        self.sites = _named_sites(sites)
        self.schedule = _common(self.sites, "schedule", "schedules")
        if freeze_bn and model is None:
            raise ValueError(
                "AdversarialTrainer: freeze_bn=True needs model=, the module whose batch-norm "
                "statistics the extra passes must not move"
            )
        freeze_bn = model is not None if freeze_bn is None else freeze_bn
        if not clean_weight > 0:
            raise ValueError(
                f"AdversarialTrainer: clean_weight must be > 0 (pass 0's gradient is also the "
                f"first ascent direction), got {clean_weight!r}"
            )
        if kl_weight < 0:
            raise ValueError(f"AdversarialTrainer: kl_weight must be >= 0, got {kl_weight!r}")
        if self.schedule == "ascent":
            mode, steps = self._check_ascent(mode, steps, clean_weight, kl_weight)
        else:
            self._check_own_schedule(mode, steps, clean_weight, kl_weight)
        self.steps, self.mode = steps, mode
        self.clean_weight, self.kl_weight = float(clean_weight), float(kl_weight)
        self.scaler, self.model, self.freeze_bn = scaler, model, freeze_bn

    def _check_ascent(self, mode, steps, clean_weight, kl_weight) -> tuple[str, int]:
        mode = "ascent" if mode is None else mode
        if mode not in MODES:
            raise ValueError(
                f"AdversarialTrainer: unknown mode {mode!r}; valid: {', '.join(MODES)}"
            )
        if steps is None:
            steps = _common(self.sites, "default_steps", "default steps (K); pass steps=")
            steps = steps if mode == "ascent" else 1
        if mode == "ascent" and not (isinstance(steps, int) and steps >= 2):
            raise ValueError(
                f"AdversarialTrainer: ascent mode needs steps >= 2 (pass 0 is the clean pass), "
                f"got {steps!r}"
            )
        if clean_weight != 1.0 and not all(p.clean_start for p in self.sites.values()):
            raise ValueError(
                "AdversarialTrainer: clean_weight weighs a clean pass 0, and these sites' "
                "methods start perturbed (FreeLB); leave it at 1"
            )
        if mode == "free":
            if steps != 1:
                raise ValueError(f"AdversarialTrainer: free mode runs one pass, got steps={steps}")
            if kl_weight:
                raise ValueError(
                    "AdversarialTrainer: free mode has no clean pass to be consistent with; "
                    "set kl_weight=0"
                )
            per_batch = [n for n, p in self.sites.items() if not p.persistent]
            if per_batch:
                raise ValueError(
                    f"AdversarialTrainer: free mode carries delta from batch to batch, which needs "
                    f"granularity='universal'; sites {per_batch} are per-sample "
                    f"(use mode='ascent' for those)"
                )
        return mode, steps

    def _check_own_schedule(self, mode, steps, clean_weight, kl_weight) -> None:
        method = next(iter(self.sites.values())).method
        if mode is not None or steps is not None:
            raise ValueError(
                f"AdversarialTrainer: mode and steps are for ascent methods (moment, freelb, "
                f"pgd, fgm, random); {method!r} runs its own {self.schedule!r} schedule"
                + (" (its probe passes are SMART's ascent_steps)" if method == "smart" else "")
            )
        if kl_weight:
            raise ValueError(
                f"AdversarialTrainer: kl_weight is for ascent methods; {method!r} weighs its "
                f"own KL term with its config's weight"
            )
        if self.schedule == "noise" and clean_weight != 1.0:
            raise ValueError(f"AdversarialTrainer: {method!r} runs no clean pass to weigh")
        if self.schedule in ("smart", "r3f"):
            self.weight = _common(self.sites, "config.weight", "KL weights")
            self.probes = (
                _common(self.sites, "config.ascent_steps", "ascent_steps")
                if self.schedule == "smart"
                else 0
            )

    def step(
        self, closure: Closure, masks: Mapping[str, torch.Tensor | None] | None = None
    ) -> StepStats:
        """Run the passes for one batch; `masks` maps site names to padding masks for it."""
        unknown = sorted(set(masks or {}) - set(self.sites))
        if unknown:
            raise KeyError(f"masks given for unknown sites {unknown}; sites: {sorted(self.sites)}")
        skipped_before = {n: p.skipped for n, p in self.sites.items()}
        for name, pert in self.sites.items():
            pert.set_mask((masks or {}).get(name))
            if not pert.persistent:
                pert.reset()  # a new batch: per-sample deltas start again
        try:
            if self.schedule == "noise":
                losses, kls, norms = self._noise(closure)
            elif self.schedule != "ascent":
                losses, kls, norms = self._regularised(closure)
            elif self.mode == "free":
                losses, kls, norms = self._free(closure)
            else:
                losses, kls, norms = self._ascent(closure)
        finally:
            for pert in self.sites.values():
                pert.disarm()
                pert.set_mask(None)
        clean = losses[0] if self._has_clean_pass() else None
        perturbed = losses if clean is None else losses[1:] or losses
        return StepStats(
            clean_loss=clean,
            adv_loss=sum(perturbed) / len(perturbed),
            losses=tuple(losses),
            kl=sum(kls) / len(kls) if kls else None,
            delta_norm=norms,
            skipped={n: p.skipped - skipped_before[n] for n, p in self.sites.items()},
            passes=len(losses),
        )

    def _has_clean_pass(self) -> bool:
        if self.schedule == "ascent":
            return self.mode == "ascent" and all(p.clean_start for p in self.sites.values())
        return self.schedule != "noise"

    # -- the schedules -----------------------------------------------------------------------------

    def _free(self, closure: Closure) -> tuple[list[float], list[float], dict[str, float]]:
        for pert in self.sites.values():
            pert.arm()
        loss, _ = _loss_and_logits(closure(), need_logits=False)
        norms = self._norms()  # the delta this pass used
        self._backward(loss, weight=1.0)
        self._update(weight=1.0)
        return [float(loss.detach())], [], norms

    def _noise(self, closure: Closure) -> tuple[list[float], list[float], dict[str, float]]:
        for pert in self.sites.values():
            pert.arm()
        loss, _ = _loss_and_logits(closure(), need_logits=False)
        norms = self._norms()
        self._backward(loss, weight=1.0)
        return [float(loss.detach())], [], norms

    def _ascent(self, closure: Closure) -> tuple[list[float], list[float], dict[str, float]]:
        losses: list[torch.Tensor] = []
        kls: list[torch.Tensor] = []
        clean_logits = None
        norms: dict[str, float] = {}
        for k in range(self.steps):
            last = k == self.steps - 1
            for pert in self.sites.values():
                pert.arm(clean=k == 0 and pert.clean_start)
            sync = self._no_sync() if not last else contextlib.nullcontext()
            bn = frozen_batchnorm_stats(self.model if self.freeze_bn and k > 0 else None)
            with sync, bn:
                loss, logits = _loss_and_logits(closure(), need_logits=self.kl_weight > 0)
                total = loss
                if k == 0:
                    clean_logits = None if logits is None else logits.detach()
                    weight = self.clean_weight / self.steps
                else:
                    weight = 1.0 / self.steps
                    if self.kl_weight > 0:
                        kl = symmetric_kl(logits, clean_logits)
                        kls.append(kl.detach())
                        total = loss + self.kl_weight * kl
                if last:
                    norms = self._norms()
                self._backward(total, weight)
            losses.append(loss.detach())
            # After the last pass only a persistent delta has a future; per-sample ones are reset.
            if not last or any(p.persistent for p in self.sites.values()):
                self._update(weight, only_persistent=last)
        return [float(x) for x in losses], [float(x) for x in kls], norms

    def _regularised(self, closure: Closure) -> tuple[list[float], list[float], dict[str, float]]:
        """SMART and R3F: clean forward, probes (SMART), perturbed forward, one backward."""
        for pert in self.sites.values():
            pert.disarm()  # the clean pass: every hook an exact no-op
        loss, clean_logits = _loss_and_logits(closure(), need_logits=True)
        losses, dropped = [loss.detach()], False
        for _ in range(self.probes):
            for pert in self.sites.values():
                pert.arm()
            with self._no_sync(), self._frozen_bn():
                probe_loss, logits = _loss_and_logits(closure(), need_logits=True)
                objective = symmetric_kl(logits, clean_logits)
                leaves = {n: p._leaf for n, p in self.sites.items() if p._leaf is not None}
                scale = self.scaler.get_scale() if self.scaler is not None else 1.0
                scaled = objective * scale if scale != 1.0 else objective
                grads = torch.autograd.grad(scaled, list(leaves.values()), allow_unused=True)
            losses.append(probe_loss.detach())
            grad_of = dict(zip(leaves, grads))
            for name, pert in self.sites.items():
                before = pert.skipped
                if grad_of.get(name) is not None:
                    pert.update(grad_scale=scale, grad=grad_of[name])
                dropped = dropped or pert.skipped > before
            if dropped:
                break
        kls: list[torch.Tensor] = []
        norms = {n: 0.0 for n in self.sites}
        total = loss * self.clean_weight
        if not dropped:
            for pert in self.sites.values():
                pert.arm()
            with self._frozen_bn():
                adv_loss, logits = _loss_and_logits(closure(), need_logits=True)
            norms = self._norms()
            kl = symmetric_kl(logits, clean_logits, detach_target=self.schedule == "smart")
            kls.append(kl.detach())
            losses.append(adv_loss.detach())
            total = total + self.weight * kl
        self._backward(total, weight=1.0)
        return [float(x) for x in losses], [float(x) for x in kls], norms

    # -- pieces -----------------------------------------------------------------------------------

    def _frozen_bn(self) -> contextlib.AbstractContextManager:
        return frozen_batchnorm_stats(self.model if self.freeze_bn else None)

    def _backward(self, total: torch.Tensor, weight: float) -> None:
        scaled = total * weight
        if self.scaler is not None:
            scaled = self.scaler.scale(scaled)
        scaled.backward()

    def _update(self, weight: float, only_persistent: bool = False) -> None:
        # Divide out the pass weight and the loss scale: the moments see the gradient of the
        # pass's own objective, the same scale in every pass.
        scale = weight * (self.scaler.get_scale() if self.scaler is not None else 1.0)
        sync = dist.is_available() and dist.is_initialized()
        for pert in self.sites.values():
            if only_persistent and not pert.persistent:
                continue
            pert.update(grad_scale=scale, sync=sync)

    def _norms(self) -> dict[str, float]:
        norms = {}
        for name, pert in self.sites.items():
            added = pert.pass_delta
            norms[name] = 0.0 if added is None else mean_group_norm(added, pert.granularity)
        return norms

    def _no_sync(self) -> contextlib.AbstractContextManager:
        no_sync = getattr(self.model, "no_sync", None)
        return no_sync() if callable(no_sync) else contextlib.nullcontext()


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


def _common(sites: Mapping[str, Perturbation], attribute: str, what: str) -> Any:
    """The one value of `attribute` (dotted) that every site has; an error naming them if not."""
    values: dict[str, Any] = {}
    for name, pert in sites.items():
        value: Any = pert
        for part in attribute.split("."):
            value = getattr(value, part)
        values[name] = value
    if len(set(values.values())) > 1:
        listed = ", ".join(f"{n} ({sites[n].method}: {v!r})" for n, v in values.items())
        raise ValueError(f"AdversarialTrainer: the sites differ in {what}: {listed}")
    return next(iter(values.values()))
