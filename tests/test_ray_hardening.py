"""The Ray launcher's edges, each as a user meets them, `dialmat ablate --launcher ray` in a
process of its own: a driver killed with SIGKILL takes its cluster, its sockets and its token
folder with it (and a folder its watchdog could not remove goes with the next run); an address
nothing answers at, or one that is not an address, is one line at once; and a run gets no more
CPUs, or torch threads, than it can have. Every cluster and every address is on 127.0.0.1.
"""

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest
from clirun import HANG_S, closed_port, command, dialmat, refused, wait_for
from test_ray import SocketWatch, _ray_worker, tiny_argv, user_env
from tiny_ablation import RUNS, outcomes

from benchmarks.runner import ablate
from benchmarks.runner.launchers.ray import WATCHDOG, private_env

# What a killed cluster may take to go: far above the second the watchdog needs, even on a busy
# machine, and below the 60-90 s that Ray's own agents took to notice their raylet had gone.
GONE_S = 30
# A hang guard for a refusal that should come at once: Ray, left to itself, retried a dead
# address for 300 s and more.
REFUSED_S = 120


def _wait_for_a_run(out: Path, driver: subprocess.Popen) -> psutil.Process:
    """The Ray worker in one of the ablation's runs (it holds the run folder's lock), once
    there is one; failing at once if the driver ends first."""
    return wait_for(lambda: _a_run_worker(out), f"a Ray worker in a run of {out}", driver, poll=0.2)


def _a_run_worker(out: Path) -> psutil.Process | None:
    """The Ray worker that holds the lock of one of the ablation's runs, if any does now."""
    for key in RUNS:
        lock = ablate.run_dir(out, *key) / ".dialmat.lock"
        with contextlib.suppress(OSError, ValueError, KeyError, psutil.NoSuchProcess):
            pid = json.loads(lock.read_text())["pid"]
            if _ray_worker(pid):
                return psutil.Process(pid)
    return None


def _alive(proc: psutil.Process) -> bool:
    try:  # is_running also tells a reused pid from the process that had it
        return proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _marked(folder: str) -> list[psutil.Process]:
    """Every live process of the cluster whose temporary folder is `folder`: started with its
    RAY_TMPDIR, or with a file open in it (the raylet's agents, whose environment as /proc
    shows it their process titles overwrite)."""
    found, inside = [], os.path.join(folder, "")
    for proc in psutil.process_iter():
        with contextlib.suppress(psutil.Error):
            ours = proc.environ().get("RAY_TMPDIR") == folder
            ours = ours or any(f.path.startswith(inside) for f in proc.open_files())
            if ours and _alive(proc):
                found.append(proc)
    return found


def _listening(procs: list[psutil.Process]) -> set[int]:
    ports = set()
    for proc in procs:
        with contextlib.suppress(psutil.Error):
            ports |= {c.laddr.port for c in proc.net_connections("inet") if c.status == "LISTEN"}
    return ports


def _start(out: Path, data, environ: dict, stderr) -> tuple[subprocess.Popen, str]:
    """The tiny ablation under a cluster of its own, until a run is under way; the driver and
    its cluster's temporary folder (as its workers were told it)."""
    argv = [*tiny_argv(out, data), "--launcher", "ray", "--jobs", "2"]
    driver = subprocess.Popen(command(*argv), env=environ, stderr=stderr)
    worker = _wait_for_a_run(out, driver)
    return driver, worker.environ()["RAY_TMPDIR"]


@pytest.mark.slow
def test_a_killed_driver_takes_its_cluster_sockets_and_folder_with_it(
    tiny_dataset, tiny_ablation_results, tmp_path, env
):
    """SIGKILL of the driver while runs are under way: within GONE_S no process of its
    cluster lives (those seen under it before the kill, and any other started in it), none of
    their ports listens, and its temporary folder, token included, is gone. The rerun resumes
    and gives the uninterrupted results."""
    out, environ = tmp_path / "results", user_env(env, tmp_path / "user")
    with open(tmp_path / "stderr", "w") as stderr:
        driver, folder = _start(out, tiny_dataset, environ, stderr)
        cluster = psutil.Process(driver.pid).children(recursive=True)
        ports = _listening(cluster)
        assert Path(folder, "auth_token").exists() and ports, (folder, ports)
        driver.kill()
        driver.wait()
    deadline = time.monotonic() + GONE_S
    while time.monotonic() < deadline:
        left = [p for p in cluster if _alive(p)] + _marked(folder)
        still = {c.laddr.port for c in psutil.net_connections("inet") if c.status == "LISTEN"}
        if not left and not ports & still and not Path(folder).exists():
            break
        time.sleep(0.5)
    names = sorted({p.name() for p in left if _alive(p)})
    assert not left, f"alive {GONE_S} s after the driver's kill: {names}"
    assert not ports & still, f"still listening: {sorted(ports & still)}"
    assert not Path(folder).exists(), f"{folder} is still there"
    rerun = dialmat(*tiny_argv(out, tiny_dataset), "--launcher", "ray", env=environ, check=True)
    assert rerun.returncode == 0
    results = json.loads((out / "results.json").read_text())
    assert outcomes(results) == outcomes(tiny_ablation_results)


@pytest.mark.slow
def test_a_folder_left_by_a_driver_killed_with_its_watchdog_goes_with_the_next_run(
    tiny_dataset, tiny_ablation_results, tmp_path, env
):
    """The driver and the watchdog that would have cleaned up after it, both killed (as
    `kill -9` of every process of the command would): the next run of the launcher finds the
    folder's owner dead, and before it removes the folder it has ended every process of that
    cluster (Ray's agents would have lived on for a minute); the rerun gives the
    uninterrupted results."""
    out, environ = tmp_path / "results", user_env(env, tmp_path / "user")
    argv = [*tiny_argv(out, tiny_dataset), "--launcher", "ray"]
    with open(tmp_path / "stderr", "w") as stderr:
        driver, folder = _start(out, tiny_dataset, environ, stderr)
        cluster = psutil.Process(driver.pid).children(recursive=True)
        # the launcher's watchdog: the one child of the driver outside its cluster
        outside = []
        for child in psutil.Process(driver.pid).children():
            with contextlib.suppress(psutil.Error):
                if child.environ().get("RAY_TMPDIR") != folder:
                    outside.append(child)
        assert len(outside) == 1, outside
        outside[0].send_signal(signal.SIGKILL)
        driver.kill()
        driver.wait()
        assert Path(folder, "auth_token").exists()  # nobody left to remove it
        rerun = subprocess.Popen(command(*argv), env=environ, stderr=stderr)
        what = f"{folder} removed by the next run"
        wait_for(lambda: not Path(folder).exists(), what, rerun, poll=0.2)
        left = [p for p in cluster if _alive(p)] + _marked(folder)
        assert not left, f"alive once its folder had gone: {sorted({p.name() for p in left})}"
        assert rerun.wait(timeout=HANG_S) == 0, (tmp_path / "stderr").read_text()
    results = json.loads((out / "results.json").read_text())
    assert outcomes(results) == outcomes(tiny_ablation_results)


def _watched(argv: list, environ: dict, timeout: float):
    """`dialmat ARGV` run to its end, its CompletedProcess, and the `SocketWatch` of every
    socket it and its children had."""
    argv = command(*argv)
    proc = subprocess.Popen(argv, env=environ, stderr=subprocess.PIPE, text=True)
    try:
        with SocketWatch(proc.pid) as watch:
            _, stderr = proc.communicate(timeout=timeout)
    finally:
        proc.kill()
        proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, "", stderr), watch


@pytest.mark.slow
@pytest.mark.parametrize("auth", ["token", "disabled"])
def test_an_address_nothing_answers_at_is_one_line_at_once_and_stays_on_loopback(
    auth, tiny_dataset, tmp_path, env
):
    """`--address 127.0.0.1:PORT` where nothing listens: one line naming the address, long
    before Ray's own retries would end (a traceback with token authentication, a hang of
    300 s without), and no socket of the command off 127.0.0.1 (Ray turns 127.0.0.1 into
    this machine's interface address and retries there)."""
    out, address = tmp_path / "results", f"127.0.0.1:{closed_port()}"
    environ = user_env(env, tmp_path / "user")
    if auth == "disabled":
        environ["RAY_AUTH_MODE"] = "disabled"
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    proc, watch = _watched([*argv, "--address", address], environ, REFUSED_S)
    refused(proc, "ablate", f"--address {address}: nothing answers there", "'auto'")
    watch.check(sockets=False)  # the refusal may come before any socket is sampled
    assert not out.exists()


@pytest.fixture
def loopback_head(env):
    """A cluster of one node of 2 CPUs, `ray start --head` as `private_env` has it (on
    127.0.0.1 alone): its address and its token. Ended by the launcher's own watchdog code,
    which kills every process started in its folder (the agents outlive `ray start`)."""
    folder = tempfile.mkdtemp(prefix="dialmat-ray-test-")  # short: socket paths
    port = closed_port()
    argv = [Path(sys.executable).with_name("ray"), "start", "--head", "--port", port]
    argv += ["--num-cpus", "2", "--include-dashboard", "false", "--block"]
    argv += ["--temp-dir", Path(folder, "ray"), "--disable-usage-stats"]
    head = subprocess.Popen(
        list(map(str, argv)),
        env={**env, **private_env(folder)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for(lambda: _accepts(port), f"the head listening on 127.0.0.1:{port}", head, poll=0.5)
        yield {"address": f"127.0.0.1:{port}", "token": str(Path(folder, "auth_token"))}
    finally:
        head.kill()
        head.wait()
        subprocess.run([sys.executable, "-I", "-c", WATCHDOG, folder], stdin=subprocess.DEVNULL)


def _accepts(port: int) -> bool:
    """Something accepts a connection on 127.0.0.1:`port`."""
    try:
        with socket.create_connection(("127.0.0.1", port)):
            return True
    except OSError:
        return False


@pytest.mark.slow
def test_a_loopback_address_is_used_as_given_and_a_run_gets_the_threads_it_asked_for(
    loopback_head, tiny_dataset, tmp_path, env
):
    """`--address 127.0.0.1:PORT` of a running cluster that listens there alone, from a user's
    environment: the driver goes to 127.0.0.1 (not to this machine's interface address, where
    nothing of the cluster listens) and stays on loopback; the run of 2 CPUs ran with 2 torch
    threads, where the tests' own environment says one (OMP_NUM_THREADS=1)."""
    out = tmp_path / "results"
    environ = {**user_env(env, tmp_path / "user"), "RAY_AUTH_TOKEN_PATH": loopback_head["token"]}
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    argv += ["--address", loopback_head["address"], "--cpus-per-run", "2"]
    proc, watch = _watched(argv, environ, HANG_S)
    assert proc.returncode == 0, proc.stderr
    watch.check()
    info = json.loads((ablate.run_dir(out, "baseline", 0) / "ray.json").read_text())
    assert info["node"] == "127.0.0.1" and info["torch_threads"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("address", ["", "nowhere", "127.0.0.1:http", "127.0.0.1:70000"])
def test_an_address_that_is_not_one_is_refused_before_any_work(
    address, tiny_dataset, tmp_path, env
):
    out = tmp_path / "results"
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    proc = dialmat(*argv, "--address", address, env=env, timeout=REFUSED_S)
    refused(proc, "ablate", f"--address {address!r}", "HOST:PORT", "'auto'")
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "flag, value",
    [
        ("--cpus-per-run", "nan"),
        ("--cpus-per-run", "inf"),
        ("--cpus-per-run", "0"),
        ("--cpus-per-run", "-1"),
        ("--gpus-per-run", "nan"),
        ("--gpus-per-run", "inf"),
        ("--gpus-per-run", "-0.5"),
    ],
)
def test_a_number_of_cpus_or_gpus_that_is_none_is_refused_before_any_work(
    flag, value, tiny_dataset, tmp_path, env
):
    out = tmp_path / "results"
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    proc = dialmat(*argv, flag, value, env=env, timeout=REFUSED_S)
    least = "> 0" if flag == "--cpus-per-run" else ">= 0"
    refused(proc, "ablate", f"{flag} must be a finite number {least}, got {value}")
    assert not out.exists()


@pytest.mark.slow
def test_more_cpus_per_run_than_the_machine_has_are_refused_before_any_work(
    tiny_dataset, tmp_path, env
):
    """A cluster of its own has this machine's cores: a run of more would get them all and as
    many torch threads as it asked for, on fewer cores."""
    out, cores = tmp_path / "results", os.cpu_count()
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    before = set(Path("/tmp").glob("dialmat-ray-*"))
    proc = dialmat(*argv, "--cpus-per-run", cores + 1, env=env, timeout=HANG_S)
    refused(
        proc,
        "ablate",
        f"--cpus-per-run {cores + 1} is more than this machine's {cores} CPUs",
        f"at most {cores}",
        "--address",
    )
    assert not out.exists()
    assert set(Path("/tmp").glob("dialmat-ray-*")) <= before  # no cluster was started


@pytest.mark.slow
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="a run of 2 CPUs needs 2 cores")
@pytest.mark.parametrize("cpus", [2.0, 1.5])
def test_a_runs_torch_threads_are_the_whole_cpus_it_was_given(cpus, tiny_dataset, tmp_path, env):
    """On a cluster of its own: what torch in the run's Ray worker reported, as the run
    recorded it in `ray.json`, is the CPUs the run asked for, whole ones (1.5 CPUs: one
    thread), never more. The tests' own environment says one thread (OMP_NUM_THREADS=1)."""
    out = tmp_path / "results"
    argv = [*tiny_argv(out, tiny_dataset, "baseline", "0"), "--launcher", "ray"]
    dialmat(*argv, "--cpus-per-run", cpus, env=env, check=True)
    info = json.loads((ablate.run_dir(out, "baseline", 0) / "ray.json").read_text())
    assert info["torch_threads"] == math.floor(cpus)
