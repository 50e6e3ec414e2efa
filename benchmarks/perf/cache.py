"""What the feature cache saves at the paper's encoder sizes: encoding against reading back.

The policy's four encoders as `policies.features` builds them from `PolicyConfig()`'s roles and
options: the paper's architectures (`policies.config.PAPER_ARCHS`: open_clip ViT-L/14's text and
image towers, DeBERTa-v3-base, ResNet-50), with random weights. Nothing is downloaded, and a
forward takes as long whatever the weights' values. DeBERTa's tokenizer is then the one
`encoders.deberta` trains on the task's words (about 100 entries instead of the release's 128k):
its embedding table is smaller, its 12 layers are the release's.

Per encoder, side by side in one run: encoding N items in batches (the cache's miss, its encode
calls timed alone, once: it is the slow side; one item is encoded untimed first), and reading
the same features back from `FeatureCache` (open, verify every file's sha256, touch every page),
the median of a few reads. The read-back features are checked against what the encode calls
returned. An encoder that cannot be built here is a row marked unavailable, with the reason.

>>> [spec[1:] for spec in encoder_specs("tiny")][:1]
[('tiny-clip-text', {})]
"""

from __future__ import annotations

import gc
import os
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

import encoders
from benchmarks.perf.encoders import frames, sentences
from encoders.base import Encoder, Features
from encoders.cache import CachedFeatures, FeatureCache


@dataclass(frozen=True)
class CachePerfConfig:
    """Sizes of `dialmat perf cache`; `--quick` runs `benchmarks.perf.SMOKE["cache"]`.

    >>> CachePerfConfig().encoders, CachePerfConfig().image_size
    ('paper', 224)
    """

    frames: int = 16  # RGB frames through each image encoder (ViT-L/14: ~1.5 s each on 2 cores)
    sentences: int = 32  # instructions through each text encoder
    batch_size: int = 8  # items per encode call: 2 batches of frames, 4 of sentences
    reads: int = 5  # cache reads timed, their median reported
    image_size: int = 224  # the frames' side: the paper's encoders' input, so no resize is timed
    encoders: str = "paper"  # "paper": PolicyConfig()'s (PAPER_ARCHS, random weights); "tiny":
    # the quick preset's tiny encoders (TINY_ENCODERS), seconds, for tests
    root: str | None = None  # an empty folder for the cache, kept after; None: a temporary one
    seed: int = 0  # of every encoder's random weights

    def __post_init__(self) -> None:
        if self.encoders not in ENCODER_SETS:
            raise ValueError(
                f"perf cache: unknown encoders {self.encoders!r}; valid: {', '.join(ENCODER_SETS)}"
            )
        for name in ("frames", "sentences", "batch_size", "reads", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"perf cache: {name} must be >= 1, got {getattr(self, name)}")


ENCODER_SETS = ("paper", "tiny")


def encoder_specs(which: str = "paper") -> list[tuple[str, str, dict[str, Any]]]:
    """(role, registered encoder, options) of each of the policy's encoders, text roles first:
    `PolicyConfig()`'s for "paper", with `TINY_ENCODERS` for "tiny"."""
    from policies.config import TINY_ENCODERS, PolicyConfig

    policy = PolicyConfig() if which == "paper" else PolicyConfig(**TINY_ENCODERS)
    roles = (*policy.text, *policy.image)
    return [(role, policy.encoder_for(role), policy.options_for(role)) for role in roles]


class _TimedEncoder:
    """An encoder as the cache sees it (its name and fingerprint), timing its encode calls alone
    (not the cache's hashing and writing) and keeping what they returned."""

    def __init__(self, encoder: Encoder) -> None:
        self.encoder, self.seconds, self.outputs = encoder, 0.0, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.encoder, name)

    def encode(self, batch: Any) -> Features:
        start = time.perf_counter()
        out = self.encoder.encode(batch)
        self.seconds += time.perf_counter() - start
        self.outputs.append(out)
        return out


def measure(
    role: str,
    name: str,
    options: dict[str, Any],
    inputs: dict[str, Any],
    cfg: CachePerfConfig,
    root: str,
    progress: bool = False,
) -> dict[str, Any]:
    """One row: build `name` with `options`, encode its modality's `inputs` into a cache under
    `root` and read them back `cfg.reads` times; unavailable (with the reason) if it cannot be
    built here."""
    label = name + (f" {options['arch']}" if "arch" in options else "")
    row: dict[str, Any] = {"role": role, "encoder": label, "name": name, "options": options}
    start = time.perf_counter()
    try:
        enc = encoders.create_encoder(name, seed=cfg.seed, **options)
    except Exception as exc:  # a missing package, an unknown architecture: say which, go on
        return {**row, "available": False, "reason": f"{type(exc).__name__}: {exc}"}
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    fingerprint = enc.fingerprint  # hashes every weight: a run reading the cache pays it too
    fingerprint_s = time.perf_counter() - start
    items = inputs[enc.modality]
    enc.encode(items[:1])  # untimed: first-call set-up (thread pools, kernels) is no encoder's rate
    cache, timed = FeatureCache(root), _TimedEncoder(enc)
    what = f"{len(items)} {'frames' if enc.modality == 'image' else 'sentences'}"
    miss = cache.features(timed, items, batch_size=cfg.batch_size, progress=progress, label=what)
    if miss.hit:
        raise ValueError(f"perf cache: {miss.path} was cached already; give an empty root")
    read_s = []
    for _ in range(cfg.reads):
        start = time.perf_counter()
        hit = cache.features(enc, items, batch_size=cfg.batch_size, progress=False)
        for arr in (hit.pooled, hit.tokens, hit.mask):
            if arr is not None:
                np.asarray(arr).sum()  # touch every page
        read_s.append(time.perf_counter() - start)
    read = statistics.median(read_s)
    return {
        **row,
        "available": True,
        "modality": enc.modality,
        "unit": "frames/s" if enc.modality == "image" else "sentences/s",
        "weights": enc.weights,
        "fingerprint": fingerprint[:16],
        "params_m": sum(p.numel() for p in enc.parameters()) / 1e6,
        "items": len(items),
        "build_s": build_s,
        "fingerprint_s": fingerprint_s,
        "encode_s": timed.seconds,
        "read_s": read,
        "encode_per_s": len(items) / timed.seconds,
        "cached_per_s": len(items) / read,
        "speedup": timed.seconds / read,
        "feature_mb": sum(f.stat().st_size for f in hit.path.glob("*.npy")) / 2**20,
        "same_features": same_features(timed.outputs, hit, cfg.batch_size),
        "path": str(hit.path),
    }


def same_features(outputs: list[Features], hit: CachedFeatures, batch_size: int) -> bool:
    """True when the cached arrays hold exactly the batches' features, in order (text tokens and
    masks padded with zeros to the longest batch, as the cache stores them)."""
    for i, out in enumerate(outputs):
        rows = slice(i * batch_size, i * batch_size + len(out.pooled))
        for got, want in ((hit.pooled, out.pooled), (hit.tokens, out.tokens), (hit.mask, out.mask)):
            if (got is None) != (want is None):
                return False
            if want is None:
                continue
            want = (want.float() if want.is_floating_point() else want).cpu().numpy()
            got = np.asarray(got[rows])
            # Axis 1 of text tokens and masks is padded to the longest batch (pooled: no-op).
            length = want.shape[1]
            if not np.array_equal(got[:, :length], want) or np.any(got[:, length:]):
                return False
    return sum(len(out.pooled) for out in outputs) == len(hit.pooled)


def run(cfg: CachePerfConfig = CachePerfConfig(), progress: bool = True) -> dict[str, Any]:
    """Measure every encoder of `cfg.encoders`; a JSON-ready dict with one row per encoder."""
    if cfg.root is not None and os.path.isdir(cfg.root) and os.listdir(cfg.root):
        raise ValueError(f"perf cache: root {cfg.root!r} is not empty; give an empty folder")
    inputs = {
        "text": sentences(cfg.sentences),
        "image": frames(cfg.frames, size=cfg.image_size),
    }
    specs = encoder_specs(cfg.encoders)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = cfg.root or tmp
        # The progress is the cache's own bar per encoder ("featurising 16 frames with
        # clip-image"): a ViT-L/14 takes a while per batch, not per encoder.
        for role, name, options in specs:
            rows.append(measure(role, name, options, inputs, cfg, root, progress))
            gc.collect()  # a ViT-L/14 CLIP is 1.7 GB: let it go before the next one is built
    return {
        "suite": "cache",
        "config": asdict(cfg),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rows": rows,
    }


def format_table(result: dict[str, Any]) -> str:
    cfg = result["config"]
    which = (
        "the paper's architectures with random weights"
        if cfg["encoders"] == "paper"
        else "the tiny encoders"
    )
    lines = [
        f"feature cache, {which}: {cfg['frames']} frames of {cfg['image_size']}x"
        f"{cfg['image_size']} or {cfg['sentences']} instructions, batch {cfg['batch_size']}, "
        f"on cpu ({result['threads']} threads), torch {result['torch']}",
        f"encoded: the encode calls, once; cached: open, verify and read, median of "
        f"{cfg['reads']}; build + hash: paid once per run, with or without the cache",
        "",
        f"{'encoder':<26} {'params':>7} {'build+hash':>10} {'unit':<12} {'encoded':>8} "
        f"{'cached':>8} {'speed-up':>9} {'MB':>6} {'same':>5}",
    ]
    for r in result["rows"]:
        if not r["available"]:
            lines.append(f"{r['encoder']:<26} unavailable: {r['reason']}")
            continue
        setup = f"{r['build_s'] + r['fingerprint_s']:.1f} s"
        params = f"{r['params_m']:.1f}M" if r["params_m"] >= 1 else f"{r['params_m'] * 1e3:.0f}k"
        lines.append(
            f"{r['encoder']:<26} {params:>7} {setup:>10} {r['unit']:<12} "
            f"{r['encode_per_s']:>8.2f} {r['cached_per_s']:>8.0f} {r['speedup']:>8.0f}x "
            f"{r['feature_mb']:>6.1f} {'yes' if r['same_features'] else 'NO':>5}"
        )
    if cfg["encoders"] == "paper":
        lines.append(
            "DeBERTa's vocabulary is encoders.deberta's, trained on the task's words (no "
            "sentencepiece file offline): a smaller embedding table, the release's 12 layers"
        )
    return "\n".join(lines)
