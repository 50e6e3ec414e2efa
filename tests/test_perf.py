"""`dialmat perf mat` and `dialmat perf cache` at their quick sizes, through the real code.

Speed is never asserted (these machines are shared); what is: every method's row is there with
the passes its schedule runs, the figures are finite, and the cached features are the encoded
ones.
"""

import dataclasses
import math
import time

import numpy as np
import pytest

import encoders
import mat
from benchmarks.perf import cache
from benchmarks.perf.encoders import frames, sentences
from benchmarks.perf.summary import summary_rows
from encoders.cache import FeatureCache

BUILTINS = {"moment", "freelb", "pgd", "fgm", "random", "smart", "r3f", "neftune"}
# Forwards per step, from each schedule's definition (mat.trainer's docstring), by hand:
FORWARDS = {
    "clean": 1,  # one forward, one backward
    "free": 1,  # MAT free mode: one pass with the carried delta
    "ascent K=2": 2,  # clean pass + one perturbed pass
    "ascent K=3": 3,
    "freelb": 3,  # ascent, K = 3 by default (FreeLB's pass 0 carries its random start)
    "pgd": 3,
    "random": 3,
    "fgm": 2,  # FGM's K is 2: clean, then one step of length eps
    "smart": 3,  # clean + ascent_steps (1) probe + final perturbed forward
    "r3f": 2,  # clean + noised
    "neftune": 1,  # one noised pass
}


@pytest.mark.slow
def test_perf_mat_quick_has_every_builtin_method_with_its_schedules_passes(perf_quick):
    result = perf_quick.results["mat"]  # one thread: tiny steps on a shared machine
    rows = {r["mode"]: r for r in result["rows"]}
    registry = {n for n in mat.list_perturbations() if mat.get_method(n).source == "mat"}
    assert registry == BUILTINS  # a new built-in needs its expected passes here
    assert {r["method"] for r in rows.values()} == BUILTINS | {None}
    assert list(rows)[:4] == ["clean", "free", "ascent K=2", "ascent K=3"]
    assert set(rows) == set(FORWARDS)
    for name, r in rows.items():
        # Every forward's graph is differentiated once: the ascent passes each by their own
        # backward, SMART's probe by a gradient for delta alone, SMART's clean and final
        # forwards and R3F's two by one backward call through both.
        assert (r["forward"], r["backward"]) == (FORWARDS[name], FORWARDS[name]), name
        assert math.isfinite(r["ms_per_step"]) and r["ms_per_step"] > 0, name
        assert math.isfinite(r["ratio"]) and r["ratio"] > 0, name
        low, high = r["ratio_ci95"]
        assert low <= r["ratio"] <= high, name
        assert r["peak_mb"] is not None and r["peak_mb"] >= 0, name
    assert rows["clean"]["ratio"] == pytest.approx(1.0)
    assert [rows[n]["schedule"] for n in ("free", "fgm", "smart", "r3f", "neftune")] == [
        "free",
        "ascent K=2",
        "smart, 1 probe",
        "r3f",
        "noise",
    ]
    # The targets stay on MAT's three modes only.
    assert rows["free"]["target"] == pytest.approx(1.10)
    assert rows["ascent K=3"]["target"] == pytest.approx(3.15)
    assert all(rows[n]["target"] is None and rows[n]["met"] is None for n in BUILTINS - {"moment"})
    summary = dict((m, ratio) for m, ratio, _ in summary_rows({"mat": result}))
    assert summary["MAT ascent K=3 step over a clean step"] == rows["ascent K=3"]["ratio"]
    assert summary["smart step over a clean step"] == rows["smart"]["ratio"]
    assert summary["neftune peak memory over clean"] == rows["neftune"]["memory_ratio"]


def test_perf_cache_reads_back_exactly_what_an_independent_encode_gives(tmp_path):
    cfg = cache.CachePerfConfig(
        encoders="tiny", frames=5, sentences=6, batch_size=4, reads=1, root=str(tmp_path)
    )
    start = time.perf_counter()
    result = cache.run(cfg, progress=False)
    wall_s = time.perf_counter() - start  # the test's own clock around the whole run
    rows = {r["name"]: r for r in result["rows"]}
    assert set(rows) == {"tiny-clip-text", "tiny-deberta", "tiny-clip-image", "tiny-resnet"}
    inputs = {"text": sentences(6), "image": frames(5, size=224)}
    for name, r in rows.items():
        assert r["available"] and r["same_features"], name
        # The rates are the config's 6 sentences or 5 frames over the times measured, and those
        # are seconds of this run: every one of them together fits in its wall time.
        count = 6 if r["modality"] == "text" else 5
        assert r["items"] == count and r["encode_s"] > 0 and r["read_s"] > 0, name
        assert r["encode_per_s"] == pytest.approx(count / r["encode_s"]), name
        assert r["cached_per_s"] == pytest.approx(count / r["read_s"]), name
        assert r["speedup"] == pytest.approx(r["encode_s"] / r["read_s"]), name
    spent = sum(
        r["build_s"] + r["fingerprint_s"] + r["encode_s"] + r["read_s"] for r in rows.values()
    )
    assert spent < wall_s
    for name, r in rows.items():
        # Built again here, the encoder finds the suite's entry and encodes nothing...
        enc = encoders.create_encoder(name, **r["options"])
        items = inputs[enc.modality]
        hit = FeatureCache(tmp_path).features(enc, items, batch_size=4, progress=False)
        assert hit.hit and str(hit.path) == r["path"]
        # ... and what it reads is what this encoder gives, batch by batch (the cache pads text
        # to the longest batch with zeros).
        for start in range(0, len(items), 4):
            out = enc.encode(items[start : start + 4])
            part = slice(start, start + len(out.pooled))
            np.testing.assert_array_equal(hit.pooled[part], out.pooled.numpy())
            length = out.tokens.shape[1]
            np.testing.assert_array_equal(hit.tokens[part, :length], out.tokens.numpy())
            assert not np.any(hit.tokens[part, length:])
            if out.mask is not None:
                np.testing.assert_array_equal(hit.mask[part, :length], out.mask.numpy())
    summary = {m: ratio for m, ratio, _ in summary_rows({"cache": result})}
    assert summary["tiny-resnet (random weights): cached features over encoding"] == pytest.approx(
        rows["tiny-resnet"]["speedup"]
    )


def test_perf_cache_reports_an_encoder_it_cannot_build_as_unavailable(tmp_path):
    cfg = cache.CachePerfConfig(encoders="tiny", frames=1, sentences=1, reads=1)
    inputs = {"text": sentences(1), "image": frames(1)}
    row = cache.measure("clip-image", "clip-image", {"arch": "ViT-Q-99"}, inputs, cfg, tmp_path)
    assert not row["available"] and "ViT-Q-99" in row["reason"]
    assert row["encoder"] == "clip-image ViT-Q-99"
    result = {"config": dataclasses.asdict(cfg), "threads": 1, "torch": "-", "rows": [row]}
    assert "clip-image ViT-Q-99" in cache.format_table(result) and "unavailable" in (
        cache.format_table(result)
    )
    assert summary_rows({"cache": result}) == []  # no ratio to report
    (tmp_path / "old").mkdir()
    with pytest.raises(ValueError, match="not empty"):
        cache.run(cache.CachePerfConfig(encoders="tiny", root=str(tmp_path)), progress=False)
    with pytest.raises(ValueError, match="valid: paper, tiny"):
        cache.CachePerfConfig(encoders="huge")


@pytest.mark.slow
def test_perf_cache_quick_builds_the_papers_architectures_offline(perf_quick):
    result = perf_quick.results["cache"]
    rows = {r["encoder"]: r for r in result["rows"]}
    assert list(rows) == [
        "clip-text ViT-L-14",
        "deberta deberta-v3-base",
        "clip-image ViT-L-14",
        "resnet resnet50",
    ]
    # Parameter counts known from the releases: ViT-L/14's towers (open_clip's table: 304M
    # image, 124M text), ResNet-50 without its 2.05M-parameter classifier (25.6M - 2.05M);
    # DeBERTa-v3-base's 86M backbone (its 98M embedding table of 128k tokens is the part a
    # random build leaves small).
    expected = {
        "clip-image ViT-L-14": 304.0,
        "clip-text ViT-L-14": 123.7,
        "resnet resnet50": 23.5,
        "deberta deberta-v3-base": 85.5,
    }
    for name, r in rows.items():
        assert r["available"] and r["weights"] == "random", name
        assert r["params_m"] == pytest.approx(expected[name], abs=1.0), name
        assert r["same_features"] and r["encode_per_s"] > 0 and r["cached_per_s"] > 0, name
