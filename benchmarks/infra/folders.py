"""Output paths checked before any work (a folder that is a file, a file that is a folder), and the
versions a run records: the same for every kind of run."""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path


def versions() -> dict[str, str]:
    """What a run records of its software in run.json: Python's version and each library's
    that can change its numbers ("not installed" where one is absent)."""
    out = {"python": platform.python_version()}
    for dist in ("dialmat", "torch", "minigrid", "open_clip_torch", "timm", "transformers"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def check_out(out: Path, option: str = "--out") -> None:
    """An output folder that can be one: not a file, nor under one."""
    for folder in (out, *out.parents):
        if folder.exists():
            if not folder.is_dir():
                raise NotADirectoryError(f"{option} {out}: {folder} is a file, not a folder")
            return


def check_file_out(path: Path, option: str) -> None:
    """An output file that can be one: not a folder, nor under a file; checked before the work
    whose result it will hold."""
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give the path of a file to write")
    check_out(path.parent, option)
