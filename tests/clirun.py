"""`dialmat ARGS` in a subprocess, as a user runs it: what the CLI tests share."""

import subprocess
import sys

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
