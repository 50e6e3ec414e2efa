"""The `dialmat` command line, run as a user runs it: in a subprocess."""

import argparse
import importlib.util
import json
import re
import subprocess
import sys
from importlib import metadata

import pytest

from encoders.minilm import PACKAGE


def dialmat(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", *args], capture_output=True, text=True, timeout=300
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_version_and_help():
    assert dialmat("--version").stdout.strip() == f"dialmat {metadata.version('dialmat')}"
    out = dialmat("--help").stdout
    assert "perf" in out and "examples:" in out


def test_perf_mat_reports_every_mode(tmp_path):
    path = tmp_path / "perf.json"
    proc = dialmat("perf", "mat", "--quick", "--json", str(path))
    assert "ascent K=3" in proc.stdout and "x clean" in proc.stdout
    result = json.loads(path.read_text())["mat"]
    rows = {r["mode"]: r for r in result["rows"]}
    assert list(rows)[:4] == ["clean", "free", "ascent K=2", "ascent K=3"]
    assert [r["forward"] for r in list(rows.values())[:4]] == [1, 1, 2, 3]
    assert set(rows) >= {"freelb", "pgd", "fgm", "random", "smart", "r3f", "neftune"}
    assert rows["clean"]["ratio"] == pytest.approx(1.0)
    for r in rows.values():
        assert r["ms_per_step"] > 0 and r["peak_mb"] is not None
        assert r["ratio"] > 0
    assert rows["ascent K=3"]["target"] == pytest.approx(3.15)


def test_perf_encoders_reports_every_tiny_encoder_and_minilm():
    result = json.loads(dialmat("perf", "encoders", "--quick", "--json", "-").stdout)["encoders"]
    rows = {r["encoder"]: r for r in result["rows"]}
    real = importlib.util.find_spec(PACKAGE) is not None  # the extra installed: real weights
    assert rows["minilm" if real else "minilm (random)"]["unit"] == "sentences/s"
    tiny = {"tiny-clip-image", "tiny-clip-text", "tiny-deberta", "tiny-resnet"}
    assert set(rows) - {"minilm", "minilm (random)"} == tiny
    for r in rows.values():
        assert r["encode_per_s"] > 0 and r["cached_per_s"] > 0
        assert r["speedup"] == pytest.approx(r["cached_per_s"] / r["encode_per_s"])
        assert r["unit"] == ("frames/s" if r["modality"] == "image" else "sentences/s")


def test_perf_policies_reports_both_pairs():
    r = json.loads(dialmat("perf", "policies", "--quick", "--json", "-").stdout)["policies"]
    assert r["cached_samples_per_s"] > 0 and r["live_samples_per_s"] > 0
    assert r["cached_over_live"] == pytest.approx(
        r["cached_samples_per_s"] / r["live_samples_per_s"]
    )
    assert r["batched_steps_per_s"] > 0 and r["single_steps_per_s"] > 0
    assert r["same_steps"]  # batching changes the speed, never the episodes


def test_perf_all_prints_one_table_of_every_ratio():
    r = json.loads(dialmat("perf", "--quick", "--no-memory", "--json", "-").stdout)
    summary = {row["measurement"]: row["ratio"] for row in r["summary"]}
    k2 = next(row for row in r["mat"]["rows"] if row["mode"] == "ascent K=2")
    assert summary["MAT ascent K=2 step over a clean step"] == k2["ratio"]
    assert summary["dialgrid generation over the bare bot"] == r["tasks"]["generate_over_bot"]
    assert summary["training from the cache over re-encoding"] == r["policies"]["cached_over_live"]
    assert summary["batched evaluation over one at a time"] == r["policies"]["batched_over_single"]
    assert sum("cache read over encoding" in m for m in summary) == 5  # the tiny ones, MiniLM
    assert sum("(random weights): cached features over encoding" in m for m in summary) == 4


def test_perturbations_command_lists_every_method_and_its_options():
    out = dialmat("perturbations").stdout
    for name, schedule in (("freelb", "ascent"), ("smart", "smart"), ("neftune", "noise")):
        assert re.search(rf"^{name}\s+{schedule}\s+mat\s", out, re.M), out
    verbose = dialmat("perturbations", "r3f", "-v").stdout
    assert "eps = 1e-05" in verbose and "weight = 1.0" in verbose and "freelb" not in verbose
    assert "budget=1 sets: eps = 1, size = 'group'" in verbose  # R3F's budget map


def test_encoders_command_lists_modality_and_plugin():
    out = dialmat("encoders", "tiny-*").stdout
    assert "tiny-deberta" in out and "encoders.deberta" in out
    assert not any(line.startswith("clip-text") for line in out.splitlines())  # filtered out


def test_perf_rejects_bad_input():
    proc = dialmat("perf", "mat", "--rounds", "0", check=False)
    assert proc.returncode != 0 and "--rounds must be >= 1" in proc.stderr
    proc = dialmat("perf", "gpu-magic", check=False)
    assert proc.returncode != 0 and "invalid choice: 'gpu-magic'" in proc.stderr


def test_every_command_has_its_own_help_examples_and_option_help():
    from benchmarks.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(sub.choices) == 11
    for name, command in sub.choices.items():
        text = command.format_help()
        assert command.description and "examples:" in text, name
        examples = [line for line in text.split("examples:")[1].splitlines() if line.strip()]
        runs = [line.split()[:2] for line in examples if not line.startswith(" " * 6)]
        assert runs and runs[0] == ["dialmat", name], (name, runs)  # its own, first
        assert all(r[0] in ("dialmat", "torchrun") for r in runs), (name, runs)
        for action in command._actions:
            assert action.help, (name, action.dest)  # every option says what it does
