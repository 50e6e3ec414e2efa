"""`dialmat perf hf` at its quick sizes, through the command line, and its two peers' fairness.

Speed is never asserted (these machines are shared). What is: every arm's row is there with the
schedule it runs, the ratios are the medians of the per-round ratios the JSON holds, the plain
FreeLB loop and the hook make the same parameter update (so the timing compares like with
like), and both NEFTune arms really add noise of the size NEFTune's definition gives.
"""

import json
import math
import tempfile
import warnings

import numpy as np
import pytest
import torch
from clirun import dialmat, refused

from benchmarks.perf import hf

# What each arm runs, from the methods' definitions (mat.trainer's docstring), by hand:
SCHEDULES = {
    "clean": ("Trainer", "clean"),
    "Trainer neftune": ("Trainer", "noise"),
    "plain freelb": ("PlainFreeLBTrainer", "ascent K=3"),
    "moment": ("AdversarialHFTrainer", "ascent K=3"),
    "random": ("AdversarialHFTrainer", "ascent K=3"),
    "freelb": ("AdversarialHFTrainer", "ascent K=3"),  # K=3 given, as the plain loop's
    "pgd": ("AdversarialHFTrainer", "ascent K=3"),
    "fgm": ("AdversarialHFTrainer", "ascent K=2"),
    "smart": ("AdversarialHFTrainer", "smart, 1 probe"),
    "r3f": ("AdversarialHFTrainer", "r3f"),
    "neftune": ("AdversarialHFTrainer", "noise"),
}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """`dialmat perf hf --quick --threads 1 --json PATH`: (its stdout, the JSON's hf result)."""
    path = tmp_path_factory.mktemp("perf-hf") / "perf.json"
    proc = dialmat("perf", "hf", "--quick", "--threads", "1", "--json", path, check=True)
    return proc.stdout, json.loads(path.read_text())["hf"]


@pytest.mark.slow
def test_every_arm_of_both_models_has_its_row_its_schedule_and_paired_ratios(quick):
    _, result = quick
    rounds = hf.SMOKE["rounds"]
    assert result["config"]["rounds"] == rounds and result["threads"] == 1
    assert set(result["models"]) == {"causal-lm", "bert"}
    for kind, m in result["models"].items():
        rows = {r["arm"]: r for r in m["rows"]}
        assert list(rows) == list(SCHEDULES), kind
        times = m["seconds_per_round"]
        for name, r in rows.items():
            assert (r["trainer"], r["schedule"]) == SCHEDULES[name], (kind, name)
            assert len(times[name]) == rounds and min(times[name]) > 0, (kind, name)
            # Each figure is the median over rounds of that round's ratio to the clean step.
            assert r["ms_per_step"] == pytest.approx(1e3 * np.median(times[name]))
            paired = np.median(np.array(times[name]) / np.array(times["clean"]))
            assert r["ratio"] == pytest.approx(paired), (kind, name)
            low, high = r["ratio_ci95"]
            assert low <= r["ratio"] <= high, (kind, name)
            assert r["peak_mb"] is not None and r["peak_mb"] >= 0, (kind, name)
        assert rows["clean"]["ratio"] == pytest.approx(1.0)
        peers = {(p["ours"], p["reference"]): p for p in m["peers"]}
        assert set(peers) == {("neftune", "Trainer neftune"), ("freelb", "plain freelb")}
        for (ours, theirs), p in peers.items():
            paired = np.median(np.array(times[ours]) / np.array(times[theirs]))
            assert p["ratio"] == pytest.approx(paired) and p["target"] == 1.02
            assert p["met"] == (p["ratio"] <= 1.02)
            if rows[theirs]["peak_mb"]:
                assert p["memory_ratio"] == pytest.approx(
                    rows[ours]["peak_mb"] / rows[theirs]["peak_mb"]
                )
        assert m["same_update"] is True, kind


@pytest.mark.slow
def test_both_neftune_arms_add_noise_of_neftunes_size(quick):
    _, result = quick
    cfg = hf.HFPerfConfig(**hf.SMOKE)
    for kind, m in result["models"].items():
        # U(-m, m), m = alpha / sqrt(L d), on each of a sample's real entries: its squared norm
        # is about (real L d) m^2 / 3 = alpha^2 (real share) / 3.
        mask = hf.batches(kind, cfg, 1)[0]["attention_mask"].float()
        expected = cfg.neftune_alpha * math.sqrt(float(mask.mean()) / 3)
        assert m["noise_expected"] == pytest.approx(expected)
        for arm, norm in m["noise_norm"].items():
            assert norm == pytest.approx(expected, rel=0.1), (kind, arm)


@pytest.mark.slow
def test_the_printed_table_holds_every_row_and_peer(quick):
    stdout, result = quick
    assert hf.format_table(result) in stdout
    for kind, m in result["models"].items():
        block = stdout.split(f"{kind}: ")[1]
        for r in m["rows"]:
            line = next(x for x in block.splitlines() if x.startswith(f"{r['arm']:<16} "))
            assert f"{r['ms_per_step']:.2f}" in line and f"{r['ratio']:.2f}" in line, line
        for p in m["peers"]:
            line = next(x for x in block.splitlines() if x.startswith(p["measurement"]))
            assert f"{p['ratio']:.2f}" in line and "<=1.02" in line, line
        assert "the same parameter update from both: yes" in block


@pytest.mark.slow
def test_perf_hf_rejects_bad_input():
    refused(dialmat("perf", "hf", "--rounds", "0"), "perf", "--rounds must be >= 1")
    refused(dialmat("perf", "hf", "--preset", "quick"), "perf", "launchers")


def _arms(kind: str, cfg: hf.HFPerfConfig, folder: str, *names: str) -> list[hf.Arm]:
    base = hf.tiny_model(kind, cfg)
    builds = dict(hf.ARMS)
    return [hf.Arm(name, builds[name], cfg, base, folder, 4) for name in names]


@pytest.mark.parametrize("kind", hf.MODELS)
@pytest.mark.parametrize("max_norm", [0.0, 0.05])  # unbounded, and a ball the steps reach
def test_the_plain_freelb_loop_makes_the_hooks_parameter_update(kind, max_norm):
    # Dropout off: the update is then a function of the weights, the batch and FreeLB's draws.
    freelb = (("adv_lr", 0.05), ("init_mag", 0.5), ("max_norm", max_norm))
    cfg = hf.HFPerfConfig(**{**hf.SMOKE, "freelb": freelb})
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="AdversarialHFTrainer: site")
        hook, plain, clean = _arms(kind, cfg, folder, "freelb", "plain freelb", "clean")
        for arm in (hook, plain, clean):
            for module in arm.model.modules():
                if isinstance(module, torch.nn.Dropout):
                    module.p = 0.0
        batch = hf.batches(kind, cfg, 1)[0]
        grads = []
        for arm in (hook, plain, clean):
            arm.backward(*arm.prepare(batch))
            grads.append([p.grad.clone() for p in arm.model.parameters()])
    for a, b, _ in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    # Not trivially equal: FreeLB's mean over K perturbed passes is not the clean gradient.
    assert any(not torch.allclose(a, c, rtol=1e-3, atol=1e-6) for a, _, c in zip(*grads))
    # The hook's last pass added a delta within the ball (FreeLB's random start, then steps).
    added = hook.trainer.last_stats.delta_norm["input_embeddings"]
    assert added > 0 and (max_norm == 0 or added <= max_norm * (1 + 1e-5))
