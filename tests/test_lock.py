"""One writer per output folder: a second is refused naming the holder; a dead holder's lock is
taken over. With real processes: the CLI's, and one holding the lock and then SIGKILLed."""

import json
import os
import signal
import subprocess
import sys

import pytest
from clirun import HANG_S, command, dialmat, wait_for

from benchmarks.infra.lock import LOCK_FILE, FolderLockedError, folder_lock

SMALL = ["--set", "train.epochs=1", "--set", "questioner.rl_episodes=4"]
HOLD = """
import sys, time
from benchmarks.infra.lock import folder_lock
with folder_lock(sys.argv[1], "dialmat holder --out x"):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.fixture
def holder(tmp_path):
    """A live process holding the lock of tmp_path/held, SIGKILLed at the end."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path / "held")], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline() == "held\n"
    yield proc
    proc.kill()
    proc.wait()


def test_a_second_holder_is_refused_and_the_lock_is_free_after(tmp_path):
    with folder_lock(tmp_path, "dialmat first --out x"):
        with pytest.raises(FolderLockedError) as caught:
            with folder_lock(tmp_path):
                pass
    message = str(caught.value)
    assert f"pid {os.getpid()}: dialmat first --out x" in message and str(tmp_path) in message
    with folder_lock(tmp_path, "dialmat again"):  # released when the block ended
        info = json.loads((tmp_path / LOCK_FILE).read_text())
    assert info["pid"] == os.getpid() and info["command"] == "dialmat again"


def test_the_lock_of_a_killed_process_is_taken_over(tmp_path, holder):
    with pytest.raises(FolderLockedError, match=f"pid {holder.pid}: dialmat holder"):
        with folder_lock(tmp_path / "held"):
            pass
    holder.send_signal(signal.SIGKILL)  # no cleanup runs: the lock file stays behind
    holder.wait()
    assert json.loads((tmp_path / "held" / LOCK_FILE).read_text())["pid"] == holder.pid
    with folder_lock(tmp_path / "held", "dialmat next"):
        pass


@pytest.mark.parametrize(
    "command",
    [  # each a CLI start (3 s): train's alone in the fast tier
        pytest.param(
            ["ablate", "--preset", "tiny", "--variants", "baseline", "--seeds", "0"],
            marks=pytest.mark.slow,
        ),
        ["train", "--preset", "tiny", "--variant", "baseline"],
        pytest.param(["data", "--preset", "tiny"], marks=pytest.mark.slow),
    ],
    ids=lambda c: c[0],
)
def test_every_writer_is_refused_in_one_line_while_another_holds_its_folder(
    tmp_path, holder, env, tiny_dataset, command
):
    extra = [] if command[0] == "data" else ["--data", str(tiny_dataset), *SMALL]
    proc = dialmat(*command, *extra, "--out", str(tmp_path / "held"), env=env)
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"dialmat {command[0]}: {tmp_path / 'held'} is being written")
    assert f"pid {holder.pid}: dialmat holder --out x" in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
    assert sorted(p.name for p in (tmp_path / "held").iterdir()) == [LOCK_FILE]  # nothing written


@pytest.mark.slow
def test_a_restart_cannot_delete_the_runs_of_an_ablation_in_flight(tiny_dataset, tmp_path, env):
    """Two real `dialmat ablate` processes: the second, with --restart and another config, comes
    while the first has a finished run and others to do. It is refused; the first finishes its
    whole table. (Before the lock, it deleted the first's runs and the table lost rows.)"""
    out = tmp_path / "results"
    first = subprocess.Popen(
        command("ablate", "--preset", "tiny", "--out", out, "--data", tiny_dataset,
                "--variants", "baseline,dialmat", "--seeds", "0,1", "--jobs", "1",
                "--no-progress", *SMALL),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip

    def finished():  # the first's runs with their evaluation written
        return {p.parent.parent.name for p in out.glob("runs/*/eval/*.json")}

    wait_for(finished, f"a finished run in {out}", first)
    # Stopped, the first keeps its lock and its unfinished runs however long the second takes to
    # start (a busy machine once let the first finish all four runs before the second asked).
    first.send_signal(signal.SIGSTOP)
    try:
        assert first.poll() is None and len(finished()) < 4
        second = dialmat(
            "ablate", "--preset", "tiny", "--out", str(out), "--data", str(tiny_dataset),
            "--variants", "baseline", "--seeds", "0", "--restart", "--no-progress", *SMALL,
            env=env,
        )  # fmt: skip
    finally:
        first.send_signal(signal.SIGCONT)
    stdout, stderr = first.communicate(timeout=HANG_S)
    assert first.returncode == 0, stderr
    assert second.returncode == 1 and f"pid {first.pid}" in second.stderr, second.stderr
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert len(runs) == 4 and all("summary" in r for r in runs)
    assert json.loads((out / "ablate.json").read_text())["variants"] == ["baseline", "dialmat"]
