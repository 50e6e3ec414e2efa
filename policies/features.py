"""Frozen encoders' features: computed live (`Featurizer`) or once, into `FeatureTables`.

Both give the same thing for the same input, so training from the cache and evaluating online
with live frames see one representation:
- text, per role: `(tokens (N, L, D), mask (N, L), pooled (N, D))`, or for the `words` role
  `(ids (N, L), mask (N, L), None)`, as tensors on the encoders' device;
- frames, per role: one vector per frame (N, F): the pooled feature, and with `image_grid`
  the flattened grid/patch features after it; as host numpy arrays (what the cache holds), or
  as tensors on the encoders' device from `Featurizer.frame_features`.

>>> import numpy as np
>>> from policies.config import TINY_ENCODERS, PolicyConfig
>>> from policies.data import Vocab
>>> fz = Featurizer(PolicyConfig(**TINY_ENCODERS), Vocab.build(["go to the ball"]))
>>> fz.frames(np.zeros((3, 56, 56, 3), np.uint8))["resnet"].shape  # pooled 64 + 7 x 7 x 64
(3, 3200)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

import encoders
from encoders.cache import FeatureCache, data_fingerprint
from policies.config import WORDS, PolicyConfig
from policies.data import Demo, Vocab

# One role's text features: (tokens, mask, pooled), or (ids, mask, None) for `words` (above)
TextFeatures = tuple[torch.Tensor, torch.Tensor, "torch.Tensor | None"]


def sentences(features: dict[str, TextFeatures], role: str) -> torch.Tensor:
    """A text role's sentence vectors (B, D): every encoder's role has them, `words` none."""
    pooled = features[role][2]
    if pooled is None:
        raise ValueError(f"text role {role!r} has no sentence vectors (`words` has none)")
    return pooled


class Featurizer:
    """The frozen encoders of a config's roles, run on raw strings and frames."""

    def __init__(self, config: PolicyConfig, vocab: Vocab, device: str = "cpu") -> None:
        self.config, self.vocab, self.device = config, vocab, device
        self.encoders: dict[str, encoders.Encoder] = {}
        for role in (*config.text, *config.image):
            if role == WORDS:
                continue
            name, options = config.encoder_for(role), config.options_for(role)
            enc = encoders.create_encoder(name, **options).freeze().to(device)
            expected = "image" if role in config.image else "text"
            if enc.modality != expected:
                raise ValueError(
                    f"policy config: role {role!r} is a {expected} role but encoder "
                    f"{enc.name!r} is a {enc.modality} encoder"
                )
            self.encoders[role] = enc

    def text_dims(self) -> dict[str, int]:
        return {r: self.encoders[r].embed_dim for r in self.config.text if r != WORDS}

    def frame_dims(self, frame_shape: tuple[int, int, int]) -> dict[str, int]:
        probe = self.frames(np.zeros((1, *frame_shape), np.uint8))
        return {r: v.shape[1] for r, v in probe.items()}

    def frame_grids(self, frame_shape: tuple[int, int, int]) -> dict[str, tuple[int, int]]:
        """(cells, channels) of each image role whose vectors end with a grid."""
        if not self.config.image_grid:
            return {}
        probe = torch.zeros((1, *frame_shape), dtype=torch.uint8)
        out = {}
        for role in self.config.image:
            tokens = self.encoders[role].encode(probe).tokens
            if tokens is not None:
                out[role] = (tokens.shape[1], tokens.shape[2])
        return out

    @torch.no_grad()
    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]:
        """Per text role, the features of `strings`, on this featurizer's device."""
        out: dict[str, TextFeatures] = {}
        for role in self.config.text:
            if role == WORDS:
                out[role] = _pad_ids([self.vocab.encode(s) for s in strings], self.device)
            else:
                f = self.encoders[role].encode(list(strings))
                if f.tokens is None or f.mask is None:  # a plugin's encoder that pools alone
                    raise TypeError(
                        f"text encoder {self.config.encoder_for(role)!r} (role {role!r}) "
                        f"returned no token features; a text role needs Features.tokens and "
                        f"Features.mask"
                    )
                out[role] = (f.tokens.float(), f.mask, f.pooled.float())
        return out

    @torch.no_grad()
    def frame_features(self, frames: np.ndarray) -> dict[str, torch.Tensor]:
        """Per image role, one vector per frame (N, F), on this featurizer's device."""
        batch = torch.from_numpy(np.ascontiguousarray(frames))
        return {
            r: _frame_vectors(self.encoders[r].encode(batch), self.config.image_grid)
            for r in self.config.image
        }

    def frames(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        """`frame_features` on the host, as numpy: what the cache and `collate` take."""
        return {r: v.cpu().numpy() for r, v in self.frame_features(frames).items()}


class FeatureTables:
    """Every text and frame of a set of demos, featurised once (through the feature cache).

    `text(strings)` and `frames(i)` look up what `Featurizer.text` / `Featurizer.frames` would
    compute for the strings / for demo i's frames. Text read from the cache stays on the host
    (a whole split's tokens may not fit a GPU); a batch's `Inputs.to(device)` moves its rows.
    `split` names the demos in the progress bars.
    """

    def __init__(
        self,
        featurizer: Featurizer,
        demos: Sequence[Demo],
        cache_dir: str | Path | None = None,
        progress: bool = False,
        split: str = "",
    ) -> None:
        self.featurizer = featurizer
        config = featurizer.config
        if not demos:
            raise ValueError("FeatureTables: no demos to featurise (is the split empty?)")
        texts = {d.instruction for d in demos} | {a for d in demos for a in d.answers}
        self.strings = sorted(texts | {""})  # "" fills unused answer slots
        self.row = {s: i for i, s in enumerate(self.strings)}
        self.offsets = np.cumsum([0] + [len(d.frames) for d in demos])
        cache = FeatureCache(cache_dir) if cache_dir is not None else None
        self._text: dict[str, TextFeatures] = {}
        for role in config.text:
            if role == WORDS or cache is None:
                self._text[role] = featurizer.text(self.strings)[role]
                continue
            enc, label = featurizer.encoders[role], f"{split} texts".strip()
            c = cache.features(enc, self.strings, progress=progress, label=label)
            self._text[role] = (
                torch.from_numpy(np.array(c.tokens, np.float32)),
                torch.from_numpy(np.array(c.mask, bool)),
                torch.from_numpy(np.array(c.pooled, np.float32)),
            )
        all_frames = np.concatenate([d.frames for d in demos])
        self._frames: dict[str, np.ndarray] = {}
        for role in config.image:
            enc = featurizer.encoders[role]
            if cache is None:
                self._frames[role] = featurizer.frames(all_frames)[role]
                continue
            fp = data_fingerprint(all_frames)
            label = f"{split} frames".strip()
            c = cache.features(enc, torch.from_numpy(all_frames), fp, 256, progress, label)
            parts = [np.asarray(c.pooled, np.float32)]
            if config.image_grid and c.tokens is not None:
                parts.append(np.asarray(c.tokens, np.float32).reshape(len(all_frames), -1))
            self._frames[role] = np.concatenate(parts, axis=1)

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]:
        rows = torch.tensor([self.row[s] for s in strings], dtype=torch.long)
        # the rows, once per device the tables are on (a table made here: the model's)
        on: dict[torch.device, torch.Tensor] = {}
        out = {}
        for role, (tokens, mask, pooled) in self._text.items():
            here = on.setdefault(mask.device, rows.to(mask.device))
            m = mask[here]
            length = max(int(m.sum(1).max()), 1)  # trim the padding no string here needs
            out[role] = (
                tokens[here, :length],
                m[:, :length],
                None if pooled is None else pooled[here],
            )
        return out

    def frames(self, i: int) -> dict[str, np.ndarray]:
        a, b = self.offsets[i], self.offsets[i + 1]
        return {role: table[a:b] for role, table in self._frames.items()}

    def first_frames(self) -> dict[str, np.ndarray]:
        """Every demo's first frame's vectors, (demos, F) per role: what the Questioner reads."""
        return {role: table[self.offsets[:-1]] for role, table in self._frames.items()}


def _frame_vectors(features: encoders.Features, grid: bool) -> torch.Tensor:
    parts = [features.pooled.float()]
    if grid and features.tokens is not None:
        parts.append(features.tokens.float().reshape(len(features.pooled), -1))
    return torch.cat(parts, 1)


def _pad_ids(ids: list[list[int]], device: str) -> TextFeatures:
    length = max(len(x) for x in ids)
    out = torch.zeros(len(ids), length, dtype=torch.long)
    for i, x in enumerate(ids):
        out[i, : len(x)] = torch.tensor(x)
    out = out.to(device)  # filled row by row on the host, then moved at once
    return out, out != 0, None


class FeatureSource(Protocol):
    """Where a training batch's features come from: `FeatureTables` (the cache) or
    `LiveSource`."""

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]: ...

    def frames(self, i: int) -> dict[str, np.ndarray]: ...


class LiveSource:
    """Re-encodes text and frames with the frozen encoders at every batch (the reference code's
    way; here for the throughput comparison and for data too large to cache)."""

    def __init__(self, featurizer: Featurizer, demos: Sequence[Demo]) -> None:
        self.featurizer, self.demos = featurizer, demos

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]:
        return self.featurizer.text(strings)

    def frames(self, i: int) -> dict[str, np.ndarray]:
        return self.featurizer.frames(self.demos[i].frames)
