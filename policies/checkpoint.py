"""Checkpoints: written atomically, read back only when they are what the caller expects.

>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "ckpt.pt"
>>> save(path, {"step": 3}, kind="performer", variant="dialmat")
>>> load(path, kind="performer", variant="dialmat")["step"]
3
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from mat.shared.atomic import atomic_open, set_aside

FORMAT = 1  # bump when what a checkpoint holds changes; older ones are refused, not misread


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or from another variant, kind or version."""


class UnreadableCheckpointError(CheckpointError):
    """A checkpoint file that torch cannot read: truncated, overwritten, not a checkpoint."""


def save(path: str | os.PathLike, payload: dict[str, Any], *, kind: str, variant: str) -> None:
    """torch.save through a temporary file and a rename: a kill leaves the old file or the new.

    Saved to memory, then written: torch's writer turns a write the disk refuses (full, over
    a quota or the file-size limit) into a RuntimeError ("unexpected pos") that names neither
    the file nor the cause, where Python's own write raises the OSError that says both."""
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "kind": kind, "variant": variant, **payload}, buffer)
    with atomic_open(path, "wb") as f:
        f.write(buffer.getbuffer())


def load(path: str | os.PathLike, *, kind: str, variant: str | None = None) -> dict[str, Any]:
    """The checkpoint at `path`, checked to be a `kind` checkpoint of this format (and variant)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # truncated, not a torch file, ...
        problem = f"{type(exc).__name__}: {exc}"
        raise UnreadableCheckpointError(f"{path}: unreadable checkpoint ({problem})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(
            f"{path}: checkpoint format {found!r}, this dialmat reads format {FORMAT}; "
            f"retrain with this version"
        )
    if data.get("kind") != kind:
        raise CheckpointError(f"{path}: a {data.get('kind')!r} checkpoint, expected {kind!r}")
    if variant is not None and data.get("variant") != variant:
        raise CheckpointError(
            f"{path}: made by variant {data.get('variant')!r}, not {variant!r}; use another "
            f"run folder or the same variant"
        )
    return data


def resumable(path: str | os.PathLike, *, kind: str, variant: str) -> dict[str, Any] | None:
    """The checkpoint to go on from at `path`, or None to start the stage from its beginning:
    there is none, or it cannot be read (a disk or a hand damaged it; writes are atomic), and
    it is then set aside as PATH.damaged with a warning. Starting over gives what a run never
    interrupted gives (the same seeds). One of another run (kind, variant, format) is refused.

    >>> import tempfile, pathlib, warnings
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "last.pt"
    >>> _ = path.write_bytes(b"cut sho")
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     resumable(path, kind="performer-train", variant="dialmat")
    >>> path.exists(), path.with_name("last.pt.damaged").exists()
    (False, True)
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        return load(path, kind=kind, variant=variant)
    except UnreadableCheckpointError as exc:
        set_aside(path, f"{exc}: set aside as {path.name}.damaged; this stage starts over")
        return None
