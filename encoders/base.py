"""The one interface every encoder implements, text or image."""

from __future__ import annotations

import abc
import hashlib
import json
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

MODALITIES = ("text", "image")


@dataclass
class Features:
    """What `Encoder.encode` returns.

    Text: `tokens` (B, L, D) with `mask` (B, L) True on real tokens, and `pooled` (B, D).
    Image: `pooled` (N, D), and `tokens` (N, P, D_grid) patch or grid features where the family
    has them (`mask` is None then).
    """

    pooled: torch.Tensor
    tokens: torch.Tensor | None = None
    mask: torch.Tensor | None = None


class Encoder(nn.Module, metaclass=abc.ABCMeta):
    """A frozen-by-default feature extractor with a stable fingerprint.

    Subclasses set `modality`, `embed_dim` (of `pooled`, and of text `tokens`), `grid_dim` (of
    image `tokens`, or None) and implement `encode(batch)`: a list of strings for text, a uint8
    tensor (N, H, W, 3) of RGB frames for images. Preprocessing (tokenising, resizing,
    normalising) happens inside `encode` and is described by `preprocessing()`, which is part of
    the fingerprint, as are the architecture and the exact weights.

    Args:
        name: the registered name, part of the fingerprint and of cache paths.
        arch: the architecture config, JSON-ready (part of the fingerprint).
        weights: where the weights came from: "random", a path or a cache tag.
    """

    modality: str = ""
    embed_dim: int = 0
    grid_dim: int | None = None

    def __init__(self, name: str, arch: dict[str, Any], weights: str) -> None:
        super().__init__()
        self.name = name
        self.arch = arch  # the architecture config, JSON-ready
        self.weights = weights  # where the weights came from: "random" or a path or a cache tag
        self._fingerprint: str | None = None

    @abc.abstractmethod
    def encode(self, batch: Any) -> Features:
        """Features of a batch (see the class docstring for what a batch is).

        Args:
            batch: a list of strings (text) or a uint8 tensor (N, H, W, 3) of RGB frames (images).
        """

    def preprocessing(self) -> dict[str, Any]:
        """Everything that turns raw input into model input (sizes, statistics, tokenizer)."""
        return {}

    @property
    def fingerprint(self) -> str:
        """sha256 over architecture, preprocessing and the bytes of every weight."""
        if self._fingerprint is None:
            h = hashlib.sha256()
            meta = {"name": self.name, "arch": self.arch, "pre": self.preprocessing()}
            h.update(json.dumps(meta, sort_keys=True, default=str).encode())
            for key, value in self.state_dict().items():
                h.update(key.encode())
                h.update(
                    value.detach()
                    .cpu()
                    .reshape(-1)
                    .contiguous()
                    .view(torch.uint8)
                    .numpy()
                    .tobytes()
                )
            self._fingerprint = h.hexdigest()
        return self._fingerprint

    def freeze(self) -> Encoder:
        """No gradients and eval mode (dropout off, batch-norm statistics fixed)."""
        self.requires_grad_(False)
        self.eval()
        return self

    def train(self, mode: bool = True) -> Encoder:
        # A frozen encoder stays in eval mode when a parent module calls .train().
        frozen = not any(p.requires_grad for p in self.parameters())
        return super().train(False if frozen else mode)


class ImageEncoder(Encoder):
    """An image encoder whose preprocessing is: resize (bicubic) and normalise by mean and std."""

    modality = "image"
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_size: int | None = None  # None keeps the frames' own size

    def preprocessing(self) -> dict[str, Any]:
        return {
            "resize": self.image_size,
            "interpolation": "bicubic",
            "mean": self.mean,
            "std": self.std,
        }

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 RGB frames (N, H, W, 3) -> the model's normalised float input."""
        device = next(self.parameters()).device
        return frames_to_input(frames, self.image_size, self.mean, self.std, device)


def frames_to_input(
    frames: torch.Tensor,
    size: int | None,
    mean: tuple[float, ...],
    std: tuple[float, ...],
    device: torch.device | str,
) -> torch.Tensor:
    """uint8 RGB frames (N, H, W, 3) -> normalised float (N, 3, size, size)."""
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(
            f"image encoders take uint8 RGB frames of shape (N, H, W, 3), got "
            f"{frames.dtype} {tuple(frames.shape)}"
        )
    x = frames.to(device).permute(0, 3, 1, 2).float().div_(255)
    if size is not None and tuple(x.shape[-2:]) != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bicubic", antialias=True, align_corners=False)
    m = torch.tensor(mean, device=device).view(1, 3, 1, 1)
    s = torch.tensor(std, device=device).view(1, 3, 1, 1)
    return (x - m) / s
