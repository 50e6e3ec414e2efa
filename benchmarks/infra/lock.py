"""One writer per output folder: an exclusive lock that its holder's death releases.

`dialmat ablate`, `train` and `data` hold the lock of the folder they write for as long as they
write it. A second writer is refused at once, told who holds it; nobody waits. The lock is an
`fcntl.flock` on `FOLDER/.dialmat.lock`, which the kernel releases when the holder exits or is
killed, so a lock file left by a dead process is simply taken over. The file also records the
holder (pid, command line, start time) so that the refusal can name it. A folder the lock
created is removed again if nothing but the lock file was written to it (a failed start).

>>> import tempfile
>>> folder = tempfile.mkdtemp()
>>> with folder_lock(folder, "dialmat demo"):
...     try:
...         with folder_lock(folder, "dialmat second"):
...             pass
...     except FolderLockedError as exc:
...         print(str(exc).split(" (")[0].endswith("is being written by another process"))
True
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = ".dialmat.lock"


class FolderLockedError(RuntimeError):
    """Another live process is writing the folder."""


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, command: str | None = None) -> Iterator[Path]:
    """Hold `folder`'s lock for the block (creating the folder); `command` names the holder
    (default: this process's command line). Raises `FolderLockedError` if another holds it."""
    folder = Path(folder)
    made = [f for f in (folder, *folder.parents) if not f.exists()]  # what the lock creates
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLockedError(
                f"{folder} is being written by another process ({_holder(path)}); wait for it "
                "to finish, or stop it and run the command again"
            ) from None
        holder = {
            "pid": os.getpid(),
            "command": command or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        yield folder
    finally:
        # A command that failed before writing anything leaves nothing, not an empty folder
        # (the file goes while the lock is still held).
        empty = made and [p.name for p in folder.iterdir()] == [LOCK_FILE]
        if empty:
            path.unlink()
        os.close(fd)  # releases the lock; the file stays, for the next holder to overwrite
        for created in made if empty else ():  # the folder, then the parents made for it
            with contextlib.suppress(OSError):  # one another process has written to stays
                created.rmdir()


def _holder(path: Path) -> str:
    """Who holds the lock, as its file says (it may be between truncating and writing)."""
    try:
        info = json.loads(path.read_text())
        return f"pid {info['pid']}: {info['command']}, since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "its holder is starting"
