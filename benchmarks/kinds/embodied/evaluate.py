"""One embodied run's evaluation: its episodes online with a Questioner, robust accuracy on their
expert demos, and a split's teacher-forced loss; written to `eval/<split>-<questioner>.json`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.config import RunConfig, home
from benchmarks.kinds.embodied.data import demos_from_episodes
from benchmarks.kinds.embodied.folder import FORMAT, RunFolderError, load_split, read_run
from benchmarks.kinds.embodied.preflight import check_split
from benchmarks.kinds.embodied.train import QUESTIONERS, load_performer, load_questioner
from benchmarks.stats.metrics import EpisodeOutcome, robust_summary, summarize
from benchmarks.tasks import create_task
from benchmarks.tasks.base import VectorEnv
from mat.shared.atomic import (
    atomic_write_json,
    read_json,
)
from policies.distributed import check_device
from policies.features import FeatureTables
from policies.online import run_episodes
from policies.overrides import to_data
from policies.robust import robustness
from policies.train import validation_loss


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
    loss (`split_loss`). `data`: where the run's dataset is now, if it moved since training.

    Args:
        out: the trained run's folder.
        split: the split evaluated on.
        questioner: "learned", "never", "all" or "appearance".
        episodes: evaluate the split's first this many episodes; None for all.
        envs: episodes stepped together; None for the run's `eval.envs`.
        progress: show progress bars.
        loss: add the split's teacher-forced loss to the summary.
        device: where the performer runs, e.g. "cpu" or "cuda".
        data: where the run's dataset is now; None for where it was trained.
        restart: evaluate again, instead of reading back an earlier evaluation.
    """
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
    every = load_split(task, data, split).episodes()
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
    training's validation.

    Args:
        out: the trained run's folder.
        split: the split whose expert demos are scored.
        progress: show progress bars (the features).
    """
    out = Path(out)
    config = read_run(out)
    if not (out / "performer" / "done").exists():
        raise RunFolderError(f"{out}: the performer has not finished training")
    task = create_task(config.task.name)
    performer = load_performer(out, config.variant)
    episodes = load_split(task, Path(config.data), split).episodes()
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
    """Episodes online, `venv.num_envs` at a time, as `EpisodeOutcome`s in episode order.

    Args:
        performer (policies.Performer): the performer that acts.
        venv (VectorEnv): the vector environment the episodes run in.
        episodes: the split's episodes to run.
        questioner (policies.online.Questioner): what decides the questions asked.
        progress (bool): show a progress bar.
    """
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
