"""An embodied run's folder: `run.json` says what run it is (variant, task, preset, seed, every
config, the versions), and the folder is claimed for that run before any of its stages writes.

A run folder holds `run.json` and one artefact per finished stage: `performer/best.pt` with
`performer/done`, then `questioner.pt`, then `eval/<split>-<questioner>.json` (`train`,
`evaluate`). A folder of another variant, config or format version is refused.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

from benchmarks.config import RunConfig
from benchmarks.infra.folders import versions
from benchmarks.infra.lock import LOCK_FILE
from benchmarks.tasks.base import Task
from mat.shared.atomic import (
    DamagedFileError,
    atomic_write_json,
    read_json,
)
from policies.overrides import ConfigError, differences, from_data, to_data

FORMAT = 2  # of run.json; a folder of another format is refused


class RunFolderError(ValueError):
    """The run folder holds another run (variant, config, seed, format) or is incomplete."""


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


def claim(out: Path, config: RunConfig, restart: bool = False) -> None:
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


def load_split(task: Task, data: Path, split: str):
    result = task.load(data, split)
    if result.errors:
        warnings.warn(result.report(), stacklevel=2)
    if not result.trajectories:
        raise RunFolderError(f"{data}: split {split!r} has no trajectories")
    return result
