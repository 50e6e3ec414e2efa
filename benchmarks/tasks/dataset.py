"""Load a split of a dataset folder: ours (with `dataset.json`) or real ALFRED/DialFRED data.

Layout: `ROOT/<split>/**/traj_data.json` (ALFRED nests task/trial folders; we write one folder
per trajectory), or for DialFRED's challenge test set any `*.json` in `ROOT/<split>/`. The
pseudo splits of the paper's protocol are halves of valid_unseen with no layout in both: our
generator lists them in `dataset.json`; for other data the layout (ALFRED's floor plan) goes to
pseudo_valid or pseudo_test by the parity of its CRC-32, so the halves are fixed for everyone.

A file that breaks the schema is reported and skipped; the rest of the split loads.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.tasks.episodes import SubgoalEpisode, Trajectory
from benchmarks.tasks.traj import TrajFormatError, read_trajectory
from mat.shared.atomic import sha256_file

SPLITS = ("train", "valid_seen", "valid_unseen", "pseudo_valid", "pseudo_test")
PSEUDO_SPLITS = ("pseudo_valid", "pseudo_test")  # both halves of valid_unseen
MANIFEST = "dataset.json"


class UnknownSplitError(ValueError):
    pass


@dataclass
class LoadResult:
    """The trajectories that loaded, and one error per file that did not."""

    split: str
    trajectories: list[Trajectory] = field(default_factory=list)
    errors: list[TrajFormatError] = field(default_factory=list)

    def episodes(self) -> list[SubgoalEpisode]:
        return [e for t in self.trajectories for e in t.episodes()]

    def report(self) -> str:
        """One line per bad file, for the end of a run."""
        head = f"{self.split}: {len(self.trajectories)} trajectories loaded"
        if not self.errors:
            return head
        return "\n".join([f"{head}, {len(self.errors)} skipped:"] + [f"  {e}" for e in self.errors])


def read_manifest(root: str | Path) -> dict | None:
    path = Path(root) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); regenerate the dataset") from exc


def file_records(root: str | Path, names: dict[str, list[str]], files: tuple[str, ...]) -> dict:
    """`{"split/task_id/file": {"bytes", "sha256"}}` of the files of every trajectory in
    `names` (split -> task ids), as a manifest records them."""
    root = Path(root)
    records = {}
    for split, ids in names.items():
        for task_id in ids:
            for name in files:
                path = root / split / task_id / name
                records[f"{split}/{task_id}/{name}"] = {
                    "bytes": path.stat().st_size,
                    "sha256": sha256_file(path),
                }
    return records


def damaged_files(root: str | Path, manifest: dict) -> dict[str, str]:
    """Each file the manifest records that is missing, of another size or checksum: its path
    (relative to `root`) -> what is wrong. A manifest without records (an older dialmat's)
    has nothing to check."""
    root = Path(root)
    damaged = {}
    for rel, record in manifest.get("files", {}).items():
        path = root / rel
        if not path.is_file():
            damaged[rel] = "missing"
        elif path.stat().st_size != record["bytes"]:
            damaged[rel] = f"{path.stat().st_size} bytes, {record['bytes']} recorded (truncated?)"
        elif sha256_file(path) != record["sha256"]:
            damaged[rel] = "checksum differs from the recorded one (corrupted)"
    return damaged


def layout_key(traj: Trajectory) -> str:
    """What "the same layout" means: our generator's layout hash, ALFRED's floor plan."""
    for key in ("layout", "floor_plan", "scene_num"):
        if key in traj.scene:
            return str(traj.scene[key])
    return traj.task_id


def pseudo_half(key: str) -> str:
    return PSEUDO_SPLITS[zlib.crc32(key.encode()) % 2]


def split_names(root: str | Path, manifest: dict | None = None) -> list[str]:
    """The splits of a dataset folder: its manifest's (else the five of the paper's protocol),
    then any other split folder in it. A folder that does not exist (yet) has the five.

    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "tests_unseen").mkdir()
    >>> split_names(root)
    ['train', 'valid_seen', 'valid_unseen', 'pseudo_valid', 'pseudo_test', 'tests_unseen']
    """
    root = Path(root)
    manifest = manifest if manifest is not None else read_manifest(root)
    names = list(manifest["splits"]) if manifest else list(SPLITS)
    if root.is_dir():
        folders = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name[0] != ".")
        names += [name for name in folders if name not in names]
    return names


def require_split(root: str | Path, split: str, manifest: dict | None = None) -> None:
    """An `UnknownSplitError` listing the valid names unless `split` is one of `split_names`."""
    known = split_names(root, manifest)
    if split not in known:
        raise UnknownSplitError(f"unknown split {split!r}; valid: {', '.join(known)}")


def load_split(root: str | Path, split: str, annotation: int = 0) -> LoadResult:
    """Every trajectory of `split` under `root`, bad files reported in `.errors`.

    Args:
        root: the dataset's folder.
        split: the split's name.
        annotation: which of a trajectory's annotations gives its instructions.

    >>> import tempfile
    >>> try:
    ...     load_split(tempfile.mkdtemp(), "test")
    ... except UnknownSplitError as exc:
    ...     print(exc)
    unknown split 'test'; valid: train, valid_seen, valid_unseen, pseudo_valid, pseudo_test
    """
    root = Path(root)
    manifest = read_manifest(root)
    if manifest is not None and not manifest.get("complete"):
        raise ValueError(
            f"{root}: its generation did not finish; run the same `dialmat data` command again "
            "to complete it (finished trajectories are kept)"
        )
    require_split(root, split, manifest)
    folder = root / ("valid_unseen" if split in PSEUDO_SPLITS else split)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such split folder under {root}")
    files = sorted(folder.rglob("traj_data.json")) or sorted(folder.glob("*.json"))
    wanted = set(manifest["splits"][split]) if manifest else None
    result = LoadResult(split)
    for path in files:
        if any(part.startswith(".") for part in path.relative_to(folder).parts):
            continue  # temporary or rejected-seed records, not data
        if wanted is not None and path.parent.name not in wanted:
            continue  # our folders are named by task_id; a pseudo split lists its half
        try:
            traj = read_trajectory(path, split, annotation)
        except TrajFormatError as exc:
            result.errors.append(exc)
            continue
        if manifest is None and split in PSEUDO_SPLITS and pseudo_half(layout_key(traj)) != split:
            continue
        result.trajectories.append(traj)
    if wanted is not None:
        missing = wanted - {t.path.parent.name for t in result.trajectories}
        missing -= {e.path.parent.name for e in result.errors if e.path is not None}
        for name in sorted(missing):
            result.errors.append(
                TrajFormatError(
                    folder / name / "traj_data.json",
                    "<file>",
                    f"listed in {MANIFEST} but missing; run dialmat data on {root} to restore it",
                )
            )
    return result
