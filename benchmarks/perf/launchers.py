"""What the Ray launcher costs against the local one: the same ablation under each, one after
the other in one command, on this machine (`dialmat perf launchers`; the `ray` extra).

Both run the preset's ablation with `jobs` runs at a time, from the same DIALMAT_HOME, each in
a fresh output folder: the local launcher first, which also makes the data and the feature
cache (not timed: both then read the same cache), then Ray on a private cluster started for the
command with room for `jobs` runs of 1 CPU. Measured for each:

- start: what the launcher does before the first run (Ray: starting its cluster);
- runs: the wall time of the run phase, from the first run submitted to the last finished;
- per run: a run's own seconds (train and evaluate, inside its process: the same code under
  both), and the slot time it took beyond that, `runs x jobs / count - own`: the process start,
  the imports, the scheduling, the waiting for the last run of a wave.

The ratio is Ray's run phase over the local one, and what Ray adds per run is the difference
in slot time, `(ray - local run phase) x jobs / count`, of which the difference in own seconds
is inside the run: a fresh Ray worker imports the libraries that the local forkserver has
preloaded. `same results` says whether every run measured the same (episodes, summary, robust
counts) under both, as the tests require.

>>> LauncherPerfConfig().preset, LauncherPerfConfig(preset="quick").jobs
('tiny', 2)
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.runner import ablate
from benchmarks.runner.launchers import Finished, RunFailure, RunTask
from benchmarks.runner.launchers.local import LocalLauncher


@dataclass(frozen=True)
class LauncherPerfConfig:
    preset: str = "tiny"  # "quick" for the quick ablation
    variants: tuple[str, ...] = ()  # the preset's
    seeds: tuple[int, ...] = ()  # the preset's
    jobs: int = 2
    overrides: tuple[tuple[str, Any], ...] = ()  # ("train.epochs", 1): a smoke run


class _Timed:
    """A launcher, timed: its start (`check`), its run phase, each run's own seconds."""

    def __init__(self, inner):
        self.inner, self.start_s, self.run_s, self.own = inner, 0.0, 0.0, []

    def describe(self, todo: int) -> str:
        return self.inner.describe(todo)

    def check(self, device: str) -> None:
        start = time.perf_counter()
        self.inner.check(device)
        self.start_s += time.perf_counter() - start

    def close(self) -> None:
        self.inner.close()

    def run(self, tasks: Sequence[RunTask], finished: Finished, bar: Any) -> list[RunFailure]:
        def each(task: RunTask, seconds: float) -> None:
            self.own.append(seconds)
            finished(task, seconds)

        start = time.perf_counter()
        try:
            return self.inner.run(tasks, each, bar)
        finally:
            self.run_s = time.perf_counter() - start


def run(config: LauncherPerfConfig = LauncherPerfConfig()) -> dict[str, Any]:
    """Both launchers on the preset's ablation; the figures of each and the ratio."""
    from benchmarks.runner.launchers.ray import RayLauncher

    ab = ablate.AblationConfig(config.preset, config.variants, config.seeds, dict(config.overrides))
    rows, outcomes = [], []
    with tempfile.TemporaryDirectory(prefix="dialmat-perf-launchers-") as folder:
        for name, inner in (
            ("local", LocalLauncher(config.jobs)),
            ("ray", RayLauncher(jobs=config.jobs)),
        ):
            timed = _Timed(inner)
            results = ablate.ablate(ab, Path(folder) / name, progress=False, launcher=timed)
            count = len(timed.own)
            own = sum(timed.own) / count
            rows.append(
                {
                    "launcher": name,
                    "runs": count,
                    "start_s": timed.start_s,
                    "run_phase_s": timed.run_s,
                    "own_per_run_s": own,
                    "overhead_per_run_s": timed.run_s * config.jobs / count - own,
                }
            )
            outcomes.append({(r["variant"], r["seed"]): _measured(r) for r in results["runs"]})
    local, ray = rows
    return {
        "preset": config.preset,
        "jobs": config.jobs,
        "rows": rows,
        "ray_over_local": ray["run_phase_s"] / local["run_phase_s"],
        # the slot time Ray adds to a run: outside the run, and inside it (a fresh Ray worker
        # imports the libraries that the local launcher's forkserver has preloaded)
        "added_per_run_s": (ray["run_phase_s"] - local["run_phase_s"]) * config.jobs / ray["runs"],
        "added_inside_run_s": ray["own_per_run_s"] - local["own_per_run_s"],
        "same_results": outcomes[0] == outcomes[1],
    }


def _measured(run: dict) -> tuple:
    return (run["summary"], run["episodes"], run.get("robust"))


def format_table(r: dict) -> str:
    lines = [
        f"launchers: the {r['preset']} ablation, {r['jobs']} runs at a time, on this machine",
        "| launcher | runs | start | run phase | own per run | overhead per run |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    lines += [
        f"| {row['launcher']} | {row['runs']} | {row['start_s']:.1f} s | "
        f"{row['run_phase_s']:.1f} s | {row['own_per_run_s']:.1f} s | "
        f"{row['overhead_per_run_s']:.1f} s |"
        for row in r["rows"]
    ]
    same = "yes" if r["same_results"] else "NO"
    lines.append(
        f"Ray's run phase over the local one: {r['ray_over_local']:.2f}; Ray adds "
        f"{r['added_per_run_s']:.1f} s of slot time per run ({r['added_inside_run_s']:.1f} s of "
        f"it inside the run); same results under both: {same}"
    )
    return "\n".join(lines)
