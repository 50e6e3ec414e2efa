"""One run: data -> features -> performer training -> Questioner training -> online evaluation.

A run folder holds `run.json` (what the run is: variant, task, preset, seed, every config, the
versions) and one artefact per finished stage: `performer/best.pt` with `performer/done`, then
`questioner.pt`, then `eval/<split>-<questioner>.json`. Every file is written atomically and a
stage in progress checkpoints itself, so `train_run` on a killed run's folder carries on from
where it stopped and reaches the same numbers; a folder of another variant, config or format
version is refused.

>>> sorted(QUESTIONERS)
['all', 'appearance', 'learned', 'never']
"""

from __future__ import annotations

import contextlib
import dataclasses
import platform
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from benchmarks.config import RunConfig, default_data, home
from benchmarks.lock import LOCK_FILE, folder_lock
from benchmarks.metrics import EpisodeOutcome, robust_summary, summarize
from benchmarks.policy_data import demos_from_episodes, make_spec
from benchmarks.tasks import create_task
from benchmarks.tasks.base import Task, TaskUnsupportedError, VectorEnv
from benchmarks.tasks.dataset import read_manifest, require_split
from encoders.perturbations import get_method
from mat.shared.atomic import (
    DamagedFileError,
    atomic_write_json,
    atomic_write_text,
    read_json,
    set_aside,
)
from policies import checkpoint
from policies.config import QuestionerConfig
from policies.data import Vocab, cap_demos
from policies.distributed import barrier, check_device, rank_world
from policies.features import FeatureTables, Featurizer
from policies.online import run_episodes
from policies.overrides import ConfigError, differences, from_data, to_data
from policies.policy import Performer, PolicySpec
from policies.questioner import AskAll, AskAppearance, LearnedQuestioner, NeverAsk, QuestionerNet
from policies.questioner import pretrain as pretrain_questioner
from policies.rl import train_rl
from policies.robust import robustness
from policies.train import make_mat, train_performer, validation_loss

FORMAT = 2  # of run.json; a folder of another format is refused
QUESTIONERS = ("learned", "never", "all", "appearance")


class RunFolderError(ValueError):
    """The run folder holds another run (variant, config, seed, format) or is incomplete."""


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("dialmat", "torch", "minigrid", "open_clip_torch", "timm", "transformers"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def check_encoders(configs: Iterable[RunConfig]) -> None:
    """Build every encoder the runs need, so that an unknown encoder, a bad option or missing
    pretrained weights fail now, naming the encoder (and where weights were looked for), not
    after the data, or after run.json or ablate.json were written."""
    seen = set()
    for config in configs:
        policy = config.policy
        key = (policy.text, policy.image, policy.encoders, policy.encoder_options)
        if key not in seen:
            seen.add(key)
            Featurizer(policy, Vocab(("<pad>", "<unk>")))


def check_data(config: RunConfig, task: Task) -> None:
    """The run's dataset is usable, before anything is written. The preset's own folder (no
    `--data`) is generated when missing; a folder the user named must hold a dataset, finished
    (one made by `dialmat data --set ...` is used as it is: its manifest says what it is)."""
    data = Path(config.data)
    if generates(config, task):
        return
    if not data.is_dir():
        made = f"; make one with dialmat data --out {data}" if task.presets else ""
        raise RunFolderError(
            f"--data {data} is not a folder of task {config.task.name!r}'s data: pass the folder "
            f"that holds it{made}, or omit --data to use the preset's dataset"
        )
    manifest = read_manifest(data)
    if manifest is not None and not manifest.get("complete"):
        raise RunFolderError(
            f"--data {data}: its generation did not finish; run the dialmat data command that "
            "made it again to complete it"
        )


def check_online(config: RunConfig, task: Task) -> None:
    """The Questioner's RL steps the task's environment: a task without one here fails now,
    not after the performer has trained."""
    if config.questioner.rl_episodes > 0:
        try:
            task.make_env()
        except TaskUnsupportedError as exc:
            raise ValueError(
                f"training the Questioner steps the environment, and {exc}; or set "
                "questioner.rl_episodes=0 to train it by imitation alone"
            ) from None


def check_mat(performer: Performer, seed: int) -> None:
    """Build the run's MAT sites on its performer once and remove them: a method that cannot
    be built (a plugin's, say) fails before anything is written. The global RNG is left as it
    was, so that training is what it would have been."""
    method = performer.spec.config.mat.method
    with torch.random.fork_rng(devices=[]):
        try:
            sites, _ = make_mat(performer.model, performer.spec, seed=seed)
        except (ValueError, KeyError):  # our own checks' errors, already worded
            raise
        except Exception as exc:  # a plugin's factory: any error, named as the method's
            source = get_method(method).source
            raise ValueError(
                f"policy.mat.method {method!r} (from {source}) could not be built on this "
                f"run's model: {type(exc).__name__}: {exc}"
            ) from None
        for site in sites.values():
            site.remove()


def check_split(config: RunConfig, split: str) -> None:
    """An evaluation split the run's dataset has (or, not generated yet, will have)."""
    require_split(config.data, split)


def generates(config: RunConfig, task: Task) -> bool:
    """Whether the run's data is the preset's, in its default folder, generated when missing
    (a folder named with --data is the user's, read as it is)."""
    return bool(task.presets) and Path(config.data) == default_data(config.task)


def prepare_data(config: RunConfig, task: Task, progress: bool) -> None:
    """Generate the preset's dataset (resuming; nothing to do when it is complete)."""
    if generates(config, task):
        task.generate(config.task.preset, config.data, progress=progress)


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
    """
    # every check before the first write: a failed start leaves nothing behind
    check_device(device)
    check_encoders([config])  # a name, an option, missing weights: each fails here
    out, data = Path(out), Path(config.data)
    rank, world = rank_world()
    task = create_task(config.task.name)
    check_data(config, task)
    check_online(config, task)
    check_out(out)
    # rank 0 writes the folder (the other ranks only read it), so it alone holds the lock
    with folder_lock(out) if rank == 0 else contextlib.nullcontext():
        stages = on_stage or (lambda name: None)
        return _train_run(
            config, out, data, task, rank, world, progress, device, restart, stages, on_epoch
        )


def _train_run(config, out, data, task, rank, world, progress, device, restart, on_stage, on_epoch):
    if rank == 0:
        prepare_data(config, task, progress)  # resumes; nothing to do when complete
    barrier(world)
    # Everything the run reads is read, and its model and MAT built, before run.json claims the
    # folder: damaged data, or a method that cannot be built, fails here and leaves no run.json
    # to refuse the corrected command with.
    train = demos_from_episodes(_split(task, data, "train").episodes(), task)
    train = cap_demos(train, config.train.max_demos)
    valid = demos_from_episodes(_split(task, data, "pseudo_valid").episodes(), task)
    spec = make_spec(config.variant, config.policy, task, train)
    torch.manual_seed(config.seed)  # the performer's initial weights
    performer = Performer(spec, device)
    check_mat(performer, config.seed)
    cache = home() / "features"
    tables = vtables = None
    for turn in (0, 1):  # rank 0 fills the cache (every frame read), then the others read it
        if (rank == 0) == (turn == 0):
            featurizer = performer.featurizer
            tables = FeatureTables(featurizer, train, cache, progress, "train")
            vtables = FeatureTables(featurizer, valid, cache, progress, "pseudo_valid")
        barrier(world)
    if rank == 0:
        _claim(out, config, restart)
    barrier(world)
    if rank != 0:
        _claim(out, config)  # checks what rank 0 wrote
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
            progress,
            on_epoch=on_epoch,
        )
        if rank == 0:
            atomic_write_json(out / "performer" / "history.json", state.__dict__)
            atomic_write_text(out / "performer" / "done", "")
        barrier(world)
    if rank != 0:
        return config
    on_stage("performer")
    performer = load_performer(out, config.variant, device)
    if (
        checkpoint.resumable(out / "questioner.pt", kind="questioner", variant=config.variant)
        is None
    ):
        _train_questioner(performer, task, data, train, config.questioner, out, progress)
    on_stage("questioner")
    return config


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


def _train_questioner(performer, task, data, train, qconfig, out, progress) -> None:
    spec = performer.spec
    frame_dim = sum(performer.featurizer.frame_dims(spec.frame_shape).values())
    torch.manual_seed(qconfig.seed + 1)  # the Questioner's initial weights, whatever came before
    net = QuestionerNet(len(spec.vocab), frame_dim, len(spec.objects), qconfig)
    # each demo's first frame, from the feature cache the performer was trained from
    first = FeatureTables(performer.featurizer, train, home() / "features").first_frames()
    frames = torch.cat([torch.from_numpy(first[r]) for r in spec.config.image], 1)
    pre = pretrain_questioner(net, spec.vocab, train, frames, qconfig, progress=progress)
    rl_episodes = _split(task, data, "valid_seen").episodes()  # as in the paper: RL on valid_seen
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
    saved = _trained(Path(out) / "performer" / "best.pt", "performer", variant)
    performer = Performer(PolicySpec.from_dict(saved["spec"]), device)
    performer.model.load_state_dict(saved["model"])
    return performer


def load_questioner(out: str | Path, performer: Performer, name: str):
    """The run's learned Questioner (greedy), or one of the simple ones by name."""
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


def eval_file(out: str | Path, split: str, questioner: str, episodes: int | None = None) -> Path:
    """Where an evaluation's result lives; one of the first N episodes has a file of its own."""
    part = "" if episodes is None else f"-first{episodes}"
    return Path(out) / "eval" / f"{split}-{questioner}{part}.json"


def eval_run(
    out: str | Path,
    split: str,
    questioner: str = "learned",
    episodes: int | None = None,
    envs: int | None = None,
    progress: bool = True,
    loss: bool = False,
    device: str = "cpu",
    data: str | Path | None = None,
    restart: bool = False,
) -> dict[str, Any]:
    """Online evaluation of a trained run on a split; writes `eval_file(...)`. With the run's
    `eval.robust_radii` (the default), the file also has robust accuracy on the evaluated
    episodes' expert demos (`robust`, per demo; `acc` and `rob@R` in the summary). An evaluation
    done before is read back, not repeated, unless `restart`; one without what is asked for now
    gains it, keeping its episodes. With `loss`, the summary also has the split's teacher-forced
    loss (`split_loss`). `data`: where the run's dataset is now, if it moved since training."""
    if questioner not in QUESTIONERS:
        raise ValueError(f"unknown questioner {questioner!r}; valid: {', '.join(QUESTIONERS)}")
    if episodes is not None and episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if envs is not None and envs < 1:
        raise ValueError(f"--envs (episodes stepped together) must be >= 1, got {envs}")
    check_device(device)
    out = Path(out)
    config = read_run(out)
    if not (out / "performer" / "done").exists() or not (out / "questioner.pt").exists():
        raise RunFolderError(f"{out}: training has not finished; run dialmat train on it first")
    data = Path(data) if data is not None else Path(config.data)
    if not data.is_dir():
        raise RunFolderError(
            f"{out} was trained on data in {config.data}, which is not there now; pass "
            "--data where it is"
        )
    check_split(dataclasses.replace(config, data=str(data)), split)
    path = eval_file(out, split, questioner, episodes)
    robust = bool(config.eval.robust_radii)
    fix = "remove it, or pass --restart, to evaluate the run again"
    result = read_json(path, fix) if path.is_file() and not restart else None
    if result is not None and (not loss or "loss" in result["summary"]):
        if not robust or "robust" in result:
            return result
    task = create_task(config.task.name)
    performer = load_performer(out, config.variant, device)
    every = _split(task, data, split).episodes()
    eps = every if episodes is None else every[:episodes]
    if result is None:  # online; a file done before keeps its episodes and gains the rest
        asker = load_questioner(out, performer, questioner)
        venv = VectorEnv(task.make_env, envs or config.eval.envs)
        outcomes = evaluate(performer, venv, eps, asker, progress)
        result = {
            "run": {"format": FORMAT, "config": to_data(config)},
            "split": split,
            "questioner": questioner,
            "summary": summarize(outcomes),
            "episodes": [o.to_dict() for o in outcomes],
        }
    if loss and "loss" not in result["summary"]:  # the whole split, the performer loaded
        result["summary"]["loss"] = _demo_loss(performer, task, every, config, progress, split)
    if robust and "robust" not in result:  # on the demos of the episodes evaluated online
        start = time.perf_counter()
        result["robust"] = _robustness(performer, task, eps, config, progress, split)
        result["summary"] |= robust_summary(result["robust"])
        # its cost, features included: kept here, out of the results, which a rerun reproduces
        result.setdefault("seconds", {})["robust"] = time.perf_counter() - start
    atomic_write_json(path, result)
    return result


def split_loss(out: str | Path, split: str, progress: bool = False) -> float:
    """A trained run's teacher-forced loss on a split's expert demos: the loss its checkpoint
    was chosen by (on pseudo_valid), measured on any split, in eval mode, answers as in
    training's validation."""
    out = Path(out)
    config = read_run(out)
    if not (out / "performer" / "done").exists():
        raise RunFolderError(f"{out}: the performer has not finished training")
    task = create_task(config.task.name)
    performer = load_performer(out, config.variant)
    episodes = _split(task, Path(config.data), split).episodes()
    return _demo_loss(performer, task, episodes, config, progress, split)


def _demo_loss(performer, task, episodes: Sequence, config: RunConfig, progress, split) -> float:
    demos = demos_from_episodes(episodes, task)
    tables = FeatureTables(performer.featurizer, demos, home() / "features", progress, split)
    return validation_loss(performer, demos, tables, config.train)


def _robustness(performer, task, episodes: Sequence, config: RunConfig, progress, split) -> dict:
    """`policies.robust.robustness` of the performer on the episodes' expert demos, the answers
    shown as in validation, the attack as `config.eval` says."""
    demos = demos_from_episodes(episodes, task)
    tables = FeatureTables(performer.featurizer, demos, home() / "features", progress, split)
    e = config.eval
    return robustness(
        performer, demos, tables, e.robust_radii, e.attack_steps, e.attack_batch,
        config.train.answer_rate, config.train.seed,
    )  # fmt: skip


def evaluate(
    performer, venv, episodes: Sequence, questioner, progress=False
) -> list[EpisodeOutcome]:
    """Episodes online, `venv.num_envs` at a time, as `EpisodeOutcome`s in episode order."""
    records = run_episodes(
        performer,
        venv,
        episodes,
        [e.subgoal.instruction for e in episodes],
        questioner,
        progress=progress,
    )
    return [
        EpisodeOutcome(
            episodes[r.index].key,
            r.success,
            r.steps,
            episodes[r.index].expert_length,
            r.fails,
            len(r.asked),
            sum(not valid for *_, valid in r.asked),
        )
        for r in records
    ]


def read_run(out: Path) -> RunConfig:
    """The config a run folder's run.json records (refused when it is of another format)."""
    path = Path(out) / "run.json"
    if not path.is_file():
        raise RunFolderError(f"{out}: not a run folder (no run.json); train one with dialmat train")
    info = read_json(path, "pass --restart to the dialmat train command that made it, to retrain")
    if info.get("format") != FORMAT:
        raise RunFolderError(
            f"{path}: run format {info.get('format')!r}, this dialmat reads {FORMAT}; retrain"
        )
    try:
        return from_data(RunConfig, info["config"])
    except ConfigError as exc:
        raise RunFolderError(f"{path}: {exc}") from None


def check_out(out: Path, option: str = "--out") -> None:
    """An output folder that can be one: not a file, nor under one."""
    for folder in (out, *out.parents):
        if folder.exists():
            if not folder.is_dir():
                raise NotADirectoryError(f"{option} {out}: {folder} is a file, not a folder")
            return


def check_file_out(path: Path, option: str) -> None:
    """An output file that can be one: not a folder, nor under a file; checked before the work
    whose result it will hold."""
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give the path of a file to write")
    check_out(path.parent, option)


def _claim(out: Path, config: RunConfig, restart: bool = False) -> None:
    """Write run.json, or check that the one there describes this same run (with `restart`, a
    folder of another run is emptied, the lock aside, and this one starts there)."""
    path = out / "run.json"
    if path.exists():
        try:
            existing = read_run(out)
        except (RunFolderError, DamagedFileError):
            if not restart:
                raise
            existing = None
        if existing == config and not restart:
            return
        if not restart:
            diff = differences(to_data(config), to_data(existing))
            raise RunFolderError(
                f"{out} holds another run (differs in: {', '.join(diff)}); pass --restart to "
                "start over there, or another --out"
            )
        for child in out.iterdir():
            if child.name != LOCK_FILE:
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    atomic_write_json(path, {"format": FORMAT, "config": to_data(config), "versions": versions()})


def _split(task: Task, data: Path, split: str):
    result = task.load(data, split)
    if result.errors:
        warnings.warn(result.report(), stacklevel=2)
    if not result.trajectories:
        raise RunFolderError(f"{data}: split {split!r} has no trajectories")
    return result
