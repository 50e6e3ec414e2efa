"""The Ray launcher: each run of an ablation a Ray task, on a running cluster or on one this
command starts for itself (the `dialmat[ray]` extra).

Each run asks for its own resources (`cpus_per_run`, `gpus_per_run`; Ray sets
`CUDA_VISIBLE_DEVICES`, so `--device cuda` is the task's own GPU) and gets a fresh worker
process (`max_calls=1`), as local runs do. The run folders, on a filesystem the driver and the
workers share, stay the record: a finished run is skipped on rerun and an interrupted one
resumes from its checkpoints. A run whose worker or node died is retried (`max_retries`); one
whose code raised is not, and is reported by arm and seed. `DIALMAT_HOME`, every other
`DIALMAT_*` variable and the driver's working folder reach the workers.

A cluster this command starts is private to this machine: with Ray 2.61 a plain start listens
on every interface (even with `--node-ip-address 127.0.0.1`), and even with usage stats off it
asks the cloud metadata address (169.254.169.254) what machine it is on and posts to Ray's
usage server that reporting is off. `PRIVATE_ENV` keeps every socket on 127.0.0.1 and every
such request on a closed loopback port; the token and temporary files go under a temporary
folder, not `~/.ray`. Measured with `ss` in `tests/test_ray.py`.

>>> RayLauncher(cpus_per_run=2).describe(10)
'as Ray tasks of 2 CPUs and 0 GPUs each, on a cluster started for this command'
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks.config import home
from benchmarks.launchers import Finished, RunFailure, RunTask, failed, show_stages
from encoders.shared.atomic import atomic_write_json

EXTRA = "dialmat[ray]"
LOCK_WAIT_S = 120.0  # how long a retried run waits for a lock a dead node's run may still hold
PROXIES = ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "NO_PROXY", "no_proxy")
CLOSED = "http://127.0.0.1:9"  # the discard port: nothing listens there, a request fails at once
PRIVATE_ENV = {
    # the node's address is loopback, and every socket binds there, not on every interface
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_USAGE_STATS_REPORT_URL": f"{CLOSED}/",  # where "reporting is off" would be posted
    # any other HTTP a Ray process makes (the cloud metadata probes) goes nowhere
    **{name: CLOSED for name in PROXIES if "no" not in name.lower()},
    "NO_PROXY": "127.0.0.1,localhost",
    "no_proxy": "127.0.0.1,localhost",
}


class LauncherError(ValueError):
    """The launcher cannot run the ablation as asked: no Ray, no such resources, bad options."""


def import_ray():
    """Ray, or one line naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise LauncherError(
            f"--launcher ray needs Ray, which is not installed: pip install '{EXTRA}'"
        ) from None
    return ray


class RayLauncher:
    """Runs as Ray tasks: on the cluster at `address` ("auto", "HOST:PORT"), or on a private
    one started for the command with room for `jobs` runs at a time."""

    def __init__(
        self,
        address: str | None = None,
        cpus_per_run: float = 1.0,
        gpus_per_run: float = 0.0,
        max_retries: int = 2,
        keep_going: bool = False,
        jobs: int | None = None,
    ):
        if cpus_per_run <= 0 or gpus_per_run < 0:
            raise LauncherError(
                f"--cpus-per-run must be > 0 and --gpus-per-run >= 0, got {cpus_per_run:g} "
                f"and {gpus_per_run:g}"
            )
        if max_retries < 0:
            raise LauncherError(f"--max-retries must be >= 0, got {max_retries}")
        if address is not None and jobs is not None:
            raise LauncherError(
                "--jobs sizes a cluster started for the command; a cluster at --address runs "
                "as many runs at a time as its resources hold"
            )
        self.address, self.cpus, self.gpus = address, float(cpus_per_run), float(gpus_per_run)
        self.max_retries, self.keep_going = max_retries, keep_going
        self.jobs = jobs or os.cpu_count() or 1
        self._ray = None
        self._started: Path | None = None  # the private cluster's temporary folder
        self._environ: dict[str, str | None] = {}

    @property
    def where(self) -> str:
        return (
            f"the cluster at {self.address}"
            if self.address
            else "a cluster started for this command"
        )

    def describe(self, todo: int) -> str:
        return f"as Ray tasks of {self.cpus:g} CPUs and {self.gpus:g} GPUs each, on {self.where}"

    def check(self, device: str) -> None:
        """Ray, the cluster and its resources, before any work: a run asking for what no node
        has would wait forever."""
        if device.startswith("cuda") and self.gpus < 1:
            raise LauncherError(
                "--device cuda under --launcher ray needs --gpus-per-run 1 or more: Ray gives "
                "each run its own GPUs"
            )
        ray = self._import()
        self._connect(ray)
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        fits = [n for n in nodes if _has(n, "CPU", self.cpus) and _has(n, "GPU", self.gpus)]
        if not fits:
            have = "; ".join(
                f"{n['NodeManagerAddress']}: {n['Resources'].get('CPU', 0):g} CPUs, "
                f"{n['Resources'].get('GPU', 0):g} GPUs"
                for n in nodes
            )
            self.close()
            raise LauncherError(
                f"no node of {self.where} has the {self.cpus:g} CPUs and {self.gpus:g} GPUs a "
                f"run asks for (--cpus-per-run, --gpus-per-run); its nodes: {have or 'none'}"
            )

    def _import(self):
        """Ray; for a cluster of its own, imported after `PRIVATE_ENV` is set, since Ray reads
        it once, on import (imported before, it listens on every interface)."""
        imported = sys.modules.get("ray")
        if self.address is None and not (imported and imported.is_initialized()):
            self._started = temp_folder()
            self._set_env(private_env(self._started))
            if imported and imported._private.ray_constants.ENABLE_RAY_CLUSTER:
                self.close()
                raise LauncherError(
                    "ray was imported before the launcher could keep its cluster on this "
                    "machine: set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before importing ray, or "
                    "start a cluster and pass its address"
                )
        return import_ray()

    def _connect(self, ray) -> None:
        self._ray = ray
        if ray.is_initialized():  # a caller's own connection: used, and left to the caller
            return
        quiet = dict(configure_logging=False, log_to_driver=True)
        if self.address:
            ray.init(address=self.address, **quiet)
            return
        ray.init(
            num_cpus=self.jobs * self.cpus,
            include_dashboard=False,
            _temp_dir=str(self._started / "ray"),
            **quiet,
        )

    def _set_env(self, env: Mapping[str, str]) -> None:
        """Set `env` here (the cluster's processes inherit it), keeping what was there."""
        for name, value in env.items():
            self._environ.setdefault(name, os.environ.get(name))
            os.environ[name] = value

    def close(self) -> None:
        """Stop the cluster this command started, and put the environment back."""
        if self._started is not None:
            if self._ray is not None and self._ray.is_initialized():
                self._ray.shutdown()
            shutil.rmtree(self._started, ignore_errors=True)
            self._started = None
        for name, value in self._environ.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        self._environ = {}

    def run(self, tasks: Sequence[RunTask], finished: Finished, bar: Any) -> list[RunFailure]:
        ray = self._ray
        threads = max(1, int(self.cpus))
        remote = ray.remote(max_calls=1)(run_on_ray).options(  # a fresh process per run
            num_cpus=self.cpus,
            num_gpus=self.gpus,
            max_retries=self.max_retries,  # a dead worker or node; never an exception
            retry_exceptions=False,
            runtime_env={"env_vars": self._worker_env()},
        )
        cwd = os.getcwd()
        pending = {remote.remote(task, cwd, threads): task for task in tasks}
        failures: list[RunFailure] = []
        base = bar.n
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                show_stages(bar, base, tasks)
                for ref in ready:
                    task = pending.pop(ref)
                    try:
                        info = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # the run's code raised
                        cause = exc.cause if exc.cause is not None else exc
                        failure = RunFailure(task, failed(cause), cause)
                    except ray.exceptions.RayError as exc:  # its worker or node died, again
                        failure = RunFailure(
                            task,
                            f"lost its worker or node {self.max_retries + 1} times "
                            f"({type(exc).__name__}; --max-retries {self.max_retries})",
                            exc,
                        )
                    else:
                        info["node"] = self._addresses().get(info["node_id"])
                        atomic_write_json(Path(task.folder) / "ray.json", info)
                        finished(task, info["seconds"])
                        continue
                    failures.append(failure)
                    if not self.keep_going:
                        _cancel(ray, pending)
                        return failures
        except BaseException:  # Ctrl-C: the runs in flight stop, and resume next time
            _cancel(ray, pending)
            raise
        return failures

    def _addresses(self) -> dict[str, str]:
        """node id -> the node's address, as the cluster lists it."""
        return {n["NodeID"]: n["NodeManagerAddress"] for n in self._ray.nodes()}

    def _worker_env(self) -> dict[str, str]:
        """What the workers' environment must hold: DIALMAT_HOME (absolute) and the other
        DIALMAT_* variables; and, under a private cluster, the proxies as they were before it
        pointed them at a closed port for Ray's own processes."""
        env = {k: v for k, v in os.environ.items() if k.startswith("DIALMAT_")}
        env["DIALMAT_HOME"] = str(home().resolve())
        if self._started is not None:
            env.update({name: self._environ.get(name) or "" for name in PROXIES})
        return env


def run_on_ray(task: RunTask, cwd: str, threads: int) -> dict[str, Any]:
    """One run in a Ray worker: in the driver's working folder (shared, or the same path),
    with `threads` torch threads; returns where it ran and the seconds it took. A lock still
    held (a dead node's run, until the shared filesystem lets it go) is waited for, with a
    backoff, for up to `LOCK_WAIT_S`."""
    import ray

    from benchmarks.launchers.local import run_task
    from benchmarks.lock import FolderLockedError

    with contextlib.suppress(OSError):  # a node without that path reads absolute paths only
        os.chdir(cwd)
    deadline, pause = time.monotonic() + LOCK_WAIT_S, 1.0
    while True:
        try:
            seconds = run_task(task, threads)
            break
        except FolderLockedError:
            if time.monotonic() + pause > deadline:
                raise
            time.sleep(pause)
            pause = min(2 * pause, 30.0)
    context = ray.get_runtime_context()
    return {
        "seconds": seconds,
        "node_id": context.get_node_id(),
        "pid": os.getpid(),
        "gpu_ids": [str(g) for g in ray.get_gpu_ids()],
        "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
    }


def temp_folder() -> Path:
    """A new folder for a private cluster's files. Ray's socket paths add about 88 bytes to it,
    and a Unix socket's path stops at 107: a longer temporary root than 16 bytes (a TMPDIR deep
    in a home or a test's folder) would fail to start, so /tmp is taken instead."""
    root = tempfile.gettempdir()
    return Path(tempfile.mkdtemp(prefix="dialmat-ray-", dir=root if len(root) <= 16 else "/tmp"))


def private_env(folder: str | os.PathLike) -> dict[str, str]:
    """The environment a cluster private to this machine starts in (`PRIVATE_ENV`), with its
    token and temporary files under `folder` rather than `~/.ray` and `/tmp/ray`. For
    `ray.init`, `ray start` or `ray.cluster_utils.Cluster` alike.

    >>> env = private_env(tempfile.mkdtemp())
    >>> env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"], len(Path(env["RAY_AUTH_TOKEN_PATH"]).read_text())
    ('0', 64)
    """
    token = Path(folder) / "auth_token"
    token.write_text(secrets.token_hex(32))
    (Path(folder) / "ray").mkdir(exist_ok=True)  # Ray's own root (`temp_dir`) under RAY_TMPDIR
    # RAY_TMPDIR: the session folders and the address file, not /tmp/ray
    return {**PRIVATE_ENV, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_TMPDIR": str(folder)}


def _has(node: Mapping[str, Any], resource: str, amount: float) -> bool:
    return amount == 0 or node["Resources"].get(resource, 0) >= amount


def _cancel(ray, pending: Mapping[Any, RunTask]) -> None:
    """Stop the runs not finished: their workers are killed, their folders resume next time."""
    for ref in pending:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
