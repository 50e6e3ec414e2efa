"""`dialmat LISTING | head`: a reader that leaves early ends the command quietly."""

import signal
import subprocess

from clirun import HANG_S, command


def test_a_listing_whose_reader_has_left_ends_quietly():
    """The reader closes the pipe before the command prints (its imports take longer), so
    every print meets a closed pipe: no traceback, and the status of a tool SIGPIPE ended."""
    proc = subprocess.Popen(
        command("perturbations"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    proc.stdout.close()
    _, stderr = proc.communicate(timeout=HANG_S)
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr
    assert proc.returncode == 128 + signal.SIGPIPE, (proc.returncode, stderr)
