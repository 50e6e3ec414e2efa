"""`dialmat ablate --launcher ray`, on real Ray clusters of this machine: the same results as the
local launcher run for run, retries of killed workers, a killed driver's rerun, two nodes,
pretend GPUs, and every socket on 127.0.0.1.

One cluster serves the module (two nodes, the second with two pretend GPUs), started under
`benchmarks.runner.launchers.ray.private_env` before ray is first imported; the test of a
cluster the command starts for itself runs `dialmat` in a process of its own, as a user does.
"""

import ipaddress
import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import pytest
from clirun import HANG_S, command, kill_a_run, wait_for
from test_tracking import check_mlflow, check_tensorboard
from tiny_ablation import RUNS, outcomes, tiny_config

from benchmarks.cli import main
from benchmarks.infra.tracking import Tracking
from benchmarks.runner import ablate
from benchmarks.runner.launchers.ray import PROXIES, LauncherError, RayLauncher, private_env


def _loopback(ip: str) -> bool:
    ip = ip.removeprefix("::ffff:")
    return ip in ("", "*") or ipaddress.ip_address(ip).is_loopback


class SocketWatch:
    """Every inet socket of `root`'s descendants (and `root`), sampled every 0.2 s while the
    block runs; and the sockets that no process owns (closing, TIME-WAIT) that appeared with
    a remote address, which is how a short request shows after its process is gone."""

    def __init__(self, root: int):
        import psutil

        self.psutil, self.root, self.seen, self.stray = psutil, root, set(), set()
        self.before = {c.raddr for c in psutil.net_connections("inet") if c.raddr}
        self.listening = {c.laddr.port for c in psutil.net_connections("inet") if not c.raddr}
        self._stop = threading.Event()

    def _sample(self) -> None:
        psutil = self.psutil
        while not self._stop.wait(0.2):
            try:
                root = psutil.Process(self.root)
                procs = [root, *root.children(recursive=True)]
            except psutil.NoSuchProcess:
                continue
            for proc in procs:
                try:
                    for c in proc.net_connections("inet"):
                        self.seen.add((proc.pid, c.laddr.ip, c.raddr.ip if c.raddr else ""))
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
            for c in psutil.net_connections("inet"):  # no owner: the request has ended
                if c.pid is None and c.raddr and c.raddr not in self.before:
                    if c.laddr.port not in self.listening:  # ours went out, none came in
                        self.stray.add((c.laddr.ip, c.raddr.ip, c.raddr.port))

    def __enter__(self):
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.thread.join()

    def check(self, sockets: bool = True) -> None:
        """No socket off 127.0.0.1 and no request elsewhere; with `sockets`, some were seen."""
        assert self.seen or not sockets, "no socket of the cluster was seen"
        wide = sorted(s for s in self.seen if not (_loopback(s[1]) and _loopback(s[2])))
        assert not wide, f"sockets not on 127.0.0.1 (pid, local, remote): {wide}"
        outside = sorted(s for s in self.stray if not _loopback(s[1]))
        assert not outside, f"requests to other addresses (local, remote, port): {outside}"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Two nodes on this machine: a head of 1 CPU and a node of 1 CPU and 2 pretend GPUs."""
    folder = Path(tempfile.mkdtemp(prefix="dialmat-ray-test-"))  # short: socket paths
    saved = dict(os.environ)
    os.environ.update(private_env(folder))
    import ray
    from ray.cluster_utils import Cluster

    assert not ray._private.ray_constants.ENABLE_RAY_CLUSTER, "ray was imported too early"
    nodes = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 1, "include_dashboard": False, "temp_dir": str(folder / "ray")},
    )
    gpus = nodes.add_node(num_cpus=1, num_gpus=2)
    ray.init(address=nodes.address, configure_logging=False, log_to_driver=False)
    watch = SocketWatch(os.getpid())
    with watch:
        yield {"ray": ray, "address": nodes.address, "gpu_node": gpus.node_id, "watch": watch}
    ray.shutdown()
    nodes.shutdown()
    os.environ.clear()
    os.environ.update(saved)
    watch.check()  # every socket of the module's ablations was on 127.0.0.1


def tiny_argv(out: Path, data, variants: str = "baseline,dialmat", seeds: str = "0,1") -> list:
    """`dialmat ablate` of the launcher tests' tiny ablation (`tiny_ablation.tiny_config`) into
    `out`, without progress; `variants` and `seeds` for fewer runs."""
    argv = ["ablate", "--preset", "tiny", "--out", str(out), "--set", f"data={data}"]
    argv += ["--set", "train.epochs=1", "--set", "questioner.rl_episodes=4"]
    return [*argv, "--variants", variants, "--seeds", seeds, "--no-progress"]


def user_env(env: dict, home: Path) -> dict:
    """A user's environment: `env` without the module cluster's settings (RAY_*, the proxies
    pointed at a closed port), with a HOME of its own."""
    environ = {k: v for k, v in env.items() if not k.startswith("RAY_") and k not in PROXIES}
    return {**environ, "HOME": str(home)}


def _ray_worker(pid: int) -> bool:
    """A live Ray worker (its process title is `ray::<task>`)."""
    import psutil

    try:
        return psutil.Process(pid).cmdline()[0].startswith("ray::")
    except (psutil.NoSuchProcess, psutil.AccessDenied, IndexError):
        return False


def _ray_json(out: Path) -> dict:
    return {key: json.loads((ablate.run_dir(out, *key) / "ray.json").read_text()) for key in RUNS}


def test_without_ray_the_launcher_names_the_extra(tiny_dataset, tmp_path, env, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` does where it is missing
    out = tmp_path / "results"
    argv = ["ablate", "--preset", "tiny", "--out", str(out), "--set", f"data={tiny_dataset}"]
    message = (
        "dialmat ablate: --launcher ray needs Ray, which is not installed: pip install "
        "'dialmat[ray]'"
    )
    with pytest.raises(SystemExit) as exit:
        main([*argv, "--launcher", "ray", "--no-progress"])
    assert str(exit.value) == message
    assert not out.exists()


def test_a_ray_flag_without_the_ray_launcher_is_refused(tmp_path):
    argv = ["ablate", "--preset", "tiny", "--out", str(tmp_path / "r"), "--address", "auto"]
    with pytest.raises(SystemExit) as exit:
        main([*argv, "--gpus-per-run", "1"])
    assert str(exit.value) == (
        "dialmat ablate: --address, --gpus-per-run: the Ray launcher's; add --launcher ray"
    )
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_runs_spread_over_two_nodes_and_equal_the_local_launchers(
    cluster, tiny_dataset, tiny_ablation_results, tmp_path, env
):
    out = tmp_path / "results"
    launcher = RayLauncher(cluster["address"])
    results = ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    assert outcomes(results) == outcomes(tiny_ablation_results)
    where = _ray_json(out)
    assert len({info["node_id"] for info in where.values()}) == 2, where  # 1 CPU each: both
    assert all(info["node"] == "127.0.0.1" for info in where.values())


@pytest.mark.slow
def test_each_gpu_run_gets_a_pretend_gpu_of_its_own(
    cluster, tiny_dataset, tiny_ablation_results, tmp_path, env
):
    out = tmp_path / "results"
    launcher = RayLauncher(cluster["address"], cpus_per_run=0.5, gpus_per_run=1)
    results = ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    assert outcomes(results) == outcomes(tiny_ablation_results)  # on CPU: the GPUs are pretend
    where = _ray_json(out)
    assert all(info["node_id"] == cluster["gpu_node"] for info in where.values())
    for info in where.values():  # Ray's id, and the variable torch would read
        assert len(info["gpu_ids"]) == 1 and info["cuda_visible_devices"] == info["gpu_ids"][0]
    assert {info["gpu_ids"][0] for info in where.values()} == {"0", "1"}  # two at a time


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mlflow", "tensorboard"])
def test_every_worker_logs_its_run_and_tracking_changes_no_result(
    kind, cluster, tiny_dataset, tiny_ablation_results, tmp_path, env
):
    """--track under Ray: each run, on either node, logged to the one MLflow store (SQLite
    under the ablation's folder, which the nodes share here) or to its folder's event files,
    read back with the library's own reader; the results are the local launcher's. The
    module's socket watch covers these runs too: MLflow opened no socket off 127.0.0.1."""
    out = tmp_path / "results"
    config = tiny_config(tiny_dataset)
    launcher = RayLauncher(cluster["address"])
    track = Tracking(kind)
    results = ablate.ablate(config, out, progress=False, launcher=launcher, track=track)
    assert outcomes(results) == outcomes(tiny_ablation_results)
    assert len({info["node_id"] for info in _ray_json(out).values()}) == 2  # both nodes logged
    if kind == "mlflow":
        check_mlflow(out, results, config.runs())
    else:
        check_tensorboard(out, results)


@pytest.mark.slow
def test_perf_launchers_times_one_ablation_under_each_and_finds_the_same_results(env):
    """`dialmat perf launchers --quick`, in a process of its own (its own private cluster):
    both launchers ran the same runs, measured the same, and the figures add up: a run phase
    holds its runs' own seconds, `jobs` at a time, plus the overhead per run."""
    argv = command("perf", "launchers", "--quick", "--json", "-")
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout)["launchers"]
    assert [row["launcher"] for row in found["rows"]] == ["local", "ray"]
    assert found["same_results"] is True
    for row in found["rows"]:
        assert row["runs"] == 2 and row["own_per_run_s"] > 0
        slots = row["runs"] * (row["own_per_run_s"] + row["overhead_per_run_s"])
        assert slots == pytest.approx(row["run_phase_s"] * found["jobs"])
    local, ray = found["rows"]
    assert found["ray_over_local"] == pytest.approx(ray["run_phase_s"] / local["run_phase_s"])
    added = (ray["run_phase_s"] - local["run_phase_s"]) * found["jobs"] / ray["runs"]
    assert found["added_per_run_s"] == pytest.approx(added)
    # Nothing is asserted of start_s: each launcher's is one wall time of its `check` (Ray's
    # starts a cluster, the local one's checks the device), with no other figure to hold it to.


@pytest.mark.slow
def test_a_run_no_node_can_hold_is_refused_before_any_work(cluster, tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    launcher = RayLauncher(cluster["address"], gpus_per_run=3)
    with pytest.raises(
        LauncherError, match=r"no node of the cluster at .* has the 1 CPUs and 3 GPUs"
    ):
        ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    assert not out.exists()


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_the_results_are_the_same(
    cluster, tiny_dataset, tiny_ablation_results, tmp_path, env
):
    """SIGKILL, by pid, of the worker that holds a run's folder lock: Ray runs it again in a
    new worker, which resumes the folder; the table is the uninterrupted one."""
    out = tmp_path / "results"
    killed: dict = {}

    def skip(key, pid) -> bool:  # a finished run, or not a Ray worker
        return (ablate.run_dir(out, *key) / "ray.json").exists() or not _ray_worker(pid)

    stop = threading.Event()  # the ablation ended: the killer gives up at once, not at HANG_S
    killer = threading.Thread(
        target=kill_a_run, args=(out, RUNS, skip, killed, 0.2), kwargs={"stop": stop}
    )
    killer.start()
    launcher = RayLauncher(cluster["address"], max_retries=2)
    try:
        results = ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    finally:
        stop.set()
        killer.join()
    assert killed, "no worker was seen in a run"
    ((key, pid),) = killed.items()
    assert _ray_json(out)[key]["pid"] != pid  # finished by another worker
    assert outcomes(results) == outcomes(tiny_ablation_results)


@pytest.mark.slow
def test_a_run_whose_code_raises_is_named_not_retried_and_the_others_finish(
    cluster, tiny_dataset, tmp_path, env
):
    """A run folder that holds another run: its worker refuses it (a ValueError in the run's
    code). With --keep-going the other three finish; the failure names the arm and seed."""
    out = tmp_path / "results"
    theirs = ablate.run_dir(out, "baseline", 0)
    theirs.mkdir(parents=True)
    (theirs / "run.json").write_text(json.dumps({"format": 0, "config": {}}) + "\n")
    launcher = RayLauncher(cluster["address"], keep_going=True)
    with pytest.raises(ablate.RunFailedError, match=r"^run baseline seed 0 failed \(") as caught:
        ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    assert "lost its worker" not in str(caught.value)  # raised in code: not a retry case
    done = [key for key in RUNS if (ablate.run_dir(out, *key) / "ray.json").exists()]
    assert done == RUNS[1:]


@pytest.mark.slow
def test_a_killed_driver_rerun_skips_the_finished_runs(
    cluster, tiny_dataset, tiny_ablation_results, tmp_path, env
):
    out = tmp_path / "results"
    argv = [*tiny_argv(out, tiny_dataset), "--launcher", "ray", "--address", cluster["address"]]
    first = subprocess.Popen(command(*argv), env=dict(os.environ), stderr=subprocess.PIPE)
    wait_for(lambda: _finished(out), f"a finished run in {out}", first, poll=0.2)
    first.kill()  # SIGKILL: the driver's tasks die with its job
    first.wait()
    before = {key: _ray_json_of(out, key) for key in _finished(out)}
    rerun = subprocess.run(
        command(*argv), env=dict(os.environ), capture_output=True, text=True, timeout=HANG_S
    )
    assert rerun.returncode == 0, rerun.stderr
    assert {key: _ray_json_of(out, key) for key in before} == before  # not run again
    results = json.loads((out / "results.json").read_text())
    assert outcomes(results) == outcomes(tiny_ablation_results)


def _finished(out: Path) -> list:
    return [key for key in RUNS if (ablate.run_dir(out, *key) / "ray.json").exists()]


def _ray_json_of(out: Path, key) -> str:
    return (ablate.run_dir(out, *key) / "ray.json").read_text()


@pytest.mark.slow
def test_a_cluster_of_its_own_stays_on_127_0_0_1_and_gives_the_local_results(
    tiny_dataset, tiny_ablation_results, tmp_path, env
):
    """`--launcher ray` without --address, in a process of its own, as a user runs it: every
    socket of it and its cluster on 127.0.0.1, no request to another address, nothing under
    ~/.ray or /tmp/ray, and the local launcher's results run for run."""
    out, home = tmp_path / "results", tmp_path / "user"
    argv = [*tiny_argv(out, tiny_dataset), "--launcher", "ray", "--jobs", "2"]
    # a TMPDIR too deep for Ray's socket paths: the launcher takes /tmp instead
    environ = {**user_env(env, home), "TMPDIR": str(tmp_path)}
    shared = Path("/tmp/ray").exists()
    before = set(Path("/tmp").glob("dialmat-ray-*"))
    proc = subprocess.Popen(command(*argv), env=environ, stderr=subprocess.PIPE, text=True)
    with SocketWatch(proc.pid) as watch:
        _, stderr = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0, stderr
    watch.check()
    assert not (home / ".ray").exists()  # no token in the user's home
    assert Path("/tmp/ray").exists() == shared  # no session folder in Ray's default place
    assert not set(Path("/tmp").glob("dialmat-ray-*")) - before  # its own went with it
    results = json.loads((out / "results.json").read_text())
    assert outcomes(results) == outcomes(tiny_ablation_results)
