"""An on-disk feature cache: a frozen encoder runs once per frame or sentence, not per step.

An entry is keyed by (encoder fingerprint, data fingerprint). It is written into a temporary
folder and renamed into place, so a killed run leaves nothing that is read later; every file's
size and sha256 are in the entry's meta.json and checked on opening, so a corrupted or truncated
entry is rebuilt (with a warning), never read. Arrays are memory-mapped for reading.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from encoders.base import Encoder
from encoders.progress import progress_bar
from mat.shared.atomic import atomic_dir, atomic_open, sha256_file


@dataclass
class CachedFeatures:
    """Features of every item, in order: numpy arrays, memory-mapped from the cache."""

    pooled: np.ndarray  # (N, D)
    tokens: np.ndarray | None  # (N, L, D): text padded to the longest item, or image grids
    mask: np.ndarray | None  # (N, L) bool, text only
    path: Path
    hit: bool  # True when read from disk, False when just computed


def data_fingerprint(items: Sequence[str] | torch.Tensor | np.ndarray) -> str:
    """sha256 of a collection of sentences or of a frame array (shape, dtype and bytes).

    Args:
        items: sentences, or a frame array (a torch tensor or a numpy array).
    """
    h = hashlib.sha256()
    if isinstance(items, (torch.Tensor, np.ndarray)):
        arr = np.ascontiguousarray(
            items.cpu().numpy() if isinstance(items, torch.Tensor) else items
        )
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    else:
        for s in items:
            h.update(s.encode())
            h.update(b"\0")
    return h.hexdigest()


class FeatureCache:
    """Features of frozen encoders on disk under `root`.

    Args:
        root: the directory the entries live under.
        verify: check every file's sha256 when an entry is opened.

    >>> import tempfile, encoders
    >>> cache = FeatureCache(tempfile.mkdtemp())
    >>> enc = encoders.create_encoder("tiny-clip-text")
    >>> first = cache.features(enc, ["go to the ball", "open the door"], progress=False)
    >>> again = cache.features(enc, ["go to the ball", "open the door"], progress=False)
    >>> first.hit, again.hit, again.tokens.shape[0]
    (False, True, 2)
    """

    def __init__(self, root: str | os.PathLike, verify: bool = True) -> None:
        self.root = Path(root)
        self.verify = verify  # check sha256 of every file on opening

    def entry(self, encoder: Encoder, data_fp: str) -> Path:
        """The directory of one entry: the encoder's name and fingerprint, then the data's.

        Args:
            encoder: the encoder whose features the entry holds.
            data_fp: the items' fingerprint (`data_fingerprint`).
        """
        return self.root / f"{encoder.name}-{encoder.fingerprint[:16]}" / data_fp[:32]

    def features(
        self,
        encoder: Encoder,
        items: Sequence[str] | torch.Tensor,
        data_fp: str | None = None,
        batch_size: int = 64,
        progress: bool = True,
        label: str = "",
    ) -> CachedFeatures:
        """The cached features of `items`, computing and storing them on a miss (`label` says
        what they are in the progress bar, e.g. "train frames").

        Args:
            encoder: the frozen encoder to run, named with its fingerprint in the entry's path.
            items: sentences, or a uint8 tensor (N, H, W, 3) of frames.
            data_fp: the items' fingerprint; None computes `data_fingerprint(items)`.
            batch_size: items per `encode` call on a miss.
            progress: show a progress bar while computing.
            label: what the items are, in the progress bar.
        """
        data_fp = data_fp or data_fingerprint(items)
        path = self.entry(encoder, data_fp)
        if path.exists():
            problem = self._check(path, encoder, data_fp, len(items))
            if problem is None:
                return self._open(path, hit=True)
            warnings.warn(
                f"feature cache entry {path} is unusable ({problem}); rebuilding", stacklevel=2
            )
            shutil.rmtree(path, ignore_errors=True)
        arrays = _compute(encoder, items, batch_size, progress, label)
        self._write(path, arrays, encoder, data_fp, len(items))
        return self._open(path, hit=False)

    def _check(self, path: Path, encoder: Encoder, data_fp: str, count: int) -> str | None:
        try:
            meta = json.loads((path / "meta.json").read_text())
        except (OSError, ValueError) as exc:
            return f"meta.json unreadable: {exc}"
        if meta.get("encoder") != encoder.fingerprint or meta.get("data") != data_fp:
            return "fingerprints differ"
        if meta.get("count") != count:
            return f"holds {meta.get('count')} items, expected {count}"
        for name, info in meta["files"].items():
            file = path / name
            if not file.is_file() or file.stat().st_size != info["bytes"]:
                return f"{name} is missing or truncated"
            if self.verify and sha256_file(file) != info["sha256"]:
                return f"{name} is corrupted (checksum mismatch)"
        return None

    def _write(self, path: Path, arrays: dict, encoder: Encoder, data_fp: str, count: int) -> None:
        # keep_existing: another process that finished the same entry first keeps its own
        with atomic_dir(path, prefix=".tmp-", keep_existing=True) as tmp:
            files = {}
            for key, arr in arrays.items():
                file = tmp / f"{key}.npy"
                # To memory, then written: np.save on a full disk raises an OSError with no errno
                # ("N requested and M written"), where atomic_open's write names cause and file.
                buffer = io.BytesIO()
                np.save(buffer, arr)
                with atomic_open(file, "wb") as f:
                    f.write(buffer.getbuffer())
                files[file.name] = {"bytes": file.stat().st_size, "sha256": sha256_file(file)}
            meta = {
                "encoder": encoder.fingerprint,
                "data": data_fp,
                "count": count,
                "name": encoder.name,
                "files": files,
            }
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2))

    def _open(self, path: Path, hit: bool) -> CachedFeatures:
        def load(key: str) -> np.ndarray | None:
            file = path / f"{key}.npy"
            return np.load(file, mmap_mode="r") if file.exists() else None

        pooled = load("pooled")
        assert pooled is not None  # every entry has it, and _check found the entry's files
        return CachedFeatures(pooled, load("tokens"), load("mask"), path, hit)


def _compute(
    encoder: Encoder,
    items: Sequence[str] | torch.Tensor,
    batch_size: int,
    progress: bool,
    label: str = "",
) -> dict[str, np.ndarray]:
    pooled, tokens, masks = [], [], []
    starts = range(0, len(items), batch_size)
    what = f"{label} " if label else ""
    desc = f"featurising {what}with {encoder.name}"
    bar = progress_bar(starts, desc=desc, unit="batch", disable=not progress)
    for start in bar:
        out = encoder.encode(items[start : start + batch_size])
        pooled.append(out.pooled.float().cpu().numpy())
        if out.tokens is not None:
            tokens.append(out.tokens.float().cpu().numpy())
        if out.mask is not None:
            masks.append(out.mask.cpu().numpy())
    arrays = {"pooled": np.concatenate(pooled)}
    if tokens:
        length = max(t.shape[1] for t in tokens)  # text batches differ in length: pad to it
        arrays["tokens"] = np.concatenate(
            [np.pad(t, ((0, 0), (0, length - t.shape[1]), (0, 0))) for t in tokens]
        )
        if masks:
            arrays["mask"] = np.concatenate(
                [np.pad(m, ((0, 0), (0, length - m.shape[1]))) for m in masks]
            )
    return arrays
