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

That cluster dies with its command, however the command dies. Ray ties its GCS and raylet to
the driver, but not the raylet's agents: after a kill -9 of the driver they lived 60-90 s on,
one of them listening. So a watchdog process (`WATCHDOG`) waits for the driver to end, then
kills every process of the cluster and removes its folder, token included; and should the
watchdog be killed too, the next command to start a cluster does the same for every folder
whose driver has gone (`remove_stale`). Tested in `tests/test_ray_hardening.py`.

>>> RayLauncher(cpus_per_run=0.5).describe(10)
'as Ray tasks of 0.5 CPUs and 0 GPUs each, on a cluster started for this command'
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks.config import home
from benchmarks.infra.lock import LOCK_FILE, FolderLockedError, folder_lock
from benchmarks.runner.launchers import Finished, RunFailure, RunTask, failed, show_stages
from mat.shared.atomic import atomic_write_json

EXTRA = "dialmat[ray]"
LOCK_WAIT_S = 120.0  # how long a retried run waits for a lock a dead node's run may still hold
PROXIES = ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "NO_PROXY", "no_proxy")
CLOSED = "http://127.0.0.1:9"  # the discard port: nothing listens there, a request fails at once
CONNECT_S = 5.0  # how long a cluster's address has to answer: Ray itself retries for minutes
LOCAL_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "0": this node's address is 127.0.0.1
PRIVATE_ENV = {
    # the node's address is loopback, and every socket binds there, not on every interface
    LOCAL_ONLY: "0",
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_USAGE_STATS_REPORT_URL": f"{CLOSED}/",  # where "reporting is off" would be posted
    # any other HTTP a Ray process makes (the cloud metadata probes) goes nowhere
    **{name: CLOSED for name in PROXIES if "no" not in name.lower()},
    "NO_PROXY": "127.0.0.1,localhost",
    "no_proxy": "127.0.0.1,localhost",
}


# The watchdog of a cluster started for a command: `python -I -c WATCHDOG FOLDER`, which imports
# nothing of dialmat's (a moment to start, a few MB to keep). Only the driver holds its stdin
# open, so EOF comes when the driver ends, however it ends. Then every process of the cluster is
# killed, until none is left, and the folder goes. A process is the cluster's when it started
# with its RAY_TMPDIR (the GCS, the raylet, the workers), or has a file open in its folder (its
# log: the raylet's agents, whose process titles overwrite what /proc shows of their
# environment). Started with stdin at EOF, it does that at once: for the folder of a cluster
# whose driver and watchdog are both dead.
WATCHDOG = r"""
import os, shutil, signal, sys, time
folder = sys.argv[1]
while sys.stdin.buffer.read(1 << 16):
    pass
mark, inside = b"RAY_TMPDIR=" + os.fsencode(folder), os.path.join(folder, "")


def ours(pid):
    try:
        with open(f"/proc/{pid}/environ", "rb") as environ:
            if mark in environ.read().split(b"\0"):
                return True
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:  # gone, or not ours to read
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(inside):
                return True
        except OSError:
            pass
    return False


spared = {os.getpid(), os.getppid()}  # this one, and a driver that is closing the cluster
for _ in range(100):  # again, in case one started while the others died
    pids = [int(p) for p in os.listdir("/proc") if p.isdigit()] if os.path.isdir("/proc") else []
    found = [pid for pid in pids if pid not in spared and ours(pid)]
    for pid in found:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    if not found:
        break
    time.sleep(0.1)
shutil.rmtree(folder, ignore_errors=True)
"""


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
    one started for the command with room for `jobs` runs at a time (default: as many as this
    machine's cores hold). A run gets `cpus_per_run` CPUs and as many torch threads (whole
    ones, at least one); a cluster of its own has no more CPUs than the machine."""

    def __init__(
        self,
        address: str | None = None,
        cpus_per_run: float = 1.0,
        gpus_per_run: float = 0.0,
        max_retries: int = 2,
        keep_going: bool = False,
        jobs: int | None = None,
    ):
        if not (math.isfinite(cpus_per_run) and cpus_per_run > 0):
            raise LauncherError(f"--cpus-per-run must be a finite number > 0, got {cpus_per_run:g}")
        if not (math.isfinite(gpus_per_run) and gpus_per_run >= 0):
            raise LauncherError(
                f"--gpus-per-run must be a finite number >= 0, got {gpus_per_run:g} (0: none)"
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
        self.threads = max(1, int(self.cpus))  # a run's torch threads: its whole CPUs, at least 1
        self.jobs = jobs or max(1, (os.cpu_count() or 1) // self.threads)
        self._ray = None
        self._started: Path | None = None  # the private cluster's temporary folder
        self._owner = contextlib.ExitStack()  # its folder's lock and its watchdog
        self._environ: dict[str, str | None] = {}
        self._check_where()  # at once: the ablation's own checks, before `check`, take seconds

    def _check_where(self) -> None:
        """What can be told without Ray: that something answers at the address, as given; that
        this machine has the CPUs a run asks for, for a cluster of its own."""
        if self.address not in (None, "auto"):
            _answers(self.address)
        cores = os.cpu_count() or 1
        if self.address is None and self.cpus > cores and not _callers_ray():
            raise LauncherError(
                f"--cpus-per-run {self.cpus:g} is more than this machine's {cores} CPUs, all "
                f"that a cluster started for this command has: give at most {cores}, or the "
                "--address of a cluster with bigger nodes"
            )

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
        try:
            ray = self._import()
            self._connect(ray)
            nodes = [n for n in ray.nodes() if n.get("Alive")]
        except BaseException:
            self.close()
            raise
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
        """Ray, imported once what it reads on import is set: for a cluster of its own,
        `PRIVATE_ENV` (imported before, it listens on every interface); for a loopback
        `--address`, that this node is 127.0.0.1 (else Ray turns 127.0.0.1 into this machine's
        interface address, and goes there)."""
        imported = sys.modules.get("ray")
        if _callers_ray():
            return imported
        if self.address is None:
            _import_after_env(imported, "keep its cluster on this machine")
            self._start_own()
        elif self.address != "auto" and _loopback(split_address(self.address)[0]):
            _import_after_env(imported, f"keep {self.address} on loopback")
            self._set_env({LOCAL_ONLY: "0"})
        return import_ray()

    def _start_own(self) -> None:
        """The folder of a cluster of its own, locked while this process lives (how a later
        command tells it from a dead one's), and its watchdog; then the environment it starts
        in. The watchdog has its own session, so that Ctrl-C, or a kill of the command's
        process group, leaves it to clean up."""
        self._started = temp_folder()
        self._owner.enter_context(folder_lock(self._started))
        watchdog = subprocess.Popen(
            [sys.executable, "-I", "-c", WATCHDOG, str(self._started)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        self._owner.callback(_stop_watchdog, watchdog)
        self._set_env(private_env(self._started))  # after the watchdog: not a cluster process

    def _connect(self, ray) -> None:
        self._ray = ray
        if ray.is_initialized():  # a caller's own connection: used, and left to the caller
            return
        quiet = dict(configure_logging=False, log_to_driver=True)
        if self.address:
            try:
                ray.init(address=self.address, **quiet)
            except ConnectionError as exc:  # no cluster for 'auto', no token or not its token
                why = " ".join(str(exc).split())  # Ray's own words, on one line
                raise LauncherError(f"--address {self.address}: {why}") from None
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
            self._owner.close()  # the watchdog finds nothing left, and the lock goes
            self._started = None
        for name, value in self._environ.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        self._environ = {}

    def run(self, tasks: Sequence[RunTask], finished: Finished, bar: Any) -> list[RunFailure]:
        ray = self._ray
        remote = ray.remote(max_calls=1)(run_on_ray).options(  # a fresh process per run
            num_cpus=self.cpus,
            num_gpus=self.gpus,
            max_retries=self.max_retries,  # a dead worker or node; never an exception
            retry_exceptions=False,
            runtime_env={"env_vars": self._worker_env()},
        )
        cwd = os.getcwd()
        pending = {remote.remote(task, cwd, self.threads): task for task in tasks}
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
    import torch

    from benchmarks.runner.launchers.local import run_task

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
        "torch_threads": torch.get_num_threads(),  # as the run ended: what it was given
    }


def temp_folder() -> Path:
    """A new folder for a private cluster's files. Ray's socket paths add about 88 bytes to it,
    and a Unix socket's path stops at 107: a longer temporary root than 16 bytes (a TMPDIR deep
    in a home or a test's folder) would fail to start, so /tmp is taken instead. The folders
    there of clusters whose driver has gone are removed first."""
    root = tempfile.gettempdir()
    root = root if len(root) <= 16 else "/tmp"
    remove_stale(root)
    return Path(tempfile.mkdtemp(prefix="dialmat-ray-", dir=root))


def remove_stale(root: str | os.PathLike) -> None:
    """End what is left of each cluster under `root` whose driver has gone (its folder's lock
    is free) and remove its folder: the driver's watchdog does that, unless it was killed too.
    A folder without the lock, or one being locked (its lock file still empty), is not judged:
    a test's own cluster, or one starting."""
    for folder in Path(root).glob("dialmat-ray-*"):
        lock = folder / LOCK_FILE
        try:
            if not lock.stat().st_size:
                continue
            with folder_lock(folder):
                subprocess.run(  # stdin at EOF: it ends the cluster at once
                    [sys.executable, "-I", "-c", WATCHDOG, str(folder)],
                    stdin=subprocess.DEVNULL,
                    timeout=60,  # a hang guard: its loop gives up after about 10 s
                )
        except (FolderLockedError, OSError, subprocess.TimeoutExpired):
            continue  # its driver lives; or gone already, or not ours to remove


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


def split_address(address: str) -> tuple[str, int]:
    """The host and port of a cluster's `address`, HOST:PORT (an IPv6 host in brackets).

    >>> split_address("127.0.0.1:6379")
    ('127.0.0.1', 6379)
    """
    host, _, port = address.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not host or "/" in host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LauncherError(
            f"--address {address!r} is not a cluster's address: give 'auto' (the cluster "
            "`ray start` started on this machine) or the HOST:PORT of a running cluster's head "
            "(e.g. 127.0.0.1:6379), or no --address to start one for this command"
        )
    return host, int(port)


def _answers(address: str) -> None:
    """Something listens at `address`, as given; else one line, at once."""
    try:
        socket.create_connection(split_address(address), timeout=CONNECT_S).close()
    except OSError as exc:
        raise LauncherError(
            f"--address {address}: nothing answers there ({exc.strerror or exc}); give the "
            "HOST:PORT of a running cluster's head (`ray start --head` prints it), 'auto' for "
            "the one started on this machine, or no --address to start one for this command"
        ) from None


def _callers_ray() -> bool:
    """Whether this process is connected to a cluster already (the caller's, used as it is)."""
    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized()


def _loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name
        return False


def _import_after_env(imported, what: str) -> None:
    """Refuse when ray was imported, with what it read then, before the launcher could `what`."""
    if imported and imported._private.ray_constants.ENABLE_RAY_CLUSTER:
        raise LauncherError(
            f"ray was imported before the launcher could {what}: set {LOCAL_ONLY}=0 before "
            "importing ray, or start a cluster and pass its address"
        )


def _stop_watchdog(watchdog: subprocess.Popen) -> None:
    watchdog.stdin.close()  # its EOF: it ends what is left, then itself
    with contextlib.suppress(subprocess.TimeoutExpired):
        watchdog.wait(timeout=30)


def _has(node: Mapping[str, Any], resource: str, amount: float) -> bool:
    return amount == 0 or node["Resources"].get(resource, 0) >= amount


def _cancel(ray, pending: Mapping[Any, RunTask]) -> None:
    """Stop the runs not finished: their workers are killed, their folders resume next time."""
    for ref in pending:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
