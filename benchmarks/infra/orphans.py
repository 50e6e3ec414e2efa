"""No orphans: the processes an ablation starts die with it, however it dies.

`dialmat ablate` runs each run in a process forked from a forkserver, which the ablation
starts. Killed with SIGKILL, a parent cannot stop its children, and without help they live on:
the forkserver holding a gigabyte, workers that finish and write their runs for a parent that
is gone, and the lock of a folder held by one of them. Linux's parent-death signal does what
the parent cannot: each process asks the kernel for a SIGKILL when its parent exits. The
forkserver asks it of the ablation (this module is among its preloads: importing it there
arms it), and every process the forkserver forks asks it of the forkserver, so the chain
ends with the ablation. Elsewhere than Linux this does nothing.

>>> arm_forkserver()  # in a process that is not an ablation's forkserver: nothing happens
False
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PARENT = "DIALMAT_ABLATION_PID"  # the ablation's pid, in the environment its forkserver gets
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int) -> None:
    """SIGKILL this process when its parent exits; at once if `parent` has already gone (it
    may die between the fork and the request, and the kernel would then never signal)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        return  # not allowed here (a seccomp sandbox): the processes can still be orphaned
    if os.getppid() != parent:
        os._exit(1)


def arm_forkserver() -> bool:
    """In an ablation's forkserver (its parent is the pid in PARENT): die with the ablation,
    and have every process forked from here die with this one. Whether it armed."""
    expected = os.environ.get(PARENT)
    if expected is None or int(expected) != os.getppid():
        return False
    die_with_parent(int(expected))
    server = os.getpid()
    os.register_at_fork(after_in_child=lambda: die_with_parent(server))
    return True


arm_forkserver()  # imported as a forkserver preload; a no-op in any other process
