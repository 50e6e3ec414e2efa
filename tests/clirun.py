"""`dialmat ARGS` in a subprocess, as a user runs it: what the CLI tests share."""

import subprocess
import sys


def dialmat(*args, env=None, timeout=600):
    """`python -m benchmarks ARGS` (each argument str()'d); its CompletedProcess, text mode."""
    return subprocess.run(
        [sys.executable, "-m", "benchmarks", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
