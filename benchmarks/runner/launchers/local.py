"""The local launcher: each run in a fresh process of its own on this machine, `jobs` at a time.

Each process is forked from a server that has imported the libraries and done nothing else. A
kill -9 of the ablation takes them with it (`benchmarks.infra.orphans`); Ctrl-C or a failed run
starts no other run and stops those in flight, which resume from their checkpoints next time.
The launcher starts and stops these processes itself, not through a `ProcessPoolExecutor`:
Python before 3.14 cannot stop a pool's running workers, and a pool stopped by hand while its
workers end replaced them, could start a queued run, and crashed its thread with a traceback
(Python before 3.13, seen under load).
"""

from __future__ import annotations

import os
import pickle
import signal
import time
import traceback
from collections.abc import Sequence
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from typing import Any

from benchmarks.infra import orphans
from benchmarks.runner.launchers import Finished, RunFailure, RunTask, failed, show_stages
from policies.distributed import check_device

# imported once by the server the workers fork from, so that no run imports them again
PRELOAD = (
    "benchmarks.kinds.embodied.train",
    "benchmarks.kinds.embodied.evaluate",
    "open_clip",
    "transformers",
    "timm",
    "minigrid",
)
GRACE_S = 10.0  # a stopped run's time to unwind after SIGTERM, before SIGKILL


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
        todo, running = list(tasks), []
        try:
            while todo or running:
                while todo and len(running) < self.jobs:
                    running.append(_Worker(ctx, todo.pop(0)))
                wait([h for w in running for h in w.handles], timeout=1.0)
                show_stages(bar, base, tasks)
                for worker in [w for w in running if w.ended()]:
                    running.remove(worker)
                    outcome = worker.outcome()
                    if isinstance(outcome, RunFailure):  # reported by arm and seed
                        failures.append(outcome)
                        if not self.keep_going:
                            return failures  # `finally` stops the others; finished runs stay
                    else:
                        finished(worker.task, outcome)
        finally:  # also on Ctrl-C: no run starts, none goes on
            _stop(running)
        return failures


class _Worker:
    """One run in a process of its own, and the one reply it sends: its seconds, or what it
    raised. It ends without a reply when it is killed (SIGKILL, out of memory) or stopped."""

    def __init__(self, ctx, task: RunTask):
        self.task = task
        self.conn, reply = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_work, args=(task, reply))
        self.process.start()
        reply.close()  # the child's end: EOF here once the child has gone
        self.reply: tuple | None = None

    @property
    def handles(self) -> list:
        # The reply is read as soon as it comes: a child blocked writing a long one to a full
        # pipe would never exit.
        return [self.process.sentinel] + ([self.conn] if self.reply is None else [])

    def ended(self) -> bool:
        if self.reply is None and self.conn.poll():
            try:
                self.reply = self.conn.recv()
            except Exception:  # EOF: gone without a reply; or one that cannot be read
                self.reply = ()
        return not self.process.is_alive()

    def outcome(self) -> float | RunFailure:
        self.ended()  # a reply sent just before the exit
        self.process.join()
        self.conn.close()
        if self.reply and self.reply[0] == "done":
            return self.reply[1]
        if self.reply and self.reply[0] == "raised":
            _, exc, where = self.reply
            exc.__cause__ = _RemoteTraceback(where)
            return RunFailure(self.task, failed(exc), exc)
        code = self.process.exitcode
        how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
        return RunFailure(self.task, f"ended without a result ({how}; out of memory?)")


class _RemoteTraceback(Exception):
    """The traceback of a run that raised in its process, as the cause of what it raised."""

    def __str__(self) -> str:
        return "\n" + self.args[0]


def _work(task: RunTask, reply: Connection) -> None:
    """A worker process: the run, then one reply. SIGTERM from `_stop` raises SystemExit in
    the run, which unwinds it (its `finally` blocks, its locks) and ends the process."""
    _leave_sigint_to_parent()
    try:
        seconds = run_task(task)
    except Exception as exc:
        where = traceback.format_exc()
        try:
            pickle.loads(pickle.dumps(exc))  # both ways: some pickle but cannot be rebuilt
        except Exception:  # an exception that cannot cross processes: its words do
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        reply.send(("raised", exc, where))
    else:
        reply.send(("done", seconds))


def run_task(task: RunTask, threads: int = 1) -> float:
    """One run in a worker process: train (resuming), then evaluate, as its kind does; the
    config as resolved by the parent, with `threads` torch threads. Returns the seconds."""
    import torch

    from benchmarks.infra.console import one_line_warnings
    from benchmarks.kinds import get_kind

    start = time.perf_counter()
    one_line_warnings()  # a worker's warnings read as the parent's do
    torch.set_num_threads(threads)  # runs are the parallelism; more would fight over the cores
    if task.track is None:
        get_kind(task.kind).run(task)
    else:
        from benchmarks.infra.tracking import open_tracker

        # its MLflow run ends as this block does: FINISHED, FAILED, or KILLED when stopped
        with open_tracker(task.track, task.folder, task.config) as tracker:
            tracker.final(get_kind(task.kind).run(task, tracker)["summary"])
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


def _stop(workers: Sequence[_Worker], grace: float = GRACE_S) -> None:
    """Stop the runs in flight (each resumes from its last checkpoint next time; every file is
    written atomically): SIGTERM, then SIGKILL for a process still alive after `grace` s."""
    for worker in workers:
        worker.process.terminate()
    end = time.monotonic() + grace
    for worker in workers:
        worker.process.join(max(end - time.monotonic(), 0))
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join()
        worker.conn.close()
