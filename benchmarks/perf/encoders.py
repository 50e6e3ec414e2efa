"""Featurisation throughput of each tiny encoder and of MiniLM, and reading cached features.

MiniLM (all-MiniLM-L6-v2, 22.7M parameters) runs with its real weights when the `pretrained`
extra is installed, and otherwise as "minilm (random)": random weights of the same layers with
a corpus tokenizer's small vocabulary (11M parameters; the layers, not the embedding lookup,
take the time).

Both on the same inputs in one run: the encoder over every item in batches, then the same
features read back from the feature cache (opened, checked and fully read into memory).
"""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np
import torch

import encoders
from encoders.cache import FeatureCache
from encoders.progress import progress_bar

WORDS = ("red", "green", "blue", "purple", "yellow", "grey")
OBJECTS = ("ball", "box", "key", "door")


def sentences(n: int) -> list[str]:
    return [
        f"go to the {WORDS[i % 6]} {OBJECTS[i % 4]} then pick up the {WORDS[(i // 6) % 6]} key"
        for i in range(n)
    ]


def frames(n: int, size: int = 56) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (n, size, size, 3), generator=g, dtype=torch.uint8)


def run(items: int = 512, batch_size: int = 64, repeats: int = 3, progress: bool = True) -> dict:
    inputs = {"text": sentences(items), "image": frames(items)}
    rows = []
    names = [*encoders.list_encoders("tiny-*"), "minilm"]
    for name in progress_bar(names, desc="perf encoders", unit="encoder", disable=not progress):
        enc = encoders.create_encoder(name, pretrained=name == "minilm" and _has_minilm())
        if name == "minilm":
            name = "minilm" if enc.weights != "random" else "minilm (random)"
        data = inputs[enc.modality]
        encode_s, read_s = [], []
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as root:
                cache = FeatureCache(root)
                start = time.perf_counter()
                for i in range(0, items, batch_size):
                    enc.encode(data[i : i + batch_size])
                encode_s.append(time.perf_counter() - start)
                cache.features(enc, data, batch_size=batch_size, progress=False)
                start = time.perf_counter()
                hit = cache.features(enc, data, batch_size=batch_size, progress=False)
                for arr in (hit.pooled, hit.tokens, hit.mask):
                    if arr is not None:
                        np.asarray(arr).sum()  # touch every page
                read_s.append(time.perf_counter() - start)
        e, r = statistics.median(encode_s), statistics.median(read_s)
        unit = "sentences/s" if enc.modality == "text" else "frames/s"
        rows.append(
            {
                "encoder": name,
                "modality": enc.modality,
                "unit": unit,
                "encode_per_s": items / e,
                "cached_per_s": items / r,
                "speedup": e / r,
            }
        )
    return {
        "suite": "encoders",
        "items": items,
        "batch_size": batch_size,
        "repeats": repeats,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rows": rows,
    }


def _has_minilm() -> bool:
    import importlib.util

    from encoders.minilm import PACKAGE

    return importlib.util.find_spec(PACKAGE) is not None


def format_table(result: dict) -> str:
    lines = [
        f"featurisation: {result['items']} items (56x56 frames or short instructions), batch "
        f"{result['batch_size']}, median of {result['repeats']}; cached = open, verify and read",
        "",
        f"{'encoder':<16} {'unit':<12} {'encoder':>10} {'cached':>12} {'speed-up':>9}",
    ]
    for r in result["rows"]:
        lines.append(
            f"{r['encoder']:<16} {r['unit']:<12} {r['encode_per_s']:>10.0f} "
            f"{r['cached_per_s']:>12.0f} {r['speedup']:>8.1f}x"
        )
    return "\n".join(lines)
