"""The `dialmat` command line, run as a user runs it: in a subprocess."""

import argparse
import importlib.util
import re
from importlib import metadata

import pytest
from clirun import dialmat

from encoders.minilm import PACKAGE


def test_version_and_help():
    assert (
        dialmat("--version", check=True).stdout.strip() == f"dialmat {metadata.version('dialmat')}"
    )
    out = dialmat("--help", check=True).stdout
    assert "perf" in out and "examples:" in out


@pytest.mark.slow
def test_perf_prints_every_suites_table_and_writes_the_json(perf_quick):
    out, r = perf_quick.stdout, perf_quick.results
    assert set(r) == {"mat", "encoders", "cache", "tasks", "policies", "robust", "summary"}
    assert out.rstrip().endswith("wrote " + str(perf_quick.path))
    for header in (
        "Adversarial training overhead",
        "featurisation:",
        "feature cache, the paper",
        "dialgrid:",
        "policy (dialmat):",
        "Robust accuracy",
        "summary: every ratio",
    ):
        assert header in out, header  # fmt: skip
    rows = {row["mode"]: row for row in r["mat"]["rows"]}
    assert list(rows)[:4] == ["clean", "free", "ascent K=2", "ascent K=3"]
    for row in rows.values():  # the table's line of each method and schedule: the JSON's figures
        start = rf"^{re.escape(row['method'] or '-')}\s+{re.escape(row['schedule'])}\s"
        (line,) = re.findall(start + ".*", out, re.M)
        assert f"{row['ms_per_step']:.2f}" in line and f"{row['ratio']:.2f}" in line, line
    assert rows["ascent K=3"]["target"] == pytest.approx(3.15)


@pytest.mark.slow
def test_perf_encoders_reports_every_tiny_encoder_and_minilm(perf_quick):
    result = perf_quick.results["encoders"]
    rows = {r["encoder"]: r for r in result["rows"]}
    real = importlib.util.find_spec(PACKAGE) is not None  # the extra installed: real weights
    tiny = {"tiny-clip-image", "tiny-clip-text", "tiny-deberta", "tiny-resnet"}
    assert set(rows) == tiny | {"minilm" if real else "minilm (random)"}
    # SMOKE's 64 items in one batch (the default 64), encoded once (the rates are measured: no
    # figure of them is known here to assert)
    assert (result["items"], result["batch_size"], result["repeats"]) == (64, 64, 1)
    # The table a person reads, parsed back: its sizes, and each row's unit, rates and speed-up
    header, table = perf_quick.stdout.split("featurisation: ")[1].split("\n\n")[:2]
    assert header.startswith("64 items") and "batch 64, median of 1;" in header, header
    assert len(table.splitlines()) == 1 + len(rows), table  # the column names, a line per row
    images = {"tiny-clip-image", "tiny-resnet"}  # by hand: the rest read sentences
    for name, r in rows.items():
        unit = "frames/s" if name in images else "sentences/s"
        assert (r["modality"], r["unit"]) == ("image" if name in images else "text", unit), name
        cells = rf"^{re.escape(name)} +{unit} +(\d+) +(\d+) +([\d.]+)x$"
        ((encoded, cached, speedup),) = re.findall(cells, table, re.M)
        assert float(encoded) == pytest.approx(r["encode_per_s"], abs=0.5), name
        assert float(cached) == pytest.approx(r["cached_per_s"], abs=0.5), name
        assert float(speedup) == pytest.approx(r["speedup"], abs=0.05), name
        # the speed-up column: the cached rate over the encoded one beside it (the code divides
        # the two times instead)
        assert r["speedup"] == pytest.approx(r["cached_per_s"] / r["encode_per_s"])


@pytest.mark.slow
def test_perf_policies_reports_both_pairs(perf_quick):
    r = perf_quick.results["policies"]
    # SMOKE's 3 batches of 8 samples, and its 4 episodes, 4 at once
    assert (r["batches"], r["batch_size"], r["episodes"], r["envs"]) == (3, 8, 4, 4)
    cached, live = r["cached_samples_per_s"], r["live_samples_per_s"]
    batched, single = r["batched_steps_per_s"], r["single_steps_per_s"]
    assert r["cached_over_live"] == pytest.approx(cached / live)
    assert batched > 0 and single > 0  # the episodes took steps
    assert r["batched_over_single"] == pytest.approx(batched / single)
    assert r["same_steps"]  # batching changes the speed, never the episodes
    # The table a person reads, parsed back: its sizes, and each pair's rates and ratio
    header, table = perf_quick.stdout.split("policy (dialmat): ")[1].split("\n", 1)
    assert header.endswith("demos, batches of 8; evaluation of 4 episodes"), header
    rows = re.findall(r"^\| (.+) \| (\d+) (\w+/s) \| ([\d.]+) \|$", table.split("\n\n")[0], re.M)
    expected = {  # row: (its rate, unit, ratio to its pair's first row), from the JSON
        "training, features re-encoded every batch": (live, "samples/s", 1),
        "training, features from the cache": (cached, "samples/s", r["cached_over_live"]),
        "evaluation, one episode at a time": (single, "steps/s", 1),
        "evaluation, 4 episodes at once": (batched, "steps/s", r["batched_over_single"]),
    }
    assert [row[0] for row in rows] == list(expected), table
    for what, printed_rate, printed_unit, printed_ratio in rows:
        rate, unit, ratio = expected[what]
        assert float(printed_rate) == pytest.approx(rate, abs=0.5) and printed_unit == unit, what
        assert float(printed_ratio) == pytest.approx(ratio, abs=0.005), what


@pytest.mark.slow
def test_perf_all_prints_one_table_of_every_ratio(perf_quick):
    r = perf_quick.results
    summary = {row["measurement"]: row["ratio"] for row in r["summary"]}
    k2 = next(row for row in r["mat"]["rows"] if row["mode"] == "ascent K=2")
    assert summary["MAT ascent K=2 step over a clean step"] == k2["ratio"]
    assert summary["dialgrid generation over the bare bot"] == r["tasks"]["generate_over_bot"]
    assert summary["training from the cache over re-encoding"] == r["policies"]["cached_over_live"]
    assert summary["batched evaluation over one at a time"] == r["policies"]["batched_over_single"]
    # one line per encoder the suites measured, whichever they were
    encoders = {m for m in summary if m.endswith(": cache read over encoding")}
    assert encoders == {f"{e['encoder']}: cache read over encoding" for e in r["encoders"]["rows"]}
    cached = {m for m in summary if m.endswith("(random weights): cached features over encoding")}
    assert cached == {
        f"{c['encoder']} (random weights): cached features over encoding"
        for c in r["cache"]["rows"]
        if c["available"]
    }
    # the printed table holds the same rows, each ratio to two decimals
    printed = perf_quick.stdout.split("summary: every ratio of this run\n")[1]
    for measurement, ratio in summary.items():
        assert f"| {measurement} | {ratio:.2f} |" in printed, measurement


def test_perturbations_command_lists_every_method_and_its_options():
    out = dialmat("perturbations", check=True).stdout
    for name, schedule in (("freelb", "ascent"), ("smart", "smart"), ("neftune", "noise")):
        assert re.search(rf"^{name}\s+{schedule}\s+mat\s", out, re.M), out
    verbose = dialmat("perturbations", "r3f", "-v", check=True).stdout
    assert "eps = 1e-05" in verbose and "weight = 1.0" in verbose and "freelb" not in verbose
    assert "budget=1 sets: eps = 1, size = 'group'" in verbose  # R3F's budget map


def test_encoders_command_lists_modality_and_plugin():
    out = dialmat("encoders", "tiny-*", check=True).stdout
    assert "tiny-deberta" in out and "encoders.deberta" in out
    assert not any(line.startswith("clip-text") for line in out.splitlines())  # filtered out


def test_perf_rejects_bad_input():
    proc = dialmat("perf", "mat", "--rounds", "0")
    assert proc.returncode != 0 and "--rounds must be >= 1" in proc.stderr
    proc = dialmat("perf", "gpu-magic")
    assert proc.returncode != 0 and "invalid choice: 'gpu-magic'" in proc.stderr


def test_every_command_has_its_own_help_examples_and_option_help():
    from benchmarks.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    # `dialmat --help` lists every command with its line (not a count: a new command is welcome),
    # and each command its top-level examples run is one
    top = parser.format_help()
    commands = top.split("positional arguments:")[1].split("options:")[0]
    assert re.findall(r"^    (\w+)", commands, re.M) == list(sub.choices)
    examples = top.split("examples:")[1].splitlines()
    assert {x.split()[1] for x in examples if x.startswith("  dialmat ")} <= set(sub.choices)
    for name, command in sub.choices.items():
        text = command.format_help()
        assert command.description and "examples:" in text, name
        examples = [line for line in text.split("examples:")[1].splitlines() if line.strip()]
        runs = [line.split()[:2] for line in examples if not line.startswith(" " * 6)]
        assert runs and runs[0] == ["dialmat", name], (name, runs)  # its own, first
        assert all(r[0] in ("dialmat", "torchrun") for r in runs), (name, runs)
        for action in command._actions:
            assert action.help, (name, action.dest)  # every option says what it does
