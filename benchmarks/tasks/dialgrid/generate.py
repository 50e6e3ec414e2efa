"""Generate a dialgrid dataset: parallel, deterministic, resumable.

Layout of `OUT`: `dataset.json` (config, then the splits when complete), and per split one folder
per trajectory, `OUT/<split>/<task_id>/{traj_data.json, frames.npz}`, each written to a temporary
folder and renamed, so a folder that exists is complete. Seeds a level cannot use (the bot fails,
nothing to do, a layout already in the dataset) are recorded under `OUT/<split>/.rejected/`.

Work goes in rounds: each round asks, per split and level, for as many new seeds as it is short,
and results are accepted in (split, level, seed) order. The same config therefore gives the same
dataset whatever `jobs` is, and a killed run, started again, skips every seed it has decided.

>>> import tempfile
>>> from benchmarks.tasks.dialgrid.config import DialGridConfig, SplitSpec
>>> cfg = DialGridConfig(splits=(SplitSpec("train", ("GoToLocal",), 2, 0),))
>>> manifest = generate(cfg, tempfile.mkdtemp(), jobs=1, progress=False)
>>> manifest["splits"]["train"]
['GoToLocal-0000000', 'GoToLocal-0000001']
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from benchmarks.infra.lock import LOCK_FILE, folder_lock
from benchmarks.tasks.dataset import MANIFEST, PSEUDO_SPLITS, damaged_files, file_records
from benchmarks.tasks.dialgrid.config import LEVELS, DialGridConfig
from benchmarks.tasks.dialgrid.record import Rejected, record
from benchmarks.tasks.frames import save_frames
from mat.shared.atomic import DamagedFileError, atomic_dir, atomic_write_json, read_json

FORMAT = 3  # bump when the files change meaning, so older datasets are refused (3: grammar)


FILES = ("traj_data.json", "frames.npz")  # of each trajectory, checksummed in the manifest


class DatasetMismatchError(ValueError):
    """OUT holds a dataset of another config: refuse rather than mix the two."""


@dataclass(frozen=True)
class Job:
    split: str
    level: str
    seed: int


@dataclass(frozen=True)
class Outcome:
    job: Job
    task_id: str
    layout: str | None  # None when rejected
    episodes: int = 0
    reason: str = ""


def generate(
    cfg: DialGridConfig,
    out: str | Path,
    jobs: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    verify: bool = False,
) -> dict:
    """Write the dataset of `cfg` to `out` (resuming what is there); returns the manifest.

    With `verify`, a finished dataset's files are checked against the sizes and checksums its
    manifest records, and a damaged trajectory is generated again, to the same bytes; the
    manifest returned then lists them under `"repaired"` (path -> what was wrong)."""
    out = Path(out)
    done = _finished(cfg, out)
    if done is not None and not (verify and damaged_files(out, done)):
        return done  # nothing to do, and nothing rewritten: concurrent readers are safe
    with folder_lock(out):  # a second writer is refused; readers of a finished one never wait
        if done is not None:
            return {**done, "repaired": _repair(cfg, out, done)}
        return _generate(cfg, out, jobs, progress, overwrite)


def _generate(cfg: DialGridConfig, out: Path, jobs, progress: bool, overwrite: bool) -> dict:
    done = _finished(cfg, out)  # again, under the lock: a writer may have finished meanwhile
    if done is not None:
        return done
    header = _start(cfg, out, overwrite)
    jobs = max(1, jobs or os.cpu_count() or 1)
    wanted = {(s.name, lvl): cfg.per_level(s) for s in cfg.splits for lvl in s.levels}
    next_seed = {(s.name, lvl): s.seed_base + cfg.seed for s in cfg.splits for lvl in s.levels}
    accepted: dict[tuple[str, str], list[Outcome]] = {key: [] for key in wanted}
    layouts: dict[str, str] = {}  # layout -> task_id, over the whole dataset
    order = {key: i for i, key in enumerate(wanted)}
    bar = _bar(sum(wanted.values()), progress)
    pool = _pool(jobs, cfg, out)
    try:
        while True:
            round_jobs = []
            for key, count in wanted.items():
                short = count - len(accepted[key])
                seeds = range(next_seed[key], next_seed[key] + short)
                round_jobs += [Job(key[0], key[1], seed) for seed in seeds]
                next_seed[key] += short
            if not round_jobs:
                break
            if bar is not None and bar.n + len(round_jobs) > bar.total:
                bar.total = bar.n + len(round_jobs)
            results = []
            runner = (
                pool.imap_unordered(_work, round_jobs, chunksize=4)
                if pool
                else map(_work, round_jobs)
            )
            for outcome in runner:
                results.append(outcome)
                if bar is not None:
                    bar.update(1)
            results.sort(key=lambda o: (order[(o.job.split, o.job.level)], o.job.seed))
            for outcome in results:
                key = (outcome.job.split, outcome.job.level)
                if outcome.layout is None:
                    continue
                if outcome.layout in layouts:
                    _reject_duplicate(out, outcome, layouts[outcome.layout])
                    continue
                layouts[outcome.layout] = outcome.task_id
                accepted[key].append(outcome)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    manifest = {**header, "complete": True, **_splits(cfg, accepted)}
    made = {s.name: manifest["splits"][s.name] for s in cfg.splits}  # not the pseudo halves
    manifest["files"] = file_records(out, made, FILES)
    atomic_write_json(out / MANIFEST, manifest)
    return manifest


def _repair(cfg: DialGridConfig, out: Path, manifest: dict) -> dict[str, str]:
    """Generate each damaged trajectory again (its folder names its level and seed), and check
    that it comes back as the manifest recorded it; what was wrong, per file."""
    damaged = damaged_files(out, manifest)
    folders = sorted({rel.rsplit("/", 1)[0] for rel in damaged})
    _init(cfg.to_dict(), str(out))
    for folder in folders:
        split, task_id = folder.split("/")
        level, seed = task_id.rsplit("-", 1)
        shutil.rmtree(out / folder, ignore_errors=True)
        _work(Job(split, level, int(seed)))
    still = damaged_files(out, manifest)
    if still:
        rel, problem = next(iter(still.items()))
        raise DatasetMismatchError(
            f"{out / rel}: generated again, it is still {problem}: this dialmat or minigrid "
            "makes other data than the one that made the dataset; replace it with dialmat "
            "data --restart"
        )
    return damaged


def _header(cfg: DialGridConfig) -> dict:
    return {
        "task": "dialgrid",
        "format": FORMAT,
        "config": json.loads(json.dumps(cfg.to_dict())),
        "minigrid_version": metadata.version("minigrid"),
    }


def _finished(cfg: DialGridConfig, out: Path) -> dict | None:
    """The manifest of a finished dataset of exactly this config, else None."""
    path = out / MANIFEST
    try:
        old = read_json(path, "")
    except (OSError, DamagedFileError):  # none, or damaged: _start says which
        return None
    return old if _same(old, cfg) and old.get("complete") else None


def _same(old: dict, cfg: DialGridConfig) -> bool:
    """Whether a manifest is of this config, minigrid and format. Configs compare as configs: a
    field added since (at its default) leaves a dataset made before it the same dataset."""
    header = _header(cfg)
    if any(old.get(k) != header[k] for k in header if k != "config"):
        return False
    try:
        return DialGridConfig.from_dict(old.get("config") or {}) == cfg
    except (TypeError, KeyError, ValueError):
        return False


def _start(cfg: DialGridConfig, out: Path, overwrite: bool) -> dict:
    header = _header(cfg)
    path = out / MANIFEST
    if path.exists():
        try:
            fix = "replace the dataset with `dialmat data --restart`, or choose another folder"
            old = read_json(path, fix)
        except DamagedFileError:
            if not overwrite:
                raise
            old = {}  # overwritten anyway: what it held does not matter
        same = _same(old, cfg)
        if not same and not overwrite:
            raise DatasetMismatchError(
                f"{out} holds a dialgrid dataset of another config (or minigrid version, or format)"
                "; replace it with dialmat data --restart (overwrite=True), or choose another "
                "folder"
            )
        if not same:
            for split in {s.name for s in cfg.splits} | set(old.get("splits", {})):
                shutil.rmtree(out / split, ignore_errors=True)
    elif any(p.name != LOCK_FILE for p in out.iterdir()) and not overwrite:  # ours: the lock
        raise DatasetMismatchError(
            f"{out} is not empty and holds no {MANIFEST}; choose another folder"
        )
    for split in cfg.splits:  # temporary folders of a killed run
        for stale in (out / split.name).glob(".*.*"):
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
    atomic_write_json(path, {**header, "complete": False})
    return header


def _splits(cfg: DialGridConfig, accepted: dict) -> dict:
    splits: dict[str, list[str]] = {s.name: [] for s in cfg.splits}
    episodes: dict[str, int] = {s.name: 0 for s in cfg.splits}
    halves: dict[str, list[str]] = {name: [] for name in PSEUDO_SPLITS}
    half_episodes = {name: 0 for name in PSEUDO_SPLITS}
    for (split, _), outcomes in accepted.items():
        splits[split] += [o.task_id for o in outcomes]
        episodes[split] += sum(o.episodes for o in outcomes)
        if split == "valid_unseen":  # every layout is unique, so alternating keeps them apart
            for i, o in enumerate(outcomes):
                halves[PSEUDO_SPLITS[i % 2]].append(o.task_id)
                half_episodes[PSEUDO_SPLITS[i % 2]] += o.episodes
    if "valid_unseen" in splits:
        splits.update(halves)
        episodes.update(half_episodes)
    return {"splits": splits, "subgoal_episodes": episodes}


def _reject_duplicate(out: Path, outcome: Outcome, first: str) -> None:
    shutil.rmtree(out / outcome.job.split / outcome.task_id, ignore_errors=True)
    _mark_rejected(out, outcome.job.split, outcome.task_id, f"duplicate layout of {first}", None)


def _mark_rejected(out: Path, split: str, task_id: str, reason: str, layout: str | None) -> None:
    atomic_write_json(
        out / split / ".rejected" / f"{task_id}.json", {"reason": reason, "layout": layout}
    )


# -- worker side: one environment per level, kept for the life of the process ------------------

_state: dict = {}


def _init(cfg_dict: dict, out: str) -> None:
    _state.update(cfg=DialGridConfig.from_dict(cfg_dict), out=Path(out), envs={})


def _pool(jobs: int, cfg: DialGridConfig, out: Path):
    _init(cfg.to_dict(), str(out))  # jobs=1 works in this process
    if jobs == 1:
        return None
    # spawn: no inherited torch threads or locks from a parent that imported torch
    ctx = multiprocessing.get_context("spawn")
    return ctx.Pool(jobs, initializer=_init, initargs=(cfg.to_dict(), str(out)))


def _work(job: Job) -> Outcome:
    cfg, out, envs = _state["cfg"], _state["out"], _state["envs"]
    level = LEVELS[job.level]
    task_id = f"{level.name}-{job.seed:07d}"
    folder = out / job.split / task_id
    marker = out / job.split / ".rejected" / f"{task_id}.json"
    again = "run the same `dialmat data` command again, which makes it anew"
    if marker.exists():
        info = read_json(marker, f"delete it and {again}")
        return Outcome(job, task_id, None, reason=info.get("reason", "rejected"))
    if (folder / "traj_data.json").exists():  # finished earlier: read, never rewrite
        return _outcome(job, read_json(folder / "traj_data.json", f"delete {folder} and {again}"))
    if job.level not in envs:
        envs[job.level] = level.make()
    env = envs[job.level]
    try:
        traj, frames = record(env, level, job.seed, job.split, cfg)
    except Rejected as exc:
        _mark_rejected(out, job.split, task_id, str(exc), None)
        return Outcome(job, task_id, None, reason=str(exc))
    with atomic_dir(folder) as tmp:  # the folder appears complete or not at all
        (tmp / "traj_data.json").write_text(json.dumps(traj, indent=1) + "\n")
        save_frames(tmp / "frames.npz", frames)
    return _outcome(job, traj)


def _outcome(job: Job, traj: dict) -> Outcome:
    lengths: dict[int, int] = {}
    for a in traj["plan"]["low_actions"]:
        lengths[a["high_idx"]] = lengths.get(a["high_idx"], 0) + 1
    return Outcome(job, traj["task_id"], traj["scene"]["layout"], episodes=len(lengths))


def _bar(total: int, progress: bool):
    if not progress:
        return None
    from encoders.progress import progress_bar

    return progress_bar(total=total, desc="dialgrid trajectories", unit="traj")
