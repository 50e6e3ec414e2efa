"""Tracking that fails early and finishes (issue 36): a bad `--track-uri` is refused in one line
before any work, within a bounded time; an MLflow run ends FINISHED, FAILED or KILLED as its
command did, read back with `mlflow.search_runs`; a damaged history.json or tracking.json is
named with its fix. Every address here is 127.0.0.1: the servers these tests start listen there
alone, and the tests check it."""

import contextlib
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.request

import psutil
import pytest
from clirun import HANG_S, as_in_a_terminal, closed_port, command, dialmat, refused, wait_for

from benchmarks.infra.tracking import QUIET
from benchmarks.runner import ablate

# A hang guard for a refused URI, far above the probe's few seconds and a loaded machine's start
# of the command; never a judge of speed. Before the check, a closed port took 255 s to fail.
REFUSED_S = 120
SMALL = ["--set", "train.epochs=2", "--set", "questioner.rl_episodes=4", "--no-progress"]


def _train(data, out):
    return ["train", "--preset", "tiny", "--variant", "dialmat", "--data", data, "--out", out]


def _ablate(data, out):
    argv = ["ablate", "--preset", "tiny", "--variants", "dialmat", "--seeds", "0", "--jobs", "1"]
    return [*argv, "--data", data, "--out", out]


def _statuses(uri) -> dict[str, list[str]]:
    """The MLflow runs of experiment dialmat in `uri` by name: each one's status, oldest first."""
    os.environ.update(QUIET)
    import mlflow

    mlflow.set_tracking_uri(str(uri))
    runs = mlflow.search_runs(experiment_names=["dialmat"], output_format="list")
    found: dict[str, list[str]] = {}
    for run in sorted(runs, key=lambda r: r.info.start_time):
        found.setdefault(run.info.run_name, []).append(run.info.status)
    return found


def _store(out) -> str:
    return f"sqlite:///{out / 'mlflow.db'}"


@pytest.fixture
def silent_server():
    """A port of 127.0.0.1 that takes connections and never answers: a hung server."""
    with socket.create_server(("127.0.0.1", 0)) as server:  # the kernel accepts; we never read
        yield server.getsockname()[1]


@pytest.fixture
def other_server():
    """An HTTP server on 127.0.0.1 that is not MLflow's (it answers every GET with 501)."""
    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()


@pytest.fixture
def read_only_disk(tmp_path):
    """A real read-only filesystem (a tmpfs remounted ro: root's writes are refused too) holding
    an MLflow SQLite store, `mlflow.db`; skipped where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)]
    if subprocess.run(mount, capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:  # the store made in a process of its own, which lets go of the file (else busy)
        store = f"sqlite:///{disk / 'mlflow.db'}"
        make = f"import mlflow; mlflow.MlflowClient({store!r}).create_experiment('dialmat')"
        subprocess.run([sys.executable, "-c", make], env=dict(os.environ, **QUIET), check=True)
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=True)


def _bad_uri(case: str, tmp_path, request) -> tuple[str, list[str]]:
    """A --track-uri of kind `case` and the words its refusal must hold."""
    text = tmp_path / "notes.txt"
    text.write_text("not a store\n")
    if case == "nonsense":
        return "nonsense://foo", ["--track-uri nonsense://foo", "sqlite:///", "http(s)://"]
    if case == "file path":
        return str(text), [str(text), f"sqlite:///{text}"]
    if case == "folder path":
        return str(tmp_path), [str(tmp_path), f"sqlite:///{tmp_path}/mlflow.db"]
    if case == "closed port":
        uri = f"http://127.0.0.1:{closed_port()}"
        return uri, [uri, "no MLflow server answers", "cannot connect"]
    if case == "silent server":
        uri = f"http://127.0.0.1:{request.getfixturevalue('silent_server')}"
        return uri, [uri, "no MLflow server answers", "no answer within"]
    if case == "not mlflow":
        uri = f"http://127.0.0.1:{request.getfixturevalue('other_server')}"
        return uri, [uri, "not as an MLflow server", "HTTP 501"]
    if case == "not sqlite":
        return f"sqlite:///{text}", [str(text), "not a SQLite database"]
    disk = request.getfixturevalue("read_only_disk")
    if case == "read-only store":
        store = disk / "mlflow.db"
        return f"sqlite:///{store}", [str(store), "cannot be written", "readonly"]
    assert case == "read-only folder"
    return f"sqlite:///{disk / 'new' / 'mlflow.db'}", [str(disk), "cannot be written", "Read-only"]


BAD = [
    "nonsense",
    "file path",
    "folder path",
    "closed port",
    "silent server",
    "not mlflow",
    "not sqlite",
    "read-only store",
    "read-only folder",
]


@pytest.mark.slow
@pytest.mark.parametrize("case", BAD)
@pytest.mark.parametrize("name", ["train", "ablate"])
def test_a_bad_tracking_uri_is_refused_before_any_work(
    name, case, tiny_dataset, tmp_path, env, request
):
    """One line naming the URI and what would be valid, within a bounded time (a hang guard),
    and nothing written to --out: train used to write best.pt, last.pt and run.json first."""
    uri, words = _bad_uri(case, tmp_path, request)
    out = tmp_path / "out"
    argv = _train(tiny_dataset, out) if name == "train" else _ablate(tiny_dataset, out)
    proc = dialmat(
        *argv, *SMALL, "--track", "mlflow", "--track-uri", uri, env=env, timeout=REFUSED_S
    )
    refused(proc, name, *words)
    assert not out.exists()


@pytest.fixture
def mlflow_server(tmp_path):
    """A real `mlflow server` on 127.0.0.1 (a SQLite store of its own), once it answers; its
    URI. Every socket that it and its children listen on is on 127.0.0.1."""
    port = closed_port()
    uri = f"http://127.0.0.1:{port}"
    argv = [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port)]
    argv += ["--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}", "--workers", "1"]
    env = dict(os.environ, **QUIET)
    server = subprocess.Popen(argv, cwd=tmp_path, env=env, start_new_session=True)
    try:
        health = f"{uri}/health"  # it answers after a minute on a busy machine
        wait_for(lambda: _answers(health), f"an answer from {health}", server, poll=0.5)
        assert _listening(server) == {"127.0.0.1"}
        yield uri
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as response:
            return response.read() == b"OK"
    except OSError:
        return False


def _listening(server) -> set[str]:
    """The addresses that `server` and its children listen on."""
    root = psutil.Process(server.pid)
    found = set()
    for proc in [root, *root.children(recursive=True)]:
        try:
            found |= {c.laddr.ip for c in proc.net_connections("inet") if not c.raddr}
        except psutil.NoSuchProcess:
            continue
    return found


@pytest.mark.slow
def test_train_logs_to_a_real_mlflow_server_and_finishes_its_run(
    tiny_dataset, tmp_path, env, mlflow_server
):
    out = tmp_path / "run"
    argv = [*_train(tiny_dataset, out), *SMALL, "--track", "mlflow", "--track-uri", mlflow_server]
    dialmat(*argv, env=env, check=True)
    assert _statuses(mlflow_server) == {"dialmat-s0": ["FINISHED"]}


@pytest.mark.slow
def test_a_damaged_record_or_history_of_a_tracked_run_is_named_and_its_fix_works(
    tiny_dataset, tmp_path, env
):
    """tracking.json (the run's MLflow run id) emptied, and then history.json truncated: each
    named, with a fix that works. A run that ends is FINISHED; a command refused before it
    reopens its MLflow run leaves that run as it was."""
    out = tmp_path / "run"
    argv = [*_train(tiny_dataset, out), *SMALL, "--track", "mlflow"]
    dialmat(*argv, env=env, check=True)
    assert _statuses(_store(out)) == {"dialmat-s0": ["FINISHED"]}
    record = out / "tracking.json"
    record.write_text("")
    refused(dialmat(*argv, env=env), "train", str(record), "empty", "remove it")
    record.unlink()
    dialmat(*argv, env=env, check=True)  # a new MLflow run, given every epoch
    assert _statuses(_store(out)) == {"dialmat-s0": ["FINISHED", "FINISHED"]}
    history = out / "performer" / "history.json"
    history.write_text(history.read_text()[:40])
    refused(dialmat(*argv, env=env), "train", str(history), "not valid JSON", "--restart")
    assert _statuses(_store(out)) == {"dialmat-s0": ["FINISHED", "FINISHED"]}
    dialmat(*argv, "--restart", env=env, check=True)  # empties the folder, the store in it too
    assert json.loads(history.read_text())["history"]


def _logged(record) -> int:
    try:
        return json.loads(record.read_text())["logged_epochs"]
    except (OSError, ValueError, KeyError):
        return 0


def _once_logged(argv, env, record, then):
    """`dialmat ARGV` started, and `then(proc)` called once `record`, a run's tracking.json,
    shows an epoch logged; its exit code and stderr."""
    proc = subprocess.Popen(command(*argv), env=env, stderr=subprocess.PIPE, text=True,
                            preexec_fn=as_in_a_terminal)  # fmt: skip
    wait_for(lambda: _logged(record) >= 1, f"an epoch logged in {record}", proc)
    then(proc)
    _, err = proc.communicate(timeout=HANG_S)
    return proc.returncode, err


def _ctrl_c(proc) -> None:
    proc.send_signal(signal.SIGINT)  # to the command's own process alone, as `kill -INT` does


@pytest.fixture
def small_disk(tmp_path):
    """A real filesystem of 64 MiB (tmpfs) to fill; skipped where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(disk)]
    if subprocess.run(mount, capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=True)


def _fill(disk):
    """Fill `disk` to the last page, so that the next write there fails (ENOSPC)."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        for chunk in (2**20, 4096):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * chunk)
    finally:
        os.close(fd)


@pytest.mark.slow
def test_ctrl_c_of_train_leaves_its_mlflow_run_killed_and_a_rerun_finishes_it(
    tiny_dataset, tmp_path, env
):
    out = tmp_path / "run"
    argv = [*_train(tiny_dataset, out), "--set", "train.epochs=12", *SMALL[2:], "--track", "mlflow"]
    code, err = _once_logged(argv, env, out / "tracking.json", _ctrl_c)
    assert code == 130 and err.startswith("dialmat train: interrupted"), err
    assert _statuses(_store(out)) == {"dialmat-s0": ["KILLED"]}
    dialmat(*argv, env=env, check=True)
    assert _statuses(_store(out)) == {"dialmat-s0": ["FINISHED"]}  # the same MLflow run


@pytest.mark.slow
def test_a_train_run_that_fails_leaves_its_mlflow_run_failed(
    tiny_dataset, tmp_path, env, small_disk
):
    """The run's folder on a disk that fills once an epoch is logged (the store elsewhere): the
    run fails at its next write, in one line, and its MLflow run is FAILED."""
    out, store = small_disk / "run", f"sqlite:///{tmp_path / 'store.db'}"
    argv = [*_train(tiny_dataset, out), "--set", "train.epochs=12", *SMALL[2:]]
    argv += ["--track", "mlflow", "--track-uri", store]
    code, err = _once_logged(argv, env, out / "tracking.json", lambda proc: _fill(small_disk))
    assert code == 1 and "No space left on device" in err, err
    assert _statuses(store) == {"dialmat-s0": ["FAILED"]}


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    """A tiny run trained once, without tracking, in a DIALMAT_HOME of its own: its folder and
    that environment."""
    root = tmp_path_factory.mktemp("trained")
    env = dict(os.environ, DIALMAT_HOME=str(root / "home"))
    dialmat(*_train(tiny_dataset, root / "run"), *SMALL, env=env, check=True)
    return root / "run", env


DAMAGES = {  # how history.json is damaged: what is done to its bytes, and what the refusal says
    "truncated": (lambda data: data[: len(data) // 2], "not valid JSON"),
    "empty": (lambda data: b"", "empty"),
    "binary": (lambda data: b"\x80\xff\x00" + data, "binary"),
}


@pytest.mark.slow
@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_history_is_named_with_the_fix(trained, tiny_dataset, tmp_path, damage):
    folder, env = trained
    out = shutil.copytree(folder, tmp_path / "run")
    history = out / "performer" / "history.json"
    change, what = DAMAGES[damage]
    history.write_bytes(change(history.read_bytes()))
    proc = dialmat(*_train(tiny_dataset, out), *SMALL, env=env)
    refused(proc, "train", str(history), what, "--restart")


@pytest.mark.slow
def test_ctrl_c_of_ablate_leaves_the_run_in_flight_killed(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    argv = [
        *_ablate(tiny_dataset, out),
        "--set",
        "train.epochs=12",
        *SMALL[2:],
        "--track",
        "mlflow",
    ]
    record = ablate.run_dir(out, "dialmat", 0) / "tracking.json"
    code, err = _once_logged(argv, env, record, _ctrl_c)
    assert code == 130, err
    assert _statuses(_store(out)) == {"dialmat-s0": ["KILLED"]}


@pytest.mark.slow
def test_a_failed_run_of_ablate_is_failed(tiny_dataset, tmp_path, env, small_disk):
    """A run of an ablation whose folder's disk fills once an epoch is logged is FAILED."""
    out, store = small_disk / "results", f"sqlite:///{tmp_path / 'store.db'}"
    argv = [*_ablate(tiny_dataset, out), "--set", "train.epochs=12", *SMALL[2:]]
    argv += ["--track", "mlflow", "--track-uri", store]
    record = ablate.run_dir(out, "dialmat", 0) / "tracking.json"
    code, err = _once_logged(argv, env, record, lambda proc: _fill(small_disk))
    assert code == 1 and "run dialmat seed 0 failed" in err, err
    assert _statuses(store) == {"dialmat-s0": ["FAILED"]}
