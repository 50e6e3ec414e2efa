"""Frames of a trajectory: our compact `frames.npz`, or ALFRED's `raw_images/` folder."""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

FRAMES_KEY = "frames"


def save_frames(path: Path, frames: np.ndarray) -> None:
    """Write uint8 (N, H, W, 3) frames compressed (flat BabyAI tiles compress about 20x)."""
    with open(path, "wb") as f:
        np.savez_compressed(f, **{FRAMES_KEY: frames})


def load_frames(where: Path | None, image_names: Sequence[str], owner: str) -> np.ndarray:
    """The frames at `where` (a frames.npz, or a raw_images/ folder holding `image_names`) as
    uint8 (N, H, W, 3); `owner` names the trajectory in the errors."""
    if where is None:
        raise FileNotFoundError(
            f"trajectory {owner} has no frames: expected frames.npz or raw_images/ beside its "
            "traj_data.json"
        )
    if where.suffix == ".npz":
        try:
            with np.load(where) as data:
                if FRAMES_KEY not in data:
                    raise ValueError(f"{where}: no array named {FRAMES_KEY!r}")
                frames = data[FRAMES_KEY]
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # truncated, damaged
            raise ValueError(
                f"{where}: the frames of trajectory {owner} cannot be read ({exc}); a dataset "
                "made by dialmat data is repaired by running that command again"
            ) from None
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(
                f"{where}: frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}"
            )
        return frames
    from PIL import Image  # ALFRED renders: jpg files named like the json's png names

    images = []
    for name in image_names:
        stem = Path(name).stem
        matches = sorted(where.glob(stem + ".*"))
        if not matches:
            raise FileNotFoundError(f"{where}: no image {stem}.* for trajectory {owner}")
        images.append(np.asarray(Image.open(matches[0]).convert("RGB")))
    return np.stack(images)
