"""The local launcher: the runs in a pool of fresh processes on this machine, `jobs` at a time.

Each run gets a process of its own, forked from a server that has imported the libraries and
done nothing else. A kill -9 of the ablation takes the pool with it (`benchmarks.orphans`);
Ctrl-C or a failed run cancels the pending runs and stops those in flight, which resume from
their checkpoints next time.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from benchmarks import orphans
from benchmarks.launchers import Finished, RunFailure, RunTask, failed, show_stages
from policies.distributed import check_device

PRELOAD = ("benchmarks.run", "open_clip", "transformers", "timm", "minigrid")


class LocalLauncher:
    """`jobs` runs at a time on this machine; with `keep_going`, a failed run does not stop
    the others."""

    def __init__(self, jobs: int = 1, keep_going: bool = False):
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs, self.keep_going = jobs, keep_going

    def describe(self, todo: int) -> str:
        return f"{min(self.jobs, max(todo, 1))} at a time"

    def check(self, device: str) -> None:
        check_device(device)  # this machine's

    def close(self) -> None:
        pass

    def run(self, tasks: Sequence[RunTask], finished: Finished, bar: Any) -> list[RunFailure]:
        # A fresh process per run: a worker reused for run after run grew to 2 GB and ran its
        # later evaluations 2x slower than a fresh process did, on the same episodes. Each is
        # forked from a server that has imported the libraries and done nothing else (no torch
        # threads, no state of the parent's): a spawned worker spent ~8 s of each run importing.
        ctx = get_context("forkserver")
        os.environ[orphans.PARENT] = str(os.getpid())  # the forkserver dies with this process
        ctx.set_forkserver_preload([orphans.__name__, *PRELOAD])
        failures: list[RunFailure] = []
        base = bar.n  # the stages of the runs finished before
        with ProcessPoolExecutor(
            self.jobs, mp_context=ctx, max_tasks_per_child=1, initializer=_leave_sigint_to_parent
        ) as pool:
            futures = {pool.submit(run_task, task): task for task in tasks}
            pending = set(futures)
            try:
                while pending:
                    done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
                    show_stages(bar, base, tasks)
                    for future in done:
                        task = futures[future]
                        try:
                            seconds = future.result()
                        except Exception as exc:  # reported by arm and seed; finished runs stay
                            failures.append(RunFailure(task, failed(exc), exc))
                            if not self.keep_going:
                                _stop(pool, futures)
                                return failures
                            continue
                        finished(task, seconds)
            except BaseException:  # Ctrl-C: no run starts, none goes on
                _stop(pool, futures)
                raise
        return failures


def run_task(task: RunTask, threads: int = 1) -> float:
    """One run in a worker process: train (resuming), then evaluate; the config as resolved
    by the parent, with `threads` torch threads. Returns the seconds taken."""
    import torch

    from benchmarks import run
    from benchmarks.console import one_line_warnings

    start = time.perf_counter()
    one_line_warnings()  # a worker's warnings read as the parent's do
    torch.set_num_threads(threads)  # runs are the parallelism; more would fight over the cores
    tracker = None
    if task.track is not None:
        from benchmarks.tracking import open_tracker
        from policies.overrides import to_data

        name = f"{task.variant}-s{task.seed}"
        tracker = open_tracker(task.track, task.folder, name, to_data(task.config))
    on_epoch = tracker.epochs if tracker else None
    run.train_run(task.config, task.folder, progress=False, device=task.device, on_epoch=on_epoch)
    if tracker:  # every epoch, also those of a stage a killed run had finished unlogged
        history = Path(task.folder) / "performer" / "history.json"
        tracker.epochs(json.loads(history.read_text())["history"])
    result = run.eval_run(
        task.folder, task.split, task.questioner, progress=False, device=task.device
    )
    if tracker:
        tracker.final(result["summary"])
        tracker.close()
    return time.perf_counter() - start


def _leave_sigint_to_parent() -> None:
    """A worker ignores Ctrl-C, which the terminal sends to every process of the group: the
    parent stops the workers itself (`_stop`), with one message instead of a traceback each.
    SIGTERM, which `_stop` sends, exits through Python's own exit, so that what the worker
    holds is released, not reported leaked."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_term)


def _exit_on_term(signum, frame) -> None:
    raise SystemExit(128 + signum)


def _stop(pool: ProcessPoolExecutor, futures, grace: float = 10.0) -> None:
    """Cancel the runs not started and stop those in flight (each resumes from its last
    checkpoint next time; every file is written atomically): SIGTERM, then SIGKILL for a worker
    still alive after `grace` seconds. Python before 3.14 has no public call to stop a pool's
    running workers, so their processes are signalled by hand."""
    for future in futures:
        future.cancel()
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        process.terminate()
    end = time.monotonic() + grace
    for process in processes:
        process.join(max(end - time.monotonic(), 0))
        if process.is_alive():
            process.kill()
    pool.shutdown(wait=False, cancel_futures=True)
