"""`dialmat ARGS` in a subprocess, as a user runs it, and waiting on processes: what the tests
that start processes share."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

# A guard against a hang, far above the normal time of any command the tests run (the longest,
# `perf --quick`, takes about a minute): it never judges speed, and a busy machine stays under it.
HANG_S = 1800


def command(*args):
    """The argv of `dialmat ARGS` (`python -m benchmarks`, each argument str()'d): for Popen."""
    return [sys.executable, "-m", "benchmarks", *map(str, args)]


def dialmat(*args, env=None, check=False, timeout=HANG_S):
    """`dialmat ARGS` run to its end; its CompletedProcess, text mode. `check`: assert it exited
    0, showing its stderr if not."""
    proc = subprocess.run(command(*args), capture_output=True, text=True, timeout=timeout, env=env)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def refused(proc, command: str, *words: str) -> None:
    """Exit 1 with one line, `dialmat COMMAND: ...` holding `words`, and no traceback."""
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert proc.stderr.startswith(f"dialmat {command}: ") and proc.stderr.count("\n") == 1
    assert "Traceback" not in proc.stderr
    for word in words:
        assert word in proc.stderr, (word, proc.stderr)


def wait_for(condition, what: str, proc=None, timeout: float = HANG_S, poll: float = 0.05):
    """Poll `condition()` until it is true, and return what it gave. Fail, naming `what`, at
    once if `proc` (a Popen, the process that should bring it about) exits first, else only at
    `timeout`: a hang guard, never a judge of speed, so a healthy process is waited for however
    slow the machine.

    >>> wait_for(lambda: [3], "a list of one")
    [3]
    """
    deadline = time.monotonic() + timeout
    while not (found := condition()):
        if proc is not None and proc.poll() is not None:
            if found := condition():  # it came as the process ended
                return found
            raise AssertionError(f"{what}: never came; the process exited first ({_ended(proc)})")
        assert time.monotonic() < deadline, f"{what}: not there after {timeout:g} s (a hang)"
        time.sleep(poll)
    return found


def _ended(proc) -> str:
    """Its exit code, and the end of its stderr when the test kept it (a pipe)."""
    stderr = proc.communicate()[1] if proc.stderr is not None else None
    if isinstance(stderr, bytes):
        stderr = stderr.decode(errors="replace")
    return f"rc {proc.returncode}" + (f"; stderr:\n{stderr[-2000:]}" if stderr else "")


def join_ranks(procs, timeout=HANG_S):
    """Wait for started multiprocessing ranks until all have exited or one has failed; then end
    the rest (a rank left in a collective would wait for its dead peer) and return the exit
    codes. However slow the machine, a healthy run is waited for; only a hang hits `timeout`."""
    start = time.monotonic()
    while any(p.is_alive() for p in procs) and time.monotonic() - start < timeout:
        if any(p.exitcode not in (None, 0) for p in procs):
            break
        time.sleep(0.05)
    for p in procs:
        if p.is_alive():
            p.kill()
        p.join()
    return [p.exitcode for p in procs]


def kill_a_run(out, keys, skip, killed: dict, poll: float = 0.05, stop=None) -> None:
    """SIGKILL, by pid, the process in a run of the ablation in `out`: the first of the runs
    `keys` (variant, seed) whose folder lock names a pid for which `skip(key, pid)` is false
    (a finished run's lock file still names the process it had). Records it in `killed`, as
    {key: pid}; for a thread beside the ablation, which gives up at once when `stop` (a
    threading.Event) is set, as the ablation ends without it, else after HANG_S."""
    from benchmarks.runner.ablate import run_dir

    deadline = time.monotonic() + HANG_S
    while not killed and not (stop and stop.is_set()) and time.monotonic() < deadline:
        for key in keys:  # a process is in a run while it holds the run's lock
            try:
                pid = json.loads((run_dir(out, *key) / ".dialmat.lock").read_text())["pid"]
            except (OSError, ValueError, KeyError):
                continue
            if skip(key, pid):
                continue
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue  # it had just finished
            killed[key] = pid
            return
        time.sleep(poll)


def closed_port() -> int:
    """A port of 127.0.0.1 that nothing listens on (bound, then let go)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def as_in_a_terminal() -> None:
    """A child's Ctrl-C as a terminal's foreground job has it (`Popen(preexec_fn=...)`):
    Python's KeyboardInterrupt. A process started in the background by a non-interactive shell
    (`cmd &`, as a CI script may start the suite) ignores SIGINT, and its children inherit
    that: under it, every Ctrl-C test failed, the signal ignored and the command run to its
    end."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
