"""Robust accuracy in the benchmark: the performer's teacher-forced action accuracy on expert demos
under L2 PGD (policies.robust), in every evaluation file, results.json, its compact form, the
tables, the CSV and the paired comparisons."""

import json
import struct

import numpy as np
import pytest
import torch

import mat
from benchmarks.cli import main
from benchmarks.kinds.embodied.evaluate import eval_file, eval_run
from benchmarks.results import plots, report, store
from benchmarks.stats import paired
from benchmarks.stats.metrics import robust_summary
from policies.batch import choose_answers
from policies.config import MAT_SITES
from policies.robust import demo_robustness, site_sets
from policies.train import make_batch, validation_generator

RADII = (0.01, 0.1, 100.0)


def _one_by_one(performer, demos, source, sites, radii, steps):
    """The second route: each demo alone in its batch, attacked by mat.attack directly."""
    answers = choose_answers(demos, 0.5, validation_generator(0))
    model, out = performer.model, []
    for i in range(len(demos)):
        inputs, actions, _ = make_batch(demos, source, [i], [answers[i]], performer)
        masks = model.site_masks(inputs)
        result = mat.attack.robust_accuracy(
            lambda inputs=inputs: model(inputs)[0],
            actions,
            {s: model.sites()[s] for s in sites},
            [0.0, *radii],
            steps=steps,
            radius="relative",
            masks={s: masks[s] for s in sites},
        )
        out.append([int(r.sum()) for r in result.robust])
    return out


def test_each_demo_is_counted_as_if_it_were_attacked_alone(make_performer, tiny_demos):
    """Batched by length, the counts are those of each demo attacked on its own: clean right
    steps, and steps right after every iterate; the clean point bounds them all, and at 100 r
    the attack flips steps that were right."""
    _, _, valid, _ = tiny_demos
    performer, _, vtables = make_performer("dialmat-mat-action")
    performer.model.eval()
    sets = site_sets(performer.spec.config.mat.sites)
    assert sets == {"all": MAT_SITES, "mat": ("act",)}
    found = demo_robustness(performer, valid, vtables, sets, RADII, steps=3, batch_size=3)
    assert [d.key for d in found] == [d.key for d in valid]
    for name, sites in sets.items():
        alone = _one_by_one(performer, valid, vtables, sites, RADII, 3)
        assert [[d.clean, *d.robust[name]] for d in found] == alone
    assert [d.steps for d in found] == [len(d.actions) for d in valid]
    assert all(d.clean >= max(d.robust["all"]) for d in found)
    clean = sum(d.clean for d in found)
    assert clean > 0 and sum(d.robust["all"][-1] for d in found) < clean


def test_the_measurement_leaves_the_model_as_it_found_it(make_performer, tiny_demos):
    _, _, valid, _ = tiny_demos
    performer, _, vtables = make_performer("dialmat")
    model = performer.model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    first = demo_robustness(performer, valid, vtables, site_sets(MAT_SITES), (0.1,), steps=2)
    assert model.training and all(m.training for m in model.modules())
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert torch.equal(torch.get_rng_state(), rng)
    again = demo_robustness(performer, valid, vtables, site_sets(MAT_SITES), (0.1,), steps=2)
    assert again == first  # deterministic
    with pytest.raises(ValueError, match="robust radii must be > 0"):
        demo_robustness(performer, valid, vtables, site_sets(()), (0.0, 0.1))
    with pytest.raises(ValueError, match=r"unknown attack sites \['emb'\]"):
        demo_robustness(performer, valid, vtables, {"x": ("emb",)}, (0.1,))


def _train(tiny_dataset, out, *sets):
    args = ["train", "--preset", "tiny", "--out", str(out), "--data", str(tiny_dataset)]
    args += ["--variant", "baseline", "--no-progress"]
    for item in sets:
        args += ["--set", item]
    assert main(args) == 0


def test_every_evaluation_file_has_each_demos_outcome(tiny_dataset, tmp_path, env):
    """The eval JSON holds one outcome per episode's expert demo, keyed and sized as the
    episode (its steps are the expert's), and a summary that is their mean; a file from before
    gains it without evaluating online again; `eval.robust_radii=[]` turns it off."""
    out = tmp_path / "run"
    _train(tiny_dataset, out)
    result = eval_run(out, "pseudo_test", "never", progress=False)
    block = result["robust"]
    assert block["attack"]["radii"] == [0.001, 0.003, 0.01, 0.03, 0.1]
    assert block["attack"]["sets"] == {"all": list(MAT_SITES)}  # a baseline has no MAT sites
    episodes, demos = result["episodes"], block["demos"]
    assert [d["key"] for d in demos] == [e["key"] for e in episodes]
    assert [d["steps"] for d in demos] == [e["expert_steps"] for e in episodes]
    fractions = [d["clean"] / d["steps"] for d in demos]
    assert result["summary"]["acc"] == pytest.approx(np.mean(fractions))
    last = [d["robust"]["all"][-1] / d["steps"] for d in demos]
    assert result["summary"]["rob@0.1"] == pytest.approx(np.mean(last))
    # an evaluation from before robust accuracy: it is added, the episodes kept as they were
    path = eval_file(out, "pseudo_test", "never")
    old = {k: v for k, v in result.items() if k != "robust"}
    old["summary"] = {k: v for k, v in result["summary"].items() if k not in robust_summary(block)}
    old["episodes"][0]["steps"] = 999  # a mark: an online evaluation would not keep it
    path.write_text(json.dumps(old))
    again = eval_run(out, "pseudo_test", "never", progress=False)
    assert again["episodes"][0]["steps"] == 999
    assert again["robust"] == block
    assert list(again["seconds"]) == ["robust"]  # its cost, kept apart from the summary
    assert json.loads(path.read_text())["summary"]["acc"] == result["summary"]["acc"]
    off = tmp_path / "off"
    _train(tiny_dataset, off, "eval.robust_radii=[]")
    plain = eval_run(off, "pseudo_test", "never", progress=False)
    assert "robust" not in plain and "acc" not in plain["summary"]


def _results(arms: dict[str, np.ndarray], radii=(0.01,)) -> dict:
    """A results.json whose arms are (seeds, demos) robust counts at one radius, 4 steps each;
    every run solves every episode in 2 steps, so SR and PWSR are the same for all arms."""
    runs = []
    for name, counts in arms.items():
        for seed, row in enumerate(counts):
            episodes = [
                {"key": f"t{k}:0", "success": True, "steps": 2, "expert_steps": 2,
                 "fails": 0, "questions": 0, "invalid_questions": 0}
                for k in range(len(row))
            ]  # fmt: skip
            block = {
                "attack": {"norm": "l2", "steps": 5, "radii": list(radii),
                           "sets": {"all": list(MAT_SITES)}},
                "demos": [
                    {"key": f"t{k}:0", "steps": 4, "clean": 4, "robust": {"all": [int(c)]}}
                    for k, c in enumerate(row)
                ],
            }  # fmt: skip
            summary = {"sr": 1.0, "pwsr": 1.0, "questions_per_episode": 0.0} | robust_summary(block)
            runs.append(
                {"variant": name, "seed": seed, "summary": summary, "episodes": episodes,
                 "robust": block}
            )  # fmt: skip
    variants = [{"name": n, "label": n.upper(), "paper": None} for n in arms]
    config = {"split": "pseudo_test", "preset": "tiny", "questioner": "never"}
    return {"config": config, "variants": variants, "runs": runs}


def test_arms_attacked_at_different_ladders_pair_at_the_radii_both_measured():
    """A budget sweep measures each point at its own radius and the reference at every radius:
    each radius is attacked afresh, so two ladders pair wherever both measured, and a radius
    one arm lacks is named, not paired."""
    a = np.array([[4, 2, 0], [4, 4, 0]])
    b = np.array([[2, 2, 0], [4, 0, 0]])
    results = _results({"a": a, "b": b})
    for run in results["runs"]:
        if run["variant"] == "b":  # b measured 0.1 r as well, where no demo step survived
            run["robust"]["attack"]["radii"] = [0.01, 0.1]
            for demo in run["robust"]["demos"]:
                demo["robust"]["all"].append(0)
    mine, theirs = paired.paired_arrays(results, "a", "b", "rob@0.01")
    assert (mine * 4).tolist() == a.tolist() and (theirs * 4).tolist() == b.tolist()
    with pytest.raises(
        paired.UnpairedError, match=r"a was not attacked at 0.1 r \(its radii: 0.01\)"
    ):
        paired.paired_arrays(results, "a", "b", "rob@0.1")
    with pytest.warns(UserWarning, match="not attacked at 0.1 r"):
        left = paired.compare(results, ("b",), metrics=["rob@0.01", "rob@0.1"])
    assert [r["metric"] for r in left] == ["rob@0.01"]
    assert left[0]["delta"] == pytest.approx((1 / 6 + 1 / 3) / 2)  # as one ladder gives it


def test_robust_accuracy_is_compared_demo_by_demo_and_tabled(tmp_path):
    """Differences worked out by hand, per arm and paired; the tables and the CSV show them;
    results.json's compact form keeps them; arms attacked differently are not paired."""
    a = np.array([[4, 2, 0], [4, 4, 0]])  # robust steps of 4, per seed and demo
    b = np.array([[2, 2, 0], [4, 0, 0]])
    results = _results({"a": a, "b": b})
    assert paired.compared_metrics(results) == ["sr", "pwsr", "acc", "rob@0.01"]
    rows = {(r["variant"], r["metric"]): r for r in paired.compare(results, ("b",))}
    # demo by demo, a - b: seed 0 (2/4 + 0 + 0) / 3, seed 1 (0 + 4/4 + 0) / 3
    assert rows["a", "rob@0.01"]["delta"] == pytest.approx((1 / 6 + 1 / 3) / 2)
    assert rows["a", "acc"]["delta"] == 0.0 and rows["a", "sr"]["delta"] == 0.0
    assert (rows["a", "rob@0.01"]["seeds"], rows["a", "rob@0.01"]["episodes"]) == (2, 3)
    results["comparisons"] = list(rows.values())
    text = report.format_table(results)
    arm_a = f"{(6 / 12 + 8 / 12) / 2:.3f}"  # a's mean: seed 0 6 of 12 steps, seed 1 8 of 12
    assert f"| A (`a`) | 2 | 1.000 [1.000, 1.000] | {arm_a} [" in text
    # a and b step alike on every demo at clean accuracy: a comparison with no variation says so
    assert rows["a", "acc"]["no_variation"] and rows["a", "acc"]["ci_low"] is None
    assert f"| A | B | +0.000 (no variation) | {rows['a', 'rob@0.01']['delta']:+.3f} [" in text
    report.write_csv(results, tmp_path / "results.csv")
    header, first, *_ = (tmp_path / "results.csv").read_text().splitlines()
    assert header.endswith(",acc,rob@0.01") and first.endswith(f",1.0,{6 / 12}")
    packed = store.compact(results)
    assert "robust" not in json.dumps(packed["runs"][0].get("summary", {}))
    assert store.expand(json.loads(json.dumps(packed))) == results
    # robust.png: 16 x 5.5 inches at 120 dpi with the paired panel beside the arms' curves (from
    # plots.plot_robust's layout), 9 x 5.5 with no comparison to draw
    for pairs, width in ((results["comparisons"], 16), ([], 9)):
        png = tmp_path / f"robust-{width}.png"
        assert plots.plot_robust(results | {"comparisons": pairs}, png)
        assert struct.unpack(">II", png.read_bytes()[16:24]) == (width * 120, round(5.5 * 120))
    assert not plots.plot_robust({**results, "runs": []}, tmp_path / "none.png")
    results["runs"][0]["robust"]["attack"]["steps"] = 10
    with pytest.warns(UserWarning, match="attacked differently"):
        left = paired.compare(results, ("b",))
    assert {r["metric"] for r in left} == {"sr", "pwsr"}
