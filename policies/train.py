"""Imitation training of the performer, with MAT at the config's sites; exact resume; DDP.

Every source of randomness is either derived from (seed, epoch, batch) — the batch order and
which answers a sample shows — or saved in the checkpoint — model and optimizer state, the
schedule, the MAT sites' state, torch's global RNG (dropout) — so a run killed at any point and
restarted reaches the same weights, bit for bit on CPU, as one that never stopped.

Under `torchrun` (torch.distributed initialised) each rank takes every world-th sample of each
global batch; losses are sums over steps divided by the *global* batch's counts and gradients
are summed over ranks (a DDP comm hook), so the update equals the single-process one.
"""

from __future__ import annotations

import functools
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

import mat
from encoders.progress import progress_bar
from policies import checkpoint
from policies.batch import choose_answers, collate
from policies.config import TrainConfig
from policies.data import Demo
from policies.distributed import all_ranks, barrier, gather, global_sum, rank_world, wrap_ddp
from policies.features import FeatureSource
from policies.maper import Inputs, MAPer, imitation_loss
from policies.overrides import differences, to_data
from policies.policy import Performer, PolicySpec

MAX_SKIPPED = 0.1  # of the updates: more skipped for a non-finite loss or gradient fails the run


class NonFiniteLossError(FloatingPointError):
    """Training skipped more than `MAX_SKIPPED` of its updates (a non-finite loss or gradient):
    the run is stopped, not saved as trained."""


@dataclass
class TrainState:
    """The counters a checkpoint restores (with the model, optimizer, schedule, MAT, RNG)."""

    epoch: int = 0  # the epoch in progress
    batch: int = 0  # batches of it already done
    step: int = 0  # optimizer steps (batches) done in all
    skipped: list[dict] = field(default_factory=list)  # batches whose loss was not finite
    history: list[dict] = field(default_factory=list)  # per epoch: train and val loss
    best: dict | None = None  # {"epoch", "val_loss"} of the weights kept
    epoch_losses: list[float] = field(default_factory=list)  # of the epoch in progress, so the
    epoch_norms: list[float] = field(default_factory=list)  # history is exact across a resume
    epoch_deltas: dict[str, list[float]] = field(default_factory=dict)  # each MAT site's
    # realised perturbation per step of the epoch
    epoch_relative: dict[str, list[float]] = field(default_factory=dict)  # the same, over r


def make_batch(
    demos: Sequence[Demo],
    source: FeatureSource,
    rows: Sequence[int],
    answers: Sequence[tuple[str, ...]],
    performer: Performer,
) -> tuple[Inputs, torch.Tensor, torch.Tensor]:
    chosen = [demos[i] for i in rows]
    return collate(
        chosen,
        answers,
        source.text,
        [source.frames(i) for i in rows],
        len(performer.spec.actions),
        len(performer.spec.objects),
    )


def counts(demos: Sequence[Demo]) -> tuple[int, int]:
    """(steps, interaction steps) of demos: the loss's denominators."""
    return sum(len(d.actions) for d in demos), sum(o >= 0 for d in demos for o in d.objects)


def train_performer(
    performer: Performer,
    config: TrainConfig,
    demos: Sequence[Demo],
    source: FeatureSource,
    val_demos: Sequence[Demo],
    val_source: FeatureSource,
    out: str | Path,
    progress: bool = True,
    max_batches: int | None = None,
    on_epoch: Callable[[list[dict]], None] | None = None,
) -> TrainState:
    """Train `performer.model` on `demos`, keep the weights with the lowest validation loss.

    Writes `out/last.pt` (resumable, every `checkpoint_every` steps and at each epoch's end) and
    `out/best.pt` (the selected weights); an existing `last.pt` is resumed. `max_batches` stops
    early, without selecting: `dialmat perf policies` times training batches with it.
    `on_epoch(history)` gets the history as each epoch ends, on rank 0 (a run's tracking): per
    epoch, train and validation loss, learning rate, gradient norm and, per MAT site, the mean
    realised perturbation (`delta_norm`, `delta_norm_relative`).

    Args:
        performer: the performer whose model is trained in place.
        config: the training config (epochs, batch size, optimiser, seed).
        demos: the training demos.
        source: the training demos' features.
        val_demos: the validation demos that select the weights.
        val_source: the validation demos' features.
        out: the directory of `last.pt` and `best.pt`.
        progress: show a progress bar (on rank 0).
        max_batches: stop after this many batches, without selecting; None trains to the end.
        on_epoch: called with the history as each epoch ends, on rank 0.
    """
    trainer = _Trainer(performer, config, len(demos), Path(out))
    trainer.resume()
    state = trainer.state
    shown = progress and trainer.rank == 0
    bar = progress_bar(
        total=trainer.total,
        initial=state.step,
        desc=f"training {performer.spec.variant}",
        unit="batch",
        disable=not shown,
    )
    done_batches = 0
    started = time.perf_counter()
    samples = 0
    size = config.batch_size
    try:
        while state.epoch < config.epochs:
            epoch_start = time.perf_counter()
            order = torch.randperm(len(demos), generator=_generator(config.seed, state.epoch, -1))
            performer.model.train()
            while state.batch < trainer.per_epoch:
                if max_batches is not None and done_batches >= max_batches:
                    return state
                rows = order[state.batch * size : (state.batch + 1) * size].tolist()
                loss_value = trainer.step(demos, source, rows)
                done_batches += 1
                samples += len(rows)
                rate = samples / max(time.perf_counter() - started, 1e-9)
                bar.update(1)
                bar.set_postfix(  # shown with the next redraw, not a redraw of its own
                    epoch=state.epoch,
                    loss=f"{loss_value:.3f}",
                    samples_s=f"{rate:.0f}",
                    refresh=False,
                )
                if state.step % config.checkpoint_every == 0:
                    trainer.save_last()
            trainer.end_epoch(val_demos, val_source)
            if on_epoch is not None and trainer.rank == 0:
                on_epoch(state.history)
            if shown:  # one line per epoch, above the bar
                bar.write(_epoch_line(state, time.perf_counter() - epoch_start), sys.stderr)
        if len(state.skipped) > MAX_SKIPPED * state.step:  # also when resumed at the end
            trainer.fail(state.step)
    finally:
        bar.close()
        trainer.close()
    return state


def _epoch_line(state: TrainState, seconds: float) -> str:
    row = state.history[-1]
    best = " (best so far)" if state.best and state.best["epoch"] == row["epoch"] else ""
    skipped = f"  skipped {row['skipped']}" if row.get("skipped") else ""
    return (
        f"epoch {row['epoch']}: train loss {row['train_loss']:.4f}  val loss "
        f"{row['val_loss']:.4f}  lr {row['lr']:.2e}  {seconds:.1f} s{skipped}{best}"
    )


def make_mat(
    model: MAPer, spec: PolicySpec, seed: int, net: nn.Module | None = None
) -> tuple[dict[str, mat.Perturbation], mat.AdversarialTrainer | None]:
    """The perturbation sites of `spec` on `model`, and the adversary that steps them (None: no
    sites).

    Each site that `spec.config.mat` turns on gets its own perturbation of the config's
    `method`, with that method's config for the site (`MatConfig.site_config`: `mat.options`
    over `mat.txt`, ... for MAT) and a seed of its own, derived from `seed`. `mat.steps` goes
    to a schedule that reads steps (the ascent methods'); the others run their own passes.
    `net` is the module the adversary runs (for its batch-norm statistics and DDP's
    `no_sync`): `model` by default, or its DDP wrapper.

    >>> from policies.config import TINY_ENCODERS, PolicyConfig
    >>> from policies.data import Vocab
    >>> from policies.overrides import apply
    >>> config = PolicyConfig(**TINY_ENCODERS, d_model=16, heads=2, ff=32)
    >>> config = apply(config, {"mat": {"sites": ("txt", "act"), "act": {"eps": 0.5}}})
    >>> spec = PolicySpec("v", config, ("left", "stop"), (), Vocab.build(["go"]), (56, 56, 3))
    >>> model = Performer(spec).model
    >>> sites, adversary = make_mat(model, spec, seed=0)
    >>> sorted(sites), sites["act"].config.eps, sites["txt"].config.eps
    (['act', 'txt'], 0.5, 1.0)
    >>> for site in sites.values():
    ...     site.remove()
    """
    cfg = spec.config.mat
    modules, sites = model.sites(), {}
    for i, name in enumerate(cfg.sites):
        site_config = cfg.site_config(name)
        options = {"config": site_config} if site_config is not None else dict(cfg.options)
        sites[name] = mat.create_perturbation(
            cfg.method, modules[name], seed=seed * 10 + i, site=name, **options
        )
    if not sites:
        return sites, None
    net = model if net is None else net
    schedule = type(next(iter(sites.values()))).schedule
    steps = cfg.steps if "steps" in schedule.options else None  # None: the method's K
    return sites, mat.AdversarialTrainer(sites, steps=steps, model=net)


def needs_logits(adversary: mat.AdversarialTrainer | None) -> bool:
    """Whether the adversary's schedule compares with the clean prediction (SMART, R3F)."""
    return adversary is not None and adversary.needs_logits


class _Trainer:
    """What one training run holds (model, its DDP wrapper, MAT, optimizer, schedule, counters)
    and the parts of `train_performer` that change it: resume, a step, an epoch's end."""

    def __init__(self, performer: Performer, config: TrainConfig, num_demos: int, out: Path):
        self.performer, self.config, self.out = performer, config, out
        self.spec, self.model = performer.spec, performer.model
        self.rank, self.world = rank_world()
        self.net = wrap_ddp(self.model) if self.world > 1 else self.model
        self.sites, self.adversary = make_mat(self.model, self.spec, config.seed, self.net)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(
            self.params, lr=config.lr, weight_decay=config.weight_decay
        )
        self.per_epoch = math.ceil(num_demos / config.batch_size)
        self.total = self.per_epoch * config.epochs
        milestones = sorted({max(1, int(f * self.total)) for f in config.milestones})
        self.schedule = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones, gamma=config.gamma
        )
        self.state = TrainState()
        self.last = out / "last.pt"

    def resume(self) -> None:
        """Carry on from `last.pt` when there is one (of this same run, saved by as many ranks)."""
        saved = checkpoint.resumable(self.last, kind="performer-train", variant=self.spec.variant)
        if saved is None:  # none, or damaged and set aside: from the start
            return
        _check_same_run(saved, self.spec, self.config, self.last)
        self.model.load_state_dict(saved["model"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.schedule.load_state_dict(saved["schedule"])
        for name, site in self.sites.items():
            site.load_state_dict(saved["mat"][name])
        rngs = saved["rng"]
        if len(rngs) != self.world:
            raise checkpoint.CheckpointError(
                f"{self.last}: saved by {len(rngs)} processes, resumed by {self.world}; resume "
                f"with the same number (the dropout streams are per process)"
            )
        torch.set_rng_state(rngs[self.rank])
        self.state = TrainState(**saved["state"])

    def step(self, demos: Sequence[Demo], source: FeatureSource, rows: list[int]) -> float:
        """One update from the global batch `rows` (this rank computes its share); the batch's
        clean loss on this rank. A non-finite loss or gradient skips the update, not the batch."""
        config, state = self.config, self.state
        inputs, actions, objects, batch_counts, weight = self._share(demos, source, rows)
        closure = functools.partial(
            _loss, self.net, inputs, actions, objects, batch_counts, config, weight
        )
        if self.adversary is not None:
            if needs_logits(self.adversary):
                closure = functools.partial(closure, with_logits=True)
            masks = {k: v for k, v in self.model.site_masks(inputs).items() if k in self.sites}
            try:
                stats = self.adversary.step(closure, masks=masks)
            except mat.LossNotFiniteError:
                # The trainer refuses a NaN loss before its backward; skipped and counted like a
                # plain run's NaN batch (zero_grad below drops what earlier passes added). Under
                # DDP the other ranks are already in their backward's all-reduce, waiting on
                # this one: only stopping the run (torchrun ends them) does not hang.
                if self.world > 1:
                    raise
                stats, loss_value = None, float("nan")
            if stats is not None:
                for name, norm in stats.delta_norm.items():
                    state.epoch_deltas.setdefault(name, []).append(norm)
                    state.epoch_relative.setdefault(name, []).append(
                        stats.delta_norm_relative[name]
                    )
                loss_value = stats.loss
        else:
            loss = closure()
            loss.backward()
            loss_value = float(loss.detach())
        if _all_finite(loss_value, self.params, self.world):
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, config.grad_clip)
            state.epoch_norms.append(float(grad_norm))
            self.optimizer.step()
            state.epoch_losses.append(global_sum(loss_value, self.world))
        else:  # counted in the epoch's history row; too many fail the run
            state.skipped.append({"epoch": state.epoch, "batch": state.batch})
            if len(state.skipped) > max(10, MAX_SKIPPED * self.total):  # no need to go on
                self.fail(state.step + 1)
        self.optimizer.zero_grad(set_to_none=True)
        with warnings.catch_warnings():  # the schedule counts batches, skipped ones too
            warnings.filterwarnings("ignore", "Detected call of `lr_scheduler")
            self.schedule.step()
        state.batch += 1
        state.step += 1
        return loss_value

    def _share(self, demos, source, rows):
        """This rank's share of the global batch `rows` on the device, the global batch's
        counts, and the loss's weight."""
        config, state = self.config, self.state
        gen = _generator(config.seed, state.epoch, state.batch)
        answers = choose_answers([demos[i] for i in rows], config.answer_rate, gen)
        batch_counts = counts([demos[i] for i in rows])
        mine = list(range(self.rank, len(rows), self.world))  # every world-th sample
        # A rank with no share (a last batch smaller than the world) still joins the
        # all-reduce, with one sample weighted zero.
        weight = 1.0 if mine else 0.0
        mine = mine or [0]
        inputs, actions, objects = make_batch(
            demos, source, [rows[j] for j in mine], [answers[j] for j in mine], self.performer
        )
        device = self.performer.device
        return inputs.to(device), actions.to(device), objects.to(device), batch_counts, weight

    def fail(self, updates: int) -> None:
        state = self.state
        last = state.skipped[-1]
        raise NonFiniteLossError(
            f"training {self.spec.variant}: {len(state.skipped)} of {updates} updates had a "
            f"non-finite loss or gradient (more than {MAX_SKIPPED:.0%}; the last at epoch "
            f"{last['epoch']}, batch {last['batch']}); lower train.lr or check the data, and "
            "start over with --restart"
        )

    def end_epoch(self, val_demos: Sequence[Demo], val_source: FeatureSource) -> None:
        """The epoch's history row (with its validation loss), `best.pt` when that loss is the
        lowest so far, then `last.pt` at the start of the next epoch."""
        state = self.state
        losses, norms = state.epoch_losses, state.epoch_norms
        val = validation_loss(self.performer, val_demos, val_source, self.config)
        state.history.append(
            {
                "epoch": state.epoch,
                "train_loss": float(np.mean(losses)) if losses else float("nan"),
                "grad_norm": float(np.mean(norms)) if norms else float("nan"),  # before clipping
                "val_loss": val,
                "lr": self.optimizer.param_groups[0]["lr"],
                "skipped": sum(row["epoch"] == state.epoch for row in state.skipped),
            }
        )
        if state.epoch_deltas:  # a MAT arm: each site's mean realised perturbation
            for key, per_site in (
                ("delta_norm", state.epoch_deltas),
                ("delta_norm_relative", state.epoch_relative),
            ):
                state.history[-1][key] = {k: float(np.mean(v)) for k, v in sorted(per_site.items())}
        if state.best is None or val < state.best["val_loss"]:
            state.best = {"epoch": state.epoch, "val_loss": val}
            if self.rank == 0:
                payload = {"spec": self.spec.to_dict(), "model": self.model.state_dict()}
                payload["best"] = state.best
                checkpoint.save(
                    self.out / "best.pt", payload, kind="performer", variant=self.spec.variant
                )
        state.epoch += 1
        state.batch = 0
        state.epoch_losses, state.epoch_norms = [], []
        state.epoch_deltas, state.epoch_relative = {}, {}
        self.save_last()

    def save_last(self) -> None:
        """`last.pt`: everything `resume` needs to go on as if never stopped (rank 0 writes)."""
        rngs = gather(torch.get_rng_state(), self.world)  # every rank's dropout stream
        if self.rank == 0:
            payload = {
                "spec": self.spec.to_dict(),
                "train_config": to_data(self.config),
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "schedule": self.schedule.state_dict(),
                "mat": {name: site.state_dict() for name, site in self.sites.items()},
                "rng": rngs,
                "state": self.state.__dict__,
            }
            checkpoint.save(self.last, payload, kind="performer-train", variant=self.spec.variant)
        barrier(self.world)

    def close(self) -> None:
        """Leave the model as it came, without MAT's hooks."""
        for site in self.sites.values():
            site.remove()


@torch.no_grad()
def validation_loss(
    performer: Performer,
    demos: Sequence[Demo],
    source: FeatureSource,
    config: TrainConfig,
) -> float:
    """Teacher-forced loss over all of `demos`, the same answers shown every time it runs."""
    model = performer.model
    was = model.training
    model.eval()
    answers = choose_answers(demos, config.answer_rate, validation_generator(config.seed))
    total_counts = counts(demos)
    total = 0.0
    for start in range(0, len(demos), config.batch_size):
        rows = list(range(start, min(start + config.batch_size, len(demos))))
        inputs, actions, objects = make_batch(
            demos, source, rows, [answers[i] for i in rows], performer
        )
        loss = _loss(
            model,
            inputs.to(performer.device),
            actions.to(performer.device),
            objects.to(performer.device),
            total_counts,
            config,
        )
        total += float(loss)
    model.train(was)
    return total


def _loss(net, inputs, actions, objects, batch_counts, config, weight=1.0, with_logits=False):
    logits, obj_logits = net(inputs)  # through a DDP wrapper when there is one, for its hooks
    loss = imitation_loss(logits, obj_logits, actions, objects, batch_counts, config.object_weight)
    loss = loss * weight if weight != 1.0 else loss
    # SMART's and R3F's KL term compares the action predictions of the real (unpadded) steps.
    return (loss, logits[actions != -100]) if with_logits else loss


def validation_generator(seed: int) -> torch.Generator:
    """The stream that draws which answers validation shows each demo (the same every time)."""
    return _generator(seed, -1, -1)


def _generator(seed: int, epoch: int, batch: int) -> torch.Generator:
    # One stream per (seed, epoch, batch): nothing to save, the same whatever the world size.
    return torch.Generator().manual_seed(((seed * 1_000_003 + epoch) * 1_000_003 + batch) % 2**63)


def _all_finite(loss: float, params: Sequence[torch.Tensor], world: int) -> bool:
    ok = math.isfinite(loss) and all(
        p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params
    )
    return all_ranks(ok, world)  # every rank skips, or none does


def _check_same_run(saved: dict, spec, config: TrainConfig, path: Path) -> None:
    mine = to_data({"spec": spec.to_dict(), "train_config": config})
    theirs = to_data({"spec": saved.get("spec"), "train_config": saved.get("train_config")})
    if mine != theirs:
        raise checkpoint.CheckpointError(
            f"{path}: this run folder holds a run with another config (differs in: "
            f"{', '.join(differences(mine, theirs))}); pass another --out, or the same options "
            "as before"
        )
