"""A budget sweep's tables (benchmarks.results.sweep, `dialmat sweep`): every point paired with one
reference arm, the rule of docs/notes/budgets.md, unfinished points named and left out."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.results import sweep


def _ablation(folder, variant, success):
    """An ablation's results.json of one arm, (seeds, episodes) success, 2 steps of 2 each."""
    runs = []
    for seed, row in enumerate(success):
        episodes = [
            {"key": f"t{k}:0", "success": bool(v), "steps": 2, "expert_steps": 2}
            for k, v in enumerate(row)
        ]
        runs.append(
            {"variant": variant, "seed": seed, "episodes": episodes,
             "summary": {"sr": float(np.mean(row)), "pwsr": float(np.mean(row)),
                         "questions_per_episode": 0.0}}
        )  # fmt: skip
    config = {"split": "pseudo_valid", "questioner": "learned", "preset": "decisive"}
    results = {
        "config": config | {"variants": [variant], "seeds": list(range(len(success)))},
        "variants": [{"name": variant, "label": variant, "paper": None}],
        "runs": runs,
    }
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(results))


def test_the_sweep_pairs_each_point_and_applies_the_rule(tmp_path, capsys):
    ref = np.array([[1, 0, 0, 0], [0, 1, 0, 0]])
    _ablation(tmp_path / "no-mat", "dialmat-no-mat", ref)
    _ablation(tmp_path / "freelb-0.003", "dialmat-freelb", np.array([[1, 1, 0, 0], [0, 1, 0, 0]]))
    _ablation(tmp_path / "freelb-0.03", "dialmat-freelb", np.array([[1, 1, 1, 0], [0, 1, 0, 0]]))
    # r3f: two budgets at the same SR to three decimals; the smaller wins
    _ablation(tmp_path / "r3f-0.0003", "dialmat-r3f", np.array([[1, 1, 0, 0], [0, 1, 0, 0]]))
    _ablation(tmp_path / "r3f-0.003", "dialmat-r3f", np.array([[1, 0, 0, 0], [1, 1, 0, 0]]))
    # fgm: best at its lowest point, which beats w/o MAT in every seed: not the floor
    _ablation(tmp_path / "fgm-0.0003", "dialmat-fgm", np.ones((2, 4), dtype=int))
    _ablation(tmp_path / "fgm-0.003", "dialmat-fgm", ref)
    (tmp_path / "smart-3").mkdir()  # started, no results.json yet
    points, reference, pending = sweep.load(tmp_path)
    assert [(p.method, p.budget) for p in points] == [
        ("fgm", 0.0003), ("fgm", 0.003), ("freelb", 0.003), ("freelb", 0.03), ("r3f", 0.0003),
        ("r3f", 0.003)
    ]  # fmt: skip
    assert pending == ["smart-3"]
    table = sweep.rows(points, reference)
    # freelb 0.03 - w/o MAT: seed 0 solves 2 more of 4, seed 1 none: (2/4 + 0) / 2
    assert table[3]["vs_reference"]["delta"] == pytest.approx(0.25)
    assert table[3]["value"] == pytest.approx((3 / 4 + 1 / 4) / 2) and table[3]["metric"] == "sr"
    # r3f 0.0003 ties w/o MAT in seed 1 (+1/4 in seed 0): an interval from 0; fgm's lies above
    assert sweep.at_floor(table[4]["vs_reference"]) and not sweep.at_floor(table[0]["vs_reference"])
    assert sweep.placements(table) == {
        "fgm": (0.0003, "lowest"), "freelb": (0.03, "highest"), "r3f": (0.0003, "floor")
    }  # fmt: skip
    means = {"freelb": {0.003: 0.375, 0.03: 0.5}, "r3f": {0.0003: 0.375, 0.003: 0.375}}
    assert sweep.choose(means) == {"freelb": 0.03, "r3f": 0.0003}
    assert main(["sweep", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| freelb | - | 0.375 | 0.500 | 0.03 (highest of its grid) |" in out
    assert "| fgm | 1.000 | 0.250 | - | 0.0003 (lowest of its grid) |" in out
    assert "| r3f | 0.375 | 0.375 | - | 0.0003 (best at the floor) |" in out
    assert "Not finished: smart-3." in out
    assert "not at the floor): fgm at 0.0001 r, freelb at 0.1 r." in out
    # a plan names a point not started: its method gets no budget yet
    (tmp_path / "plan.json").write_text(json.dumps({"freelb": [0.003, 0.03, 0.3]}))
    assert sweep.load(tmp_path)[2] == ["freelb-0.3", "smart-3"]
    assert main(["sweep", str(tmp_path)]) == 0
    assert "| freelb | - | 0.375 | 0.500 | not yet |" in capsys.readouterr().out
    (tmp_path / "plan.json").unlink()
    page = tmp_path / "page.md"
    assert main(["sweep", str(tmp_path), "--page", str(page)]) == 0
    assert "| freelb | 0.03 | `dialmat-freelb` | 2 | 0.500 [" in page.read_text()


def test_a_folder_that_is_not_a_sweep_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no no-mat/results.json or plain/results.json"):
        sweep.load(tmp_path)
    _ablation(tmp_path / "no-mat", "dialmat-no-mat", np.array([[1, 0], [0, 1]]))
    (tmp_path / "notes").mkdir()
    with pytest.raises(ValueError, match="notes: not a sweep point"):
        sweep.load(tmp_path)
    (tmp_path / "notes").rmdir()
    (tmp_path / "plan.json").write_text('{"moment": [0.1,')  # truncated
    with pytest.raises(ValueError, match=r"plan.json is damaged \(not valid JSON: .*restore it"):
        sweep.load(tmp_path)
    (tmp_path / "plan.json").unlink()
    _ablation(tmp_path / "fgm-0.001", "dialmat-fgm", np.array([[1, 1]]))  # one seed of two
    _ablation(tmp_path / "fgm-0.003", "dialmat-fgm", np.array([[0, 0], [0, 1]]))  # chose 0.001
    points, reference, _ = sweep.load(tmp_path)
    with pytest.raises(ValueError, match="fgm-0.001: one seed has no interval"):
        sweep.format_sweep(sweep.rows(points, reference), reference)  # its floor, or its row


SWEEP = Path(__file__).resolve().parents[1] / "docs" / "results" / "budgets"
# Each method's arms in the decisive test (MAT for text runs at MAT's budget) and whether its
# eps and step_size are the budget too (MAT and its two controls; the methods guide)
ARMS = {
    "moment": (("dialmat", "dialmat-mat-text"), True),
    "random": (("dialmat-random",), True),
    "fgm": (("dialmat-fgm",), True),
    "freelb": (("dialmat-freelb",), False),
    "smart": (("dialmat-smart",), False),
    "r3f": (("dialmat-r3f",), False),
    "neftune": (("dialmat-neftune",), False),
}


ROUND_ONE = 0.003  # every method's budget on round one's grid (docs/notes/budgets.md)


@pytest.fixture(scope="module")
def committed():
    """The committed sweep's placements (`sweep.placements`) and the methods with points still
    to run: not started, or round one's, to be run again with robust accuracy on (round two's
    rule reads the reruns, docs/notes/budgets.md)."""
    points, reference, pending = sweep.load(SWEEP)
    waiting = {sweep.POINT.match(name)["method"] for name in pending}
    evals = [p.results["config"]["overrides"].get("eval", {}) for p in points]
    waiting |= {p.method for p, e in zip(points, evals) if not e.get("robust_radii")}  # a rerun
    return sweep.placements(sweep.rows(points, reference)), waiting


def test_every_finished_method_is_chosen_inside_its_grid_or_at_the_floor(committed):
    """Round two's rule (docs/notes/budgets.md): a choice at an end of its grid, not at the
    floor, asks for the next point, which plan.json must hold (so its method waits for it)."""
    placed, waiting = committed
    steps = sweep.asked_for({m: v for m, v in placed.items() if m not in waiting})
    assert not steps, f"add these points to {SWEEP / sweep.PLAN}: {steps}"


def test_the_decisive_preset_runs_each_method_at_the_budget_its_sweep_chose(committed):
    """The rule applied again to the committed sweep (pseudo_valid only) gives the budget that
    every arm of the decisive preset resolves to, on every MAT site. A method with points of
    round two still to run (reruns included) keeps round one's budget until they have run."""
    from benchmarks.config import resolve

    placed, waiting = committed
    chosen = {method: budget for method, (budget, _) in placed.items()}
    chosen |= {method: ROUND_ONE for method in waiting}
    for method, (variants, mat_family) in ARMS.items():
        for variant in variants:
            mat = resolve("decisive", variant).policy.mat
            assert dict(mat.options)["budget"] == chosen[method], (variant, chosen[method])
            if mat_family:
                sizes = {(c.eps, c.step_size) for c in mat.on().values()}
                assert sizes == {(chosen[method], chosen[method])}, (variant, sizes)


def _text_ablation(folder, variant, correct, robust):
    """A text ablation's results.json of one arm: (seeds, examples) clean and robust
    correctness on heldout_valid, as the text kind records them. `robust` is that correctness
    at 0.01 r, or {radius: it} at several radii."""
    robust = robust if isinstance(robust, dict) else {0.01: robust}
    radii = sorted(robust)
    runs = []
    for seed, row in enumerate(correct):
        keys = [f"e{k}" for k in range(len(row))]
        demos = [
            {"key": k, "steps": 1, "clean": int(c),
             "robust": {"all": [int(robust[r][seed][i]) for r in radii]}}
            for i, (k, c) in enumerate(zip(keys, row))
        ]  # fmt: skip
        values = [int(v) for v in row]
        summary = {"examples": len(row), "heldout_acc": float(np.mean(row)), "seen_acc": 1.0}
        summary |= {"acc": float(np.mean(row))}
        summary |= {f"rob@{r:g}": float(np.mean(robust[r][seed])) for r in radii}
        runs.append(
            {"variant": variant, "seed": seed, "summary": summary,
             "units": {"heldout_acc": {"keys": keys, "values": values},
                       "seen_acc": {"keys": keys, "values": [1] * len(row)}},
             "robust": {"attack": {"radii": radii, "steps": 3, "norm": "l2",
                                   "sets": {"all": ["input_embeddings"]}}, "demos": demos}}
        )  # fmt: skip
    config = {"split": "heldout_valid", "questioner": "learned", "preset": "text-sweep"}
    results = {
        "kind": "text",
        "config": config | {"variants": [variant], "seeds": list(range(len(correct)))},
        "variants": [{"name": variant, "label": variant, "paper": None}],
        "runs": runs,
    }
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(results))


def test_a_text_sweep_chooses_by_held_out_accuracy_and_draws_its_frontier(
    tmp_path, tmp_path_factory, capsys
):
    """A text sweep pairs each point with plain fine-tuning example by example, chooses by
    held-out accuracy, says where the choice lies, and draws accuracy against robust accuracy."""
    ref = np.array([[1, 0, 0, 0], [0, 1, 0, 0]])
    _text_ablation(tmp_path / "plain", "plain", ref, np.zeros_like(ref))
    lows = np.array([[1, 1, 0, 0], [0, 1, 0, 0]])
    _text_ablation(tmp_path / "freelb-0.001", "freelb", lows, np.zeros_like(ref))
    _text_ablation(tmp_path / "freelb-0.01", "freelb", np.array([[1, 1, 1, 0], [0, 1, 1, 0]]),
                   np.array([[1, 1, 0, 0], [0, 1, 0, 0]]))  # fmt: skip
    _text_ablation(tmp_path / "freelb-0.1", "freelb", ref, ref)
    points, reference, pending = sweep.load(tmp_path)
    table = sweep.rows(points, reference)
    assert [row["metric"] for row in table] == ["heldout_acc"] * 3
    # freelb 0.01 - plain: seed 0 gets 2 more of 4 right, seed 1 one more: (2/4 + 1/4) / 2
    assert table[1]["vs_reference"]["delta"] == pytest.approx(0.375)
    assert table[1]["robust"]["rob@0.01"][0] == pytest.approx((2 / 4 + 1 / 4) / 2)
    # ... and its robust correctness, paired with plain's (0 everywhere): the same figure, and
    # freelb 0.1 has plain's own (1 where plain is right): +1/4 in each seed
    assert table[1]["robust_vs_reference"]["rob@0.01"]["delta"] == pytest.approx(0.375)
    assert table[2]["robust_vs_reference"]["rob@0.01"]["delta"] == pytest.approx(0.25)
    assert table[0]["robust_vs_reference"]["rob@0.01"]["no_variation"]  # 0 against 0
    means = sweep.means_of(table)
    assert sweep.choose(means) == {"freelb": 0.01}
    assert sweep.edge(means["freelb"], 0.01) == "interior"
    assert main(["sweep", str(tmp_path), "--plot", str(tmp_path / "frontier.png")]) == 0
    out = capsys.readouterr().out
    assert "mean held-out acc. on heldout_valid per budget" in out
    assert "| freelb | 0.375 | 0.625 | 0.250 | 0.01 |" in out
    assert "on the same seeds and examples" in out
    # freelb 0.1 gets plain's outcome on every example: an exact tie, not a zero-width interval
    assert (
        "| freelb | 0.1 | `freelb` | 2 | 0.250 [0.000, 0.625] | +0.000 (no variation) | - | - |"
        in out
    )
    assert "No variation (freelb 0.1): the point differs from plain by the same amount" in out
    assert (tmp_path / "frontier.png").read_bytes()[:4] == b"\x89PNG"
    # a page beside docs/results/<name>/ links the protocol docs/notes/<name>.md, where it is
    docs = tmp_path_factory.mktemp("docs")
    sweep_folder = docs / "results" / "text-budgets"
    shutil.copytree(tmp_path, sweep_folder, ignore=shutil.ignore_patterns("*.png"))
    page = docs / "results" / "text-budgets.md"
    assert main(["sweep", str(sweep_folder), "--page", str(page)]) == 0
    assert "protocol" not in page.read_text()
    (docs / "notes").mkdir()
    (docs / "notes" / "text-budgets.md").write_text("# The protocol\n")
    assert main(["sweep", str(sweep_folder), "--page", str(page)]) == 0
    link = "The protocol: [docs/notes/text-budgets.md](../notes/text-budgets.md)."
    assert link in page.read_text()


def test_a_frontier_at_each_points_own_budget_and_at_one_radius_on_one_page(tmp_path, capsys):
    """Each point measured at its own budget and at 0.1 r, the reference at every radius: the
    own-budget frontier pairs each point at its own radius, and a page shows every frontier
    drawn, in the order given, with the command that made it."""
    right = np.array([[1, 1, 0, 0], [1, 0, 0, 0]])
    none, ref_rob = np.zeros_like(right), np.array([[1, 0, 0, 0], [0, 0, 0, 0]])
    sweep_folder = tmp_path / "sweep"
    _text_ablation(sweep_folder / "plain", "plain", right,
                   {0.001: ref_rob, 0.01: ref_rob, 0.1: none})  # fmt: skip
    ones = np.ones_like(right)
    _text_ablation(sweep_folder / "pgd-0.001", "pgd", right, {0.001: ones, 0.1: none})
    _text_ablation(sweep_folder / "pgd-0.01", "pgd", right, {0.01: none, 0.1: ref_rob})
    table = sweep.rows(*sweep.load(sweep_folder)[:2])
    assert [sweep.robust_at(row, "own") for row in table] == ["rob@0.001", "rob@0.01"]
    own = [row["robust_vs_reference"][sweep.robust_at(row, "own")]["delta"] for row in table]
    # pgd 0.001 - plain at 0.001 r: (4/4 - 1/4 + 4/4 - 0) / 2; pgd 0.01 at 0.01 r: -1/4 / 2
    assert own == [pytest.approx(0.875), pytest.approx(-0.125)]
    at_tenth = [row["robust_vs_reference"]["rob@0.1"]["delta"] for row in table]
    assert at_tenth == [pytest.approx(0.0), pytest.approx(0.125)]
    page, a, b = tmp_path / "page.md", tmp_path / "plots" / "a.png", tmp_path / "plots" / "b.png"
    a.parent.mkdir()
    plots = ["--plot", str(a), "--robust", "rob@0.1", "--plot", str(b), "--robust", "own"]
    argv = ["sweep", str(sweep_folder), "--page", str(page), *plots]
    assert main(argv) == 0
    assert a.read_bytes()[:4] == b.read_bytes()[:4] == b"\x89PNG"
    text = page.read_text()
    assert f"--plot {a} --robust rob@0.1 --plot {b} --robust own`" in text
    assert text.index("![The frontier: acc. at 0.1 r](plots/a.png)") < text.index(
        "![The frontier: acc. at each point's own budget](plots/b.png)"
    )
    # each frontier's question answered: at its own budget pgd 0.001 is robust in every demo
    # of seed 1 (an interval above 0) and gets plain's held-out outcome on every sentence;
    # at 0.1 r pgd 0.01's +1/8 rests on one demo of one seed, an interval from 0
    answers = [line for line in text.splitlines() if line.startswith("More robust than plain")]
    assert answers[0].endswith("of the 2 points that measured it: none.")
    assert "own budget (interval above 0) and not shown worse in held-out acc." in answers[1]
    found = answers[1].split("measured it: ")[1]
    assert found.startswith("pgd 0.001 r (robust +0.875 [+")  # the interval's lower end > 0
    assert found.endswith("; held-out acc. +0.000 (no variation)).")
    with pytest.raises(SystemExit, match="--robust: 1 given for 2 --plot; give one per --plot"):
        main(["sweep", str(sweep_folder), "--plot", str(a), "--plot", str(b), "--robust", "own"])


TEXT_SWEEP = SWEEP.parent / "text-budgets"


def test_the_text_preset_runs_each_method_at_the_budget_its_sweep_chose():
    """Once the text sweep has finished, the rule applied again to its committed points
    (heldout_valid only) gives the budget every arm of the text preset resolves to."""
    from benchmarks.kinds import get_kind
    from benchmarks.kinds.text.presets import CHOSEN

    points, reference, pending = sweep.load(TEXT_SWEEP)
    if pending:
        assert not CHOSEN, "the text preset has budgets, but its sweep has points to run"
        pytest.skip(f"the text sweep is running: {len(pending)} points to go")
    chosen = sweep.choose(sweep.means_of(sweep.rows(points, reference)))
    for method, budget in chosen.items():
        assert get_kind("text").resolve("text", method, 0).method.budget == budget, method
