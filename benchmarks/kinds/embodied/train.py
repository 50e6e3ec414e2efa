"""One embodied run's training: data -> features -> performer -> Questioner, resumable.

Every file is written atomically and a stage in progress checkpoints itself, so `train_run` on a
killed run's folder carries on from where it stopped and reaches the same numbers. Also the
trained performer and Questioner, loaded back (`load_performer`, `load_questioner`).

>>> sorted(QUESTIONERS)
['all', 'appearance', 'learned', 'never']
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from benchmarks.config import RunConfig, home
from benchmarks.infra.folders import check_out
from benchmarks.infra.lock import folder_lock
from benchmarks.kinds.embodied.data import demos_from_episodes, make_spec
from benchmarks.kinds.embodied.folder import claim, load_split
from benchmarks.kinds.embodied.preflight import (
    check_data,
    check_encoders,
    check_mat,
    check_online,
    prepare_data,
)
from benchmarks.tasks import create_task
from benchmarks.tasks.base import Task, VectorEnv
from mat.shared.atomic import (
    atomic_write_json,
    atomic_write_text,
    set_aside,
)
from policies import checkpoint
from policies.config import QuestionerConfig
from policies.data import Demo, cap_demos
from policies.distributed import barrier, check_device, rank_world
from policies.features import FeatureTables
from policies.overrides import from_data, to_data
from policies.policy import Performer, PolicySpec
from policies.questioner import AskAll, AskAppearance, LearnedQuestioner, NeverAsk, QuestionerNet
from policies.questioner import pretrain as pretrain_questioner
from policies.rl import train_rl
from policies.train import train_performer


def train_run(
    config: RunConfig,
    out: str | Path,
    progress: bool = True,
    device: str = "cpu",
    restart: bool = False,
    on_stage: Callable[[str], None] | None = None,
    on_epoch: Callable[[list[dict]], None] | None = None,
) -> RunConfig:
    """Train the performer and the Questioner of one run (resuming a killed one); run.json.
    A folder of another run is refused, or with `restart` emptied and started over.
    `on_stage("performer")`, then `on_stage("questioner")`, as each is done (or found done);
    `on_epoch(history)` as each of the performer's epochs ends (its tracking).

    Under torchrun, every rank trains the performer (DDP) and rank 0 alone then trains the
    Questioner; rank 0 makes the data and the feature cache first, the others then read them.

    Args:
        config: the run's resolved config.
        out: the run's folder.
        progress: print each stage and show progress bars.
        device: where it trains, e.g. "cpu" or "cuda".
        restart: empty a folder of another run and start over, instead of refusing it.
        on_stage: called with each stage's name as it is done.
        on_epoch: called with the performer's history as each epoch ends.
    """
    # every check before the first write: a failed start leaves nothing behind
    check_device(device)
    check_encoders([config])  # a name, an option, missing weights: each fails here
    rank, world = rank_world()
    task = create_task(config.task.name)
    check_data(config, task)
    check_online(config, task)
    check_out(Path(out))
    run = _Run(
        config=config,
        out=Path(out),
        data=Path(config.data),
        task=task,
        rank=rank,
        world=world,
        progress=progress,
        device=device,
        restart=restart,
        on_stage=on_stage or (lambda name: None),
        on_epoch=on_epoch,
    )
    # rank 0 writes the folder (the other ranks only read it), so it alone holds the lock
    with folder_lock(run.out) if rank == 0 else contextlib.nullcontext():
        _train(run)
    return config


@dataclass(frozen=True)
class _Run:
    """One run's training, checked: what it trains, where, on which rank, and whom it tells."""

    config: RunConfig
    out: Path  # the run folder
    data: Path  # the dataset's folder
    task: Task
    rank: int  # this process's, under torchrun (0 alone otherwise)
    world: int  # processes training the performer together
    progress: bool
    device: str
    restart: bool  # a folder of another run is emptied and this one starts there
    on_stage: Callable[[str], None]  # told "performer", then "questioner", as each is done
    on_epoch: Callable[[list[dict]], None] | None  # told the history as each epoch ends


def _train(run: _Run) -> None:
    config, out, data, task, rank, world = (
        run.config, run.out, run.data, run.task, run.rank, run.world
    )  # fmt: skip
    if rank == 0:
        prepare_data(config, task, run.progress)  # resumes; nothing to do when complete
    barrier(world)
    # Everything the run reads is read, and its model and MAT built, before run.json claims the
    # folder: damaged data, or a method that cannot be built, fails here and leaves no run.json
    # to refuse the corrected command with.
    train = demos_from_episodes(load_split(task, data, "train").episodes(), task)
    train = cap_demos(train, config.train.max_demos)
    valid = demos_from_episodes(load_split(task, data, "pseudo_valid").episodes(), task)
    spec = make_spec(config.variant, config.policy, task, train)
    torch.manual_seed(config.seed)  # the performer's initial weights
    performer = Performer(spec, run.device)
    check_mat(performer, config.seed)
    cache = home() / "features"
    tables = vtables = None
    for turn in (0, 1):  # rank 0 fills the cache (every frame read), then the others read it
        if (rank == 0) == (turn == 0):
            featurizer = performer.featurizer
            tables = FeatureTables(featurizer, train, cache, run.progress, "train")
            vtables = FeatureTables(featurizer, valid, cache, run.progress, "pseudo_valid")
        barrier(world)
    if rank == 0:
        claim(out, config, run.restart)
    barrier(world)
    if rank != 0:
        claim(out, config)  # checks what rank 0 wrote
    if rank == 0:
        _check_performer(out, config.variant)
    barrier(world)
    if not (out / "performer" / "done").exists():
        state = train_performer(
            performer,
            config.train,
            train,
            tables,
            valid,
            vtables,
            out / "performer",
            run.progress,
            on_epoch=run.on_epoch,
        )
        if rank == 0:
            atomic_write_json(out / "performer" / "history.json", state.__dict__)
            atomic_write_text(out / "performer" / "done", "")
        barrier(world)
    if rank != 0:
        return
    run.on_stage("performer")
    performer = load_performer(out, config.variant, run.device)
    if (
        checkpoint.resumable(out / "questioner.pt", kind="questioner", variant=config.variant)
        is None
    ):
        _train_questioner(run, performer, train)
    run.on_stage("questioner")


def _check_performer(out: Path, variant: str) -> None:
    """A performer marked done whose best.pt cannot be read is trained again from the start
    (the same seed gives the same weights): its best.pt is set aside, and last.pt, which holds
    the end of training (past the epoch best.pt was chosen at, so no way back to it), removed."""
    folder = out / "performer"
    if not (folder / "done").exists():
        return
    try:
        checkpoint.load(folder / "best.pt", kind="performer", variant=variant)
    except checkpoint.UnreadableCheckpointError as exc:
        (folder / "last.pt").unlink(missing_ok=True)
        (folder / "done").unlink()
        message = f"{exc}: set aside as best.pt.damaged; the performer trains again from the start"
        set_aside(folder / "best.pt", message)


def _train_questioner(run: _Run, performer: Performer, train: list[Demo]) -> None:
    qconfig, task, out, progress = run.config.questioner, run.task, run.out, run.progress
    spec = performer.spec
    frame_dim = sum(performer.featurizer.frame_dims(spec.frame_shape).values())
    torch.manual_seed(qconfig.seed + 1)  # the Questioner's initial weights, whatever came before
    net = QuestionerNet(len(spec.vocab), frame_dim, len(spec.objects), qconfig)
    # each demo's first frame, from the feature cache the performer was trained from
    first = FeatureTables(performer.featurizer, train, home() / "features").first_frames()
    frames = torch.cat([torch.from_numpy(first[r]) for r in spec.config.image], 1)
    pre = pretrain_questioner(net, spec.vocab, train, frames, qconfig, progress=progress)
    # RL on valid_seen, as the paper does
    rl_episodes = load_split(task, run.data, "valid_seen").episodes()
    venv = VectorEnv(task.make_env, qconfig.rl_batch)
    history = train_rl(
        net,
        spec.vocab,
        performer,
        venv,
        rl_episodes,
        [e.subgoal.instruction for e in rl_episodes],
        qconfig,
        out,
        spec.variant,
        progress,
    )
    payload = {
        "spec": spec.to_dict(),
        "net": net.state_dict(),
        "config": to_data(qconfig),
    }
    payload["history"] = {"pretrain": pre, "rl": history}
    checkpoint.save(out / "questioner.pt", payload, kind="questioner", variant=spec.variant)


def _trained(path: Path, kind: str, variant: str | None) -> dict:
    """A finished stage's checkpoint; one that cannot be read says how to get it back."""
    try:
        return checkpoint.load(path, kind=kind, variant=variant)
    except checkpoint.UnreadableCheckpointError as exc:
        raise checkpoint.UnreadableCheckpointError(
            f"{exc}; run this run's dialmat train command again: it sets the file aside and "
            "trains that stage again"
        ) from None


def load_performer(out: str | Path, variant: str | None = None, device: str = "cpu") -> Performer:
    """The run's trained performer, with the weights of its `performer/best.pt`.

    Args:
        out: the run's folder.
        variant: the variant the checkpoint must be of; None checks none.
        device: where the performer is built.
    """
    saved = _trained(Path(out) / "performer" / "best.pt", "performer", variant)
    performer = Performer(PolicySpec.from_dict(saved["spec"]), device)
    performer.model.load_state_dict(saved["model"])
    return performer


QUESTIONERS = ("learned", "never", "all", "appearance")


def load_questioner(out: str | Path, performer: Performer, name: str):
    """The run's learned Questioner (greedy), or one of the simple ones by name.

    Args:
        out: the run's folder (its questioner.pt, for the learned one).
        performer: the run's performer, whose spec gives the vocabulary and objects.
        name: "learned", "never", "all" or "appearance".
    """
    spec = performer.spec
    if name == "never":
        return NeverAsk()
    if name == "all":
        return AskAll(spec.objects)
    if name == "appearance":
        return AskAppearance(spec.objects)
    if name != "learned":
        raise ValueError(f"unknown questioner {name!r}; valid: {', '.join(QUESTIONERS)}")
    saved = _trained(Path(out) / "questioner.pt", "questioner", spec.variant)
    qconfig = from_data(QuestionerConfig, saved["config"])
    frame_dim = sum(performer.featurizer.frame_dims(spec.frame_shape).values())
    net = QuestionerNet(len(spec.vocab), frame_dim, len(spec.objects), qconfig)
    net.load_state_dict(saved["net"])
    net.eval()
    return LearnedQuestioner(net, spec.vocab, spec.objects, qconfig.ask_every)
