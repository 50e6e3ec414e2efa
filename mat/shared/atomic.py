"""Atomic writes of files and folders (every file and folder this project writes is written
through these), and the checksum that verifies a written file.

`tempfile` makes its files 0600 and its folders 0700 (private, as a temporary file should be);
a file renamed into place keeps that mode, which would leave results unreadable by teammates.
So what these write gets the mode a plain `open` or `mkdir` would give: 0666 or 0777 less the
user's umask.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """A file object whose contents replace `path` when the block ends without an exception.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "out.bin"
    >>> with atomic_open(p, "wb") as f:
    ...     _ = f.write(b"abc")
    >>> p.read_bytes()
    b'abc'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        if exc.filename is None:  # a write through the file object names no file: name ours
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(
    path: str | os.PathLike, *, prefix: str | None = None, keep_existing: bool = False
) -> Iterator[Path]:
    """A new folder to fill, renamed to `path` when the block ends without an exception (a
    reader sees the folder whole or not at all), and removed otherwise. `prefix`: the temporary
    folder's, beside `path` (`.NAME.` unless given); `keep_existing`: when `path` exists by then
    (another process finished the same folder first), keep it and drop this one.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "entry"
    >>> with atomic_dir(p) as tmp:
    ...     _ = (tmp / "a.txt").write_text("a")
    >>> sorted(f.name for f in p.parent.iterdir()), (p / "a.txt").read_text()
    (['entry'], 'a')
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_dir(path.parent, f".{path.name}." if prefix is None else prefix)
    try:
        yield tmp
        try:
            os.replace(tmp, path)
        except OSError:
            if not (keep_existing and path.exists()):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def temp_dir(parent: str | os.PathLike, prefix: str) -> Path:
    """A new folder in `parent` to fill and then rename into place, with the umask's mode.

    >>> import tempfile
    >>> old = os.umask(0o022)
    >>> oct(temp_dir(tempfile.mkdtemp(), ".tmp-").stat().st_mode & 0o777)
    '0o755'
    >>> _ = os.umask(old)
    """
    folder = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    folder.chmod(0o777 & ~umask())
    return folder


def sha256_file(path: str | os.PathLike) -> str:
    """The hex sha256 of a file's bytes, read in 1 MiB chunks: what a written file is checked by."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def umask() -> int:
    """The process's umask (reading it means setting it: set it straight back)."""
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` through a temporary file and a rename: readers see all or nothing.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> atomic_write_text(p, "hello").read_text()
    'hello'
    """
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def json_text(data: Any) -> str:
    """`data` as the JSON files of dialmat hold it: indented, keys sorted, a final newline."""
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def atomic_write_json(path: str | os.PathLike, data: Any) -> Path:
    """`atomic_write_text` of `data` as `json_text`."""
    return atomic_write_text(path, json_text(data))


class DamagedFileError(ValueError):
    """A file dialmat wrote (or a user handed it) that no longer parses: truncated by a crash of
    something other than dialmat, emptied, overwritten, or edited by hand. `path` and `problem`
    (what is wrong with it) are kept apart too, for a caller that words the message otherwise.
    """

    path: Path
    problem: str

    @classmethod
    def of(cls, path: str | os.PathLike, problem: str, fix: str) -> DamagedFileError:
        """`path is damaged (problem); fix`.

        >>> DamagedFileError.of("a.json", "empty", "remove it").problem
        'empty'
        """
        exc = cls(f"{path} is damaged ({problem}); {fix}")
        exc.path, exc.problem = Path(path), problem  # pickled with it, to and from a worker
        return exc


def read_json(path: str | os.PathLike, fix: str, kind: type | None = dict) -> Any:
    """The JSON in `path`, or a `DamagedFileError` that names the file, says what is wrong with
    it and ends with `fix` (what the user does about it). `kind`: the type the top level must
    have (None: any).

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "run.json"
    >>> _ = p.write_text('{"a": 1')
    >>> read_json(p, "remove it")
    Traceback (most recent call last):
    ...
    mat.shared.atomic.DamagedFileError: ...run.json is damaged (not valid JSON: ...); remove it
    """
    path = Path(path)
    data = path.read_bytes()
    if not data.strip():
        raise DamagedFileError.of(path, "empty", fix)
    try:
        value = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise DamagedFileError.of(path, "binary, not JSON text", fix) from None
    except ValueError as exc:  # truncated or edited by hand
        raise DamagedFileError.of(path, f"not valid JSON: {exc}", fix) from None
    if kind is not None and not isinstance(value, kind):
        problem = f"holds {_json_type(value)}, not {_json_type(kind())}"
        raise DamagedFileError.of(path, problem, fix)
    return value


def set_aside(path: str | os.PathLike, message: str) -> Path:
    """Rename a damaged file to PATH.damaged (kept for a look, never read) and warn `message`;
    the new path."""
    path = Path(path)
    aside = path.with_name(path.name + ".damaged")
    os.replace(path, aside)
    warnings.warn(message, stacklevel=3)
    return aside


def _json_type(value: Any) -> str:
    """What JSON calls `value` (an object, an array, ...), for an error message."""
    names = {dict: "a JSON object", list: "a JSON array", str: "a JSON string", bool: "a boolean"}
    if value is None:
        return "JSON null"
    return names.get(type(value), "a JSON number")
