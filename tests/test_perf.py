"""`dialmat perf mat` and `dialmat perf cache` at their quick sizes, through the real code.

Speed is never asserted (these machines are shared); what is: every method's row is there with
the passes its schedule runs, the figures are finite, and the cached features are the encoded
ones.
"""

import dataclasses
import math
import re

import numpy as np
import pytest

import encoders
import mat
from benchmarks.perf import cache
from benchmarks.perf.encoders import frames, sentences
from benchmarks.perf.summary import format_summary, summary_rows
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
    times = result["seconds_per_round"]
    for name, r in rows.items():
        # Every forward's graph is differentiated once: the ascent passes each by their own
        # backward, SMART's probe by a gradient for delta alone, SMART's clean and final
        # forwards and R3F's two by one backward call through both.
        assert (r["forward"], r["backward"]) == (FORWARDS[name], FORWARDS[name]), name
        assert len(times[name]) == result["config"]["rounds"], name
        assert math.isfinite(r["ms_per_step"]) and r["ms_per_step"] > 0, name
        assert math.isfinite(r["ratio"]) and r["ratio"] > 0, name
        # Each figure from the recorded rounds: the median step, and the median over rounds of
        # that round's ratio to the clean step, whose bootstrap interval (medians of resamples)
        # lies within the rounds' own ratios.
        assert r["ms_per_step"] == pytest.approx(1e3 * np.median(times[name])), name
        ratios = np.array(times[name]) / np.array(times["clean"])
        assert r["ratio"] == pytest.approx(np.median(ratios)), name
        low, high = r["ratio_ci95"]
        assert ratios.min() <= low <= r["ratio"] <= high <= ratios.max(), name
        assert r["peak_mb"] is not None and r["peak_mb"] >= 0, name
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
    # The summary has a time ratio for every mode but clean: MAT's three by their modes.
    timed = [m for m, _, of in summary_rows({"mat": result}) if of == "time"]
    mat_modes = ["free", "ascent K=2", "ascent K=3"]
    others = ["freelb", "pgd", "random", "fgm", "smart", "r3f", "neftune"]
    names = [f"MAT {m}" for m in mat_modes] + others
    assert sorted(timed) == sorted(f"{n} step over a clean step" for n in names)


def test_the_summary_names_each_ratio_and_shows_it_to_two_places():
    """summary_rows and format_summary on rows made by hand: the clean row has no ratio of its
    own, MAT's modes are named as the performance guide cites them, an unavailable encoder has
    no ratio, and each suite's ratios come in the suites' order."""
    results = {
        "mat": {
            "rows": [
                {"mode": "clean", "method": None, "ratio": 1.0, "memory_ratio": 1.0},
                {"mode": "ascent K=3", "method": "moment", "ratio": 2.5, "memory_ratio": None},
                {"mode": "smart", "method": "smart", "ratio": 3.125, "memory_ratio": 1.5},
            ]
        },
        "cache": {
            "rows": [
                {"available": False, "encoder": "clip-image ViT-Q-99"},
                {
                    "available": True,
                    "encoder": "resnet resnet50",
                    "weights": "random",
                    "speedup": 40.0,
                },
                {
                    "available": True,
                    "encoder": "clip-text ViT-L-14",
                    "weights": "pretrained",
                    "speedup": 7.0,
                },
            ]
        },
        "tasks": {"record_over_bot": 0.9, "generate_over_bot": 0.8, "vector_over_single": 3.0},
    }
    assert summary_rows(results) == [
        ("MAT ascent K=3 step over a clean step", 2.5, "time"),
        ("smart step over a clean step", 3.125, "time"),
        ("smart peak memory over clean", 1.5, "memory"),
        ("resnet resnet50 (random weights): cached features over encoding", 40.0, "speed"),
        ("clip-text ViT-L-14: cached features over encoding", 7.0, "speed"),
        ("dialgrid recorder over the bare BabyAI bot", 0.9, "speed"),
        ("dialgrid generation over the bare bot", 0.8, "speed"),
        ("VectorEnv over one env (steps/s)", 3.0, "speed"),
    ]
    lines = format_summary(results).splitlines()
    assert lines[3:5] == [
        "| MAT ascent K=3 step over a clean step | 2.50 | time |",
        "| smart step over a clean step | 3.12 | time |",  # 3.125 to two places, half to even
    ]
    assert len(lines) == 3 + 8


def test_perf_cache_reads_back_exactly_what_an_independent_encode_gives(tmp_path):
    cfg = cache.CachePerfConfig(
        encoders="tiny", frames=5, sentences=6, batch_size=4, reads=1, root=str(tmp_path)
    )
    result = cache.run(cfg, progress=False)
    rows = {r["name"]: r for r in result["rows"]}
    assert set(rows) == {"tiny-clip-text", "tiny-deberta", "tiny-clip-image", "tiny-resnet"}
    inputs = {"text": sentences(6), "image": frames(5, size=224)}
    units = {"text": "sentences/s", "image": "frames/s"}
    modality = {"tiny-clip-text": "text", "tiny-deberta": "text"}  # by hand: the rest see frames
    table = cache.format_table(result).splitlines()
    for name, r in rows.items():
        assert r["available"] and r["same_features"], name
        # The config's 6 sentences or 5 frames, each encoded once (the rates are measured: no
        # figure of them is known here to assert).
        kind = modality.get(name, "image")
        assert (r["modality"], r["items"]) == (kind, 6 if kind == "text" else 5), name
        # The table a person reads, parsed back: the row's unit, its rates and its verdict.
        cells = rf" +\S+ +[\d.]+ s +{units[kind]} +([\d.]+) +(\d+) +(\d+)x +[\d.]+ +(\w+)$"
        found = [
            m.groups() for line in table if (m := re.match(re.escape(r["encoder"]) + cells, line))
        ]
        assert len(found) == 1, (name, table)
        ((encoded, cached, speedup, same),) = found
        assert float(encoded) == pytest.approx(r["encode_per_s"], abs=0.005), name
        assert int(cached) == pytest.approx(r["cached_per_s"], abs=0.5), name
        assert int(speedup) == pytest.approx(r["speedup"], abs=0.5), name
        assert same == "yes", name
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
        # Its rates are measured, with no figure known here to hold them to (the tiny suite's
        # test checks the printed table against them).
        assert r["same_features"], name
