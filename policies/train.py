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

import dataclasses
import functools
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

import mat
from policies import checkpoint
from policies.batch import choose_answers, collate
from policies.config import TrainConfig
from policies.data import Demo
from policies.maper import Inputs, TextFeatures, imitation_loss
from policies.policy import Performer


class FeatureSource(Protocol):
    """Where a batch's features come from: `FeatureTables` (the cache) or `LiveSource`."""

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]: ...

    def frames(self, i: int) -> dict[str, np.ndarray]: ...


class LiveSource:
    """Re-encodes text and frames with the frozen encoders at every batch (the reference code's
    way; here for the throughput comparison and for data too large to cache)."""

    def __init__(self, performer: Performer, demos: Sequence[Demo]) -> None:
        self.featurizer, self.demos = performer.featurizer, demos

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]:
        return self.featurizer.text(strings)

    def frames(self, i: int) -> dict[str, np.ndarray]:
        return self.featurizer.frames(self.demos[i].frames)


class NonFiniteLossError(FloatingPointError):
    """Training produced no finite update for too long: the run is stopped, not continued."""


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
) -> TrainState:
    """Train `performer.model` on `demos`, keep the weights with the lowest validation loss.

    Writes `out/last.pt` (resumable, every `checkpoint_every` steps and at each epoch's end) and
    `out/best.pt` (the selected weights); an existing `last.pt` is resumed. `max_batches` stops
    early (for throughput measurements), without selecting.
    """
    out = Path(out)
    spec = performer.spec
    model = performer.model
    rank, world = rank_world()
    net = _ddp(model) if world > 1 else model
    sites = make_sites(model, spec, config.seed)
    adversary = (
        mat.AdversarialTrainer(sites, steps=spec.config.mat.steps, mode="ascent", model=net)
        if sites
        else None
    )
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    per_epoch = math.ceil(len(demos) / config.batch_size)
    total = per_epoch * config.epochs
    milestones = sorted({max(1, int(f * total)) for f in config.milestones})
    schedule = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, gamma=config.gamma)
    state = TrainState()
    last = out / "last.pt"
    if last.exists():
        saved = checkpoint.load(last, kind="performer-train", variant=spec.variant)
        _check_same_run(saved, spec, config, last)
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        schedule.load_state_dict(saved["schedule"])
        for name, site in sites.items():
            site.load_state_dict(saved["mat"][name])
        rngs = saved["rng"]
        if len(rngs) != world:
            raise checkpoint.CheckpointError(
                f"{last}: saved by {len(rngs)} processes, resumed by {world}; resume with "
                f"the same number (the dropout streams are per process)"
            )
        torch.set_rng_state(rngs[rank])
        state = TrainState(**saved["state"])

    def save_last() -> None:
        rngs = _gather(torch.get_rng_state(), world)  # every rank's dropout stream
        if rank == 0:
            payload = {
                "spec": spec.to_dict(),
                "train_config": dataclasses.asdict(config),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "schedule": schedule.state_dict(),
                "mat": {name: site.state_dict() for name, site in sites.items()},
                "rng": rngs,
                "state": state.__dict__,
            }
            checkpoint.save(last, payload, kind="performer-train", variant=spec.variant)
        barrier(world)

    bar = tqdm(
        total=total,
        initial=state.step,
        desc=f"training {spec.variant}",
        unit="batch",
        disable=not progress or rank != 0,
        dynamic_ncols=True,
    )
    done_batches = 0
    started = time.perf_counter()
    samples = 0
    try:
        while state.epoch < config.epochs:
            order = torch.randperm(len(demos), generator=_generator(config.seed, state.epoch, -1))
            model.train()
            losses, norms = state.epoch_losses, state.epoch_norms
            while state.batch < per_epoch:
                if max_batches is not None and done_batches >= max_batches:
                    return state
                rows = order[
                    state.batch * config.batch_size : (state.batch + 1) * config.batch_size
                ]
                rows = rows.tolist()
                gen = _generator(config.seed, state.epoch, state.batch)
                answers = choose_answers([demos[i] for i in rows], config.answer_rate, gen)
                batch_counts = counts([demos[i] for i in rows])
                mine = list(range(rank, len(rows), world))  # this rank's share of the global batch
                # A rank with no share (a last batch smaller than the world) still joins the
                # all-reduce, with one sample weighted zero.
                weight = 1.0 if mine else 0.0
                mine = mine or [0]
                inputs, actions, objects = make_batch(
                    demos, source, [rows[j] for j in mine], [answers[j] for j in mine], performer
                )
                inputs = inputs.to(performer.device)
                actions, objects = actions.to(performer.device), objects.to(performer.device)

                closure = functools.partial(
                    _loss, net, inputs, actions, objects, batch_counts, config, weight
                )

                if adversary is not None:
                    masks = {k: v for k, v in model.site_masks(inputs).items() if k in sites}
                    stats = adversary.step(closure, masks=masks)
                    loss_value = stats.clean_loss
                else:
                    loss = closure()
                    loss.backward()
                    loss_value = float(loss.detach())
                if _all_finite(loss_value, params, world):
                    norms.append(float(torch.nn.utils.clip_grad_norm_(params, config.grad_clip)))
                    optimizer.step()
                    losses.append(_global_sum(loss_value, world))
                else:
                    state.skipped.append({"epoch": state.epoch, "batch": state.batch})
                    warnings.warn(
                        f"training {spec.variant}: non-finite loss or gradient at epoch "
                        f"{state.epoch} batch {state.batch}; skipped that update "
                        f"({len(state.skipped)} skipped so far)",
                        stacklevel=2,
                    )
                    if len(state.skipped) > max(10, total // 10):
                        raise NonFiniteLossError(
                            f"training {spec.variant}: {len(state.skipped)} of {state.step + 1} "
                            f"updates had a non-finite loss or gradient; lower the lr or check "
                            f"the data (last at epoch {state.epoch}, batch {state.batch})"
                        )
                optimizer.zero_grad(set_to_none=True)
                with warnings.catch_warnings():  # the schedule counts batches, skipped ones too
                    warnings.filterwarnings("ignore", "Detected call of `lr_scheduler")
                    schedule.step()
                state.batch += 1
                state.step += 1
                done_batches += 1
                samples += len(rows)
                rate = samples / max(time.perf_counter() - started, 1e-9)
                bar.update(1)
                bar.set_postfix(
                    epoch=state.epoch, loss=f"{loss_value:.3f}", samples_s=f"{rate:.0f}"
                )
                if state.step % config.checkpoint_every == 0:
                    save_last()
            val = validation_loss(performer, val_demos, val_source, config)
            state.history.append(
                {
                    "epoch": state.epoch,
                    "train_loss": float(np.mean(losses)) if losses else float("nan"),
                    "grad_norm": float(np.mean(norms))
                    if norms
                    else float("nan"),  # before clipping
                    "val_loss": val,
                    "lr": optimizer.param_groups[0]["lr"],
                }
            )
            if state.best is None or val < state.best["val_loss"]:
                state.best = {"epoch": state.epoch, "val_loss": val}
                if rank == 0:
                    checkpoint.save(
                        out / "best.pt",
                        {"spec": spec.to_dict(), "model": model.state_dict(), "best": state.best},
                        kind="performer",
                        variant=spec.variant,
                    )
            state.epoch += 1
            state.batch = 0
            state.epoch_losses, state.epoch_norms = [], []
            save_last()
    finally:
        bar.close()
        for site in sites.values():  # the model is left as it came, without MAT's hooks
            site.remove()
    return state


def make_sites(model, spec, seed: int) -> dict[str, mat.MomentPerturbation]:
    """A MAT perturbation on each site the config turns on, with that site's own config."""
    return {
        name: mat.MomentPerturbation(
            model.sites()[name], config=site, name=name, seed=seed * 10 + i
        )
        for i, (name, site) in enumerate(spec.config.mat.on().items())
    }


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
    answers = choose_answers(demos, config.answer_rate, _generator(config.seed, -1, -1))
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


def _loss(net, inputs, actions, objects, batch_counts, config, weight=1.0):
    logits, obj_logits = net(inputs)  # through a DDP wrapper when there is one, for its hooks
    loss = imitation_loss(logits, obj_logits, actions, objects, batch_counts, config.object_weight)
    return loss * weight if weight != 1.0 else loss


def _generator(seed: int, epoch: int, batch: int) -> torch.Generator:
    # One stream per (seed, epoch, batch): nothing to save, the same whatever the world size.
    return torch.Generator().manual_seed(((seed * 1_000_003 + epoch) * 1_000_003 + batch) % 2**63)


def rank_world() -> tuple[int, int]:
    """(rank, world size) under torch.distributed, (0, 1) without it."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _ddp(model: torch.nn.Module) -> torch.nn.Module:
    from torch.nn.parallel import DistributedDataParallel

    net = DistributedDataParallel(model)

    def sum_hook(_state, bucket):  # no annotations: DDP checks them against its own types
        # Sum, not DDP's mean: each rank's loss is already divided by the global batch's counts.
        fut = dist.all_reduce(bucket.buffer(), async_op=True).get_future()
        return fut.then(lambda f: f.value()[0])

    net.register_comm_hook(None, sum_hook)
    return net


def _all_finite(loss: float, params: list[torch.Tensor], world: int) -> bool:
    ok = math.isfinite(loss) and all(
        p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params
    )
    if world > 1:  # every rank skips, or none does
        flag = torch.tensor([1.0 if ok else 0.0])
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        ok = bool(flag.item())
    return ok


def _gather(obj: Any, world: int) -> list[Any]:
    if world == 1:
        return [obj]
    out: list[Any] = [None] * world
    dist.all_gather_object(out, obj)
    return out


def _global_sum(value: float, world: int) -> float:
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item())


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()


def _check_same_run(saved: dict, spec, config: TrainConfig, path: Path) -> None:
    mine = {"spec": spec.to_dict(), "train_config": dataclasses.asdict(config)}
    theirs = {"spec": saved.get("spec"), "train_config": saved.get("train_config")}
    if _normal(mine) != _normal(theirs):
        raise checkpoint.CheckpointError(
            f"{path}: this run folder holds a run with another config; pass another --out, "
            f"or the same options as before"
        )


def _normal(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _normal(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_normal(v) for v in x]
    return x
