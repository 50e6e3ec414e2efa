"""Schedules: which forwards, backwards and delta updates one training step runs for a method.

A method is a `Perturbation` (how its delta starts and moves) plus a `Schedule` (what a batch
runs). `AdversarialTrainer` asks its sites' schedule to `configure` itself from the trainer's
options, then calls `run(trainer, closure)` once per batch; it compares no schedule names, so a
plugin's method can bring a schedule of its own (a subclass of `Schedule`) and it runs through
`AdversarialTrainer`, the DialMAT policy and the Hugging Face trainer unchanged.

The built-ins are instances like any plugin's:

| schedule | methods | passes per batch | parameter gradients |
| --- | --- | --- | --- |
| `ASCENT` | moment, random, freelb, pgd, fgm | K, delta updated between | mean of K passes |
| `FREE` | moment, random (`mode="free"`) | 1, delta updated after it | that pass's |
| `SMART_SCHEDULE` | smart | clean, probes, final; 1 backward | clean + weight * KL |
| `R3F_SCHEDULE` | r3f | clean and noised; 1 backward | clean + weight * KL |
| `NOISE` | neftune | 1 noised | that pass's |

A schedule is a frozen dataclass: the instance a `Perturbation` class names is unconfigured
(its options at their defaults); `configure` returns a copy with the trainer's options checked
and filled in, which `AdversarialTrainer.schedule` holds.

>>> ASCENT.name, ASCENT.options
('ascent', ('steps', 'mode', 'clean_weight', 'kl_weight'))
>>> NOISE.configure({}, {}).needs_logits
False
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from mat.config import check_number
from mat.consistency import symmetric_kl
from mat.steps import Closure, Site, Trainer

MODES = ("ascent", "free")


@dataclass
class Passes:
    """What `Schedule.run` did on one batch; `AdversarialTrainer.step` turns it into `StepStats`.

    `losses` is every forward's task loss in order (floats, or detached scalar tensors: the
    trainer reads them once, at the end, so a GPU step syncs once); `clean` says whether
    `losses[0]` is a clean pass's; `kls` the KL terms of the passes that had one; `norms` each
    site's realised norm (`AdversarialTrainer.norms()`, taken at the pass whose delta the stats
    report).
    """

    losses: list[Any] = field(default_factory=list)  # every forward's task loss, in order
    kls: list[Any] = field(default_factory=list)  # the KL terms of the passes that had one
    norms: dict[str, tuple[float, float]] = field(default_factory=dict)  # per site: (abs, rel)
    clean: bool = False  # losses[0] is a clean pass's


@dataclass(frozen=True)
class Schedule(abc.ABC):
    """How one training step runs a method's passes; subclass it for a method of your own.

    Class attributes: `name` (shown by `dialmat perturbations` and in errors) and `options`
    (the `AdversarialTrainer` keywords it reads: any of steps, mode, clean_weight, kl_weight;
    the trainer refuses the others by name). Dataclass fields hold the configured values.
    Override:
    - `configure(sites, given)`: check `given` (the options the user set) against the sites and
      return the configured copy (`dataclasses.replace(self, ...)`); the default accepts the
      declared options and fills fields of the same names.
    - `needs_logits`: whether the closure must return `(loss, logits)`.
    - `run(trainer, closure)`: the passes of one batch, with the trainer's tools (all a
      schedule may use of it: `mat.steps.Trainer`, its sites' `mat.steps.Site`): `share` (the
      batch's share of the optimizer step under gradient accumulation: multiply every term the
      schedule adds to the loss by it, as the closure's loss comes divided already), `forward`
      (the closure, its output checked), `backward` (weighted, through the loss scaler or the
      caller's backward), `update` (deltas from the last backward), `ascend` (deltas from the
      gradient of an objective, no parameter gradients), `norms` (what each site added),
      `no_sync` (wrap every forward+backward but the last, so a step costs one DDP all-reduce)
      and `frozen_bn` (extra passes leave batch-norm statistics alone). Parameter gradients
      are only ever added to, never zeroed; no `retain_graph`.
    - `describe()`: one line for tables ("ascent K=3").

    A made-up schedule, two noised passes at half weight each, on NEFTune's noise:

    >>> import torch, mat
    >>> @dataclass(frozen=True)
    ... class Twice(Schedule):
    ...     name = "twice"
    ...     def run(self, trainer, closure):
    ...         done = Passes()
    ...         for _ in range(2):
    ...             for pert in trainer.sites.values():
    ...                 pert.arm()
    ...             loss, _ = trainer.forward(closure, need_logits=False)
    ...             done.norms = trainer.norms()
    ...             trainer.backward(loss, 0.5)
    ...             done.losses.append(float(loss.detach()))
    ...         return done
    >>> class TwiceNoised(mat.NEFTune):
    ...     schedule = Twice()
    >>> emb = torch.nn.Embedding(5, 4)
    >>> trainer = mat.AdversarialTrainer({"tok": TwiceNoised(emb, alpha=1.0)})
    >>> trainer.step(lambda: emb(torch.tensor([[1, 2]])).sum()).passes
    2
    """

    name: ClassVar[str] = ""
    options: ClassVar[tuple[str, ...]] = ()
    hint: ClassVar[str] = ""  # added to the error for an option it does not read

    def configure(self, sites: Mapping[str, Site], given: Mapping[str, Any]) -> Schedule:
        """The copy of this schedule that the trainer runs, `given` checked and filled in.

        Args:
            sites: the trainer's sites by name.
            given: the trainer options the user set (not None, not at a neutral value).
        """
        refuse_unknown(self, sites, given)
        fields = {f.name for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **{k: v for k, v in given.items() if k in fields})

    @property
    def needs_logits(self) -> bool:
        """Whether the closure must return `(loss, logits)` (a term compares with the clean
        prediction), not the loss alone."""
        return False

    @abc.abstractmethod
    def run(self, trainer: Trainer, closure: Closure) -> Passes:
        """Run one batch's passes; the trainer has reset and masked the sites, and disarms them
        afterwards.

        Args:
            trainer: the trainer's tools (`mat.steps.Trainer`): forward, backward, update...
            closure: the user's forward, to be run through `trainer.forward`.
        """

    def describe(self) -> str:
        return self.name


def refuse_unknown(schedule: Schedule, sites: Mapping[str, Site], given: Mapping[str, Any]) -> None:
    """An error naming the options `schedule` does not read, the methods and what it reads.

    Args:
        schedule: the schedule whose `options` are the valid ones.
        sites: the trainer's sites by name, whose methods the error names.
        given: the options the user set.
    """
    unknown = [k for k in given if k not in schedule.options]
    if unknown:
        methods = sorted({p.method or type(p).__name__ for p in sites.values()})
        takes = ", ".join(schedule.options) or "none"
        hint = f"; {schedule.hint}" if schedule.hint else ""
        raise ValueError(
            f"AdversarialTrainer: {', '.join(unknown)} not an option of the {schedule.name!r} "
            f"schedule that {', '.join(methods)} run(s) (its options: {takes}){hint}"
        )


def common(sites: Mapping[str, Site], attribute: str, what: str) -> Any:
    """The one value of `attribute` (dotted) that every site has; an error naming them if not.

    Args:
        sites: the trainer's sites by name.
        attribute: a site's attribute, dotted: "default_steps", "config.weight".
        what: the value in words, for the error.
    """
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


def check_clean_weight(value: Any) -> float:
    """`clean_weight` as a float, or an error: it must be a finite number > 0.

    Args:
        value: the weight given.
    """
    # > 0, not >= 0: pass 0's gradient is also the first ascent direction.
    check_number("AdversarialTrainer", "clean_weight", value)
    return float(value)


@dataclass(frozen=True)
class Ascent(Schedule):
    """K forward/backward passes per batch, the deltas updated between them (FreeLB, HLSM-MAT).

    Pass 0 adds zeros for methods with `clean_start` (MAT, PGD, FGM), so its loss is the clean
    loss and its gradient gives the first update; FreeLB's pass 0 carries its random start.
    Pass k uses the delta after k updates. Each pass's loss is backpropagated with weight 1/K
    (pass 0: `clean_weight`/K), so parameter gradients are the mean over the passes; with
    `kl_weight` > 0 each perturbed pass adds weight * symmetric_kl(its logits, the clean ones),
    times the trainer's `share` under gradient accumulation.
    Per-sample deltas start afresh each batch. `mode="free"` turns it into `FREE`.
    StepStats: `clean_loss` pass 0's (None without a clean start), `adv_loss` the mean of the
    others, `passes` K forwards and K backwards.
    """

    name: ClassVar[str] = "ascent"
    options: ClassVar[tuple[str, ...]] = ("steps", "mode", "clean_weight", "kl_weight")
    steps: int | None = None  # K, counting pass 0; None until configured (the methods' own)
    clean_weight: float = 1.0  # pass 0's weight: its loss is backpropagated times this / K
    kl_weight: float = 0.0  # each perturbed pass adds this * symmetric_kl(its, clean logits)

    def configure(self, sites: Mapping[str, Site], given: Mapping[str, Any]) -> Schedule:
        refuse_unknown(self, sites, given)
        mode = given.get("mode", "ascent")
        if mode not in MODES:
            raise ValueError(
                f"AdversarialTrainer: unknown mode {mode!r}; valid: {', '.join(MODES)}"
            )
        rest = {k: v for k, v in given.items() if k != "mode"}
        if mode == "free":
            return FREE.configure(sites, rest)
        steps = rest.get("steps")
        if steps is None:
            steps = common(sites, "default_steps", "default steps (K); pass steps=")
        if not (isinstance(steps, int) and steps >= 2):
            raise ValueError(
                f"AdversarialTrainer: ascent mode needs steps >= 2 (pass 0 is the clean pass), "
                f"got {steps!r}"
            )
        clean_weight = check_clean_weight(rest.get("clean_weight", 1.0))
        if clean_weight != 1.0 and not all(p.clean_start for p in sites.values()):
            raise ValueError(
                "AdversarialTrainer: clean_weight weighs a clean pass 0, and these sites' "
                "methods start perturbed (FreeLB); leave it at 1"
            )
        kl_weight = rest.get("kl_weight", 0.0)
        check_number("AdversarialTrainer", "kl_weight", kl_weight, strict=False)
        return dataclasses.replace(
            self, steps=steps, clean_weight=clean_weight, kl_weight=float(kl_weight)
        )

    @property
    def needs_logits(self) -> bool:
        return self.kl_weight > 0

    def describe(self) -> str:
        return f"ascent K={self.steps}"

    def run(self, trainer: Trainer, closure: Closure) -> Passes:
        assert self.steps is not None  # the trainer runs configured schedules only
        sites = trainer.sites.values()
        clean = all(p.clean_start for p in sites)
        done = Passes(clean=clean)
        clean_logits = None
        for k in range(self.steps):
            last = k == self.steps - 1
            for pert in sites:
                pert.arm(clean=k == 0 and pert.clean_start)
            with trainer.no_sync(not last), trainer.frozen_bn(k > 0):
                loss, logits = trainer.forward(closure, need_logits=self.kl_weight > 0)
                total = loss
                if k == 0:
                    clean_logits = None if logits is None else logits.detach()
                    weight = self.clean_weight / self.steps
                else:
                    weight = 1.0 / self.steps
                    if self.kl_weight > 0:
                        assert clean_logits is not None  # pass 0 asked for them, as this one
                        kl = symmetric_kl(logits, clean_logits)
                        done.kls.append(kl.detach())
                        # the KL is this batch's mean: its share of the step, as the loss
                        total = loss + (self.kl_weight * trainer.share) * kl
                if last:
                    done.norms = trainer.norms()
                trainer.backward(total, weight)
            done.losses.append(loss.detach())
            # After the last pass only a persistent delta has a future; per-sample ones are reset.
            if not last or any(p.persistent for p in sites):
                trainer.update(weight, only_persistent=last)
        return done


@dataclass(frozen=True)
class Free(Schedule):
    """One pass per batch with the current delta, and one update from the gradient that same
    backward produced (the reference DialMAT code's intent): no extra passes. The delta must
    outlive the batch: every site's granularity "universal". StepStats: no `clean_loss`,
    `adv_loss` the one pass's, `passes` 1."""

    name: ClassVar[str] = "free"
    options: ClassVar[tuple[str, ...]] = ("steps", "clean_weight", "kl_weight")

    def configure(self, sites: Mapping[str, Site], given: Mapping[str, Any]) -> Schedule:
        refuse_unknown(self, sites, given)
        if given.get("steps", 1) != 1:
            raise ValueError(
                f"AdversarialTrainer: free mode runs one pass, got steps={given['steps']}"
            )
        if given.get("kl_weight", 0):
            raise ValueError(
                "AdversarialTrainer: free mode has no clean pass to be consistent with; "
                "set kl_weight=0"
            )
        if check_clean_weight(given.get("clean_weight", 1.0)) != 1.0:
            raise ValueError("AdversarialTrainer: free mode runs no clean pass to weigh")
        per_batch = [n for n, p in sites.items() if not p.persistent]
        if per_batch:
            raise ValueError(
                f"AdversarialTrainer: free mode carries delta from batch to batch, which needs "
                f"granularity='universal'; sites {per_batch} are per-sample "
                f"(use mode='ascent' for those)"
            )
        return self

    @property
    def steps(self) -> int:
        return 1

    def run(self, trainer: Trainer, closure: Closure) -> Passes:
        for pert in trainer.sites.values():
            pert.arm()
        loss, _ = trainer.forward(closure, need_logits=False)
        norms = trainer.norms()  # the delta this pass used
        trainer.backward(loss, 1.0)
        trainer.update(1.0)
        return Passes(losses=[loss.detach()], norms=norms)


@dataclass(frozen=True)
class Noise(Schedule):
    """One noised pass, one backward (NEFTune). StepStats: `adv_loss` that pass's."""

    name: ClassVar[str] = "noise"

    def run(self, trainer: Trainer, closure: Closure) -> Passes:
        for pert in trainer.sites.values():
            pert.arm()
        loss, _ = trainer.forward(closure, need_logits=False)
        norms = trainer.norms()
        trainer.backward(loss, 1.0)
        return Passes(losses=[loss.detach()], norms=norms)


@dataclass(frozen=True)
class Regularised(Schedule):
    """A clean forward, `probes` ascent passes on the KL term (delta-only gradients), a final
    perturbed forward, and one backward of `clean_weight` * clean loss + `weight` * symmetric
    KL(final logits, clean logits), the KL times the trainer's `share` under accumulation.
    SMART (probes >= 1, the clean logits detached in the final term, mt-dnn's one backward)
    and R3F (no probe, the gradient through both predictions, fairseq's) are its two
    instances; `weight` and `probes` come from the sites' configs.

    A probe's objective is the symmetric KL summed over rows (mt-dnn's `stable_kl(...,
    reduce=False)`): each sample's delta then sees its own KL's gradient, whatever the batch
    size. A probe gradient that is not finite drops the term for that batch, as mt-dnn does.
    StepStats: `clean_loss` the clean pass's, `adv_loss` the mean task loss of the probes and
    the final pass, `kl` the final term (unweighted), `passes` probes + 2 forwards.
    """

    options: ClassVar[tuple[str, ...]] = ("clean_weight",)
    detach_target: bool = True  # the final KL's clean logits: detached (SMART) or not (R3F)
    probes: int | None = None  # from the sites' `config.ascent_steps` (0 without that field)
    weight: float | None = None  # from the sites' `config.weight`
    clean_weight: float = 1.0  # the clean loss's weight in the one backward

    def configure(self, sites: Mapping[str, Site], given: Mapping[str, Any]) -> Schedule:
        refuse_unknown(self, sites, given)
        first = next(iter(sites.values()))
        probes = (
            common(sites, "config.ascent_steps", "ascent_steps")
            if hasattr(first.config, "ascent_steps")
            else 0
        )
        return dataclasses.replace(
            self,
            probes=probes,
            weight=common(sites, "config.weight", "KL weights"),
            clean_weight=check_clean_weight(given.get("clean_weight", 1.0)),
        )

    @property
    def needs_logits(self) -> bool:
        return True

    def describe(self) -> str:
        if not self.probes:
            return self.name
        return f"{self.name}, {self.probes} probe{'s' if self.probes != 1 else ''}"

    def run(self, trainer: Trainer, closure: Closure) -> Passes:
        assert self.probes is not None and self.weight is not None  # configured schedules only
        sites = trainer.sites
        for pert in sites.values():
            pert.disarm()  # the clean pass: every hook an exact no-op
        loss, clean_logits = trainer.forward(closure, need_logits=True)
        done = Passes(losses=[loss.detach()], clean=True, norms=_zeros(sites))
        dropped = False
        for _ in range(self.probes):
            for pert in sites.values():
                pert.arm()
            with trainer.no_sync(), trainer.frozen_bn():
                probe_loss, logits = trainer.forward(closure, need_logits=True)
                rows = logits.numel() // max(1, logits.shape[-1])
                # summed over rows (mean * rows: a loss scaler scales the mean, not the sum)
                dropped = not trainer.ascend(symmetric_kl(logits, clean_logits), times=rows)
            done.losses.append(probe_loss.detach())
            if dropped:
                break
        total = loss * self.clean_weight
        if not dropped:
            for pert in sites.values():
                pert.arm()
            with trainer.frozen_bn():
                adv_loss, logits = trainer.forward(closure, need_logits=True)
            done.norms = trainer.norms()
            kl = symmetric_kl(logits, clean_logits, detach_target=self.detach_target)
            done.kls.append(kl.detach())
            done.losses.append(adv_loss.detach())
            total = total + (self.weight * trainer.share) * kl
        trainer.backward(total, 1.0)
        return done


@dataclass(frozen=True)
class SMARTSchedule(Regularised):
    """SMART's: probes, then the final KL with the clean logits detached."""

    name: ClassVar[str] = "smart"
    hint: ClassVar[str] = "its probes are the config's ascent_steps, its KL weight its weight"


@dataclass(frozen=True)
class R3FSchedule(Regularised):
    """R3F's: no probe, the final KL's gradient through both predictions."""

    name: ClassVar[str] = "r3f"
    hint: ClassVar[str] = "its KL weight is the config's weight"


def _zeros(sites: Mapping[str, Site]) -> dict[str, tuple[float, float]]:
    return {n: (0.0, 0.0) for n in sites}


ASCENT = Ascent()
FREE = Free()
NOISE = Noise()
SMART_SCHEDULE = SMARTSchedule(detach_target=True)
R3F_SCHEDULE = R3FSchedule(detach_target=False)
