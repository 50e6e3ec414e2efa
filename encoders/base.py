"""The one interface every encoder implements, text or image."""

from __future__ import annotations

import abc
import hashlib
import json
from dataclasses import dataclass
from typing import Any

import torch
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
        """Features of a batch (see the class docstring for what a batch is)."""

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
