"""`dialmat perf robust` at its smoke sizes: the shape of what it reports, that it repeats to the
digit, and its paired statistics against numbers worked out by hand. The scientific result (which
method buys robustness) is the full run's to report, never a test's to assert.
"""

import numpy as np
import pytest
import torch

from benchmarks.perf import SMOKE, run_suites
from benchmarks.perf.robust import (
    METHODS,
    REFERENCES,
    RobustConfig,
    attack,
    choose_eps,
    paired,
    splits,
    token_weights,
    train,
)

ARMS = ["clean", *METHODS]
NOISE = ("r3f", "neftune")  # noise drawn afresh, not an ascent inside a ball


@pytest.fixture(scope="module")
def smoke():
    results, tables = run_suites("robust", smoke=True)
    return results["robust"], tables[0]


def test_every_arm_has_an_accuracy_per_seed_and_radius_and_robust_never_beats_clean(smoke):
    result, _ = smoke
    eps, radii = result["eps"], result["radii"]
    assert result["eps_rule"]["chosen"] and eps in result["eps_rule"]["grid"]
    assert radii == [0.0, eps / 2, eps, 2 * eps]
    assert [row["arm"] for row in result["rows"]] == ARMS
    seeds = SMOKE["robust"]["seeds"]
    for row in result["rows"]:
        per_seed = np.array(row["per_seed"])
        assert per_seed.shape == (seeds, len(radii))
        assert ((per_seed >= 0) & (per_seed <= 1)).all()
        # Robust at a radius means right at the clean point too.
        assert (per_seed[:, 1:] <= per_seed[:, :1]).all(), row["arm"]
        np.testing.assert_allclose(row["mean"], per_seed.mean(axis=0))
        budget = row["realised_budget"]
        if row["arm"] == "clean":
            assert budget == [None] * seeds
        elif row["arm"] in NOISE:  # budget= is the noise's expected norm
            assert budget == pytest.approx([eps] * seeds, rel=0.1), row["arm"]
        else:  # and the ascent methods' ball: at most eps
            assert all(0 < b <= eps * (1 + 1e-5) for b in budget), (row["arm"], budget)
    pairs = {(c["arm"], c["reference"], c["radius"]) for c in result["comparisons"]}
    expected = {(a, "clean", r) for a in METHODS for r in radii}
    expected |= {(a, "random", r) for a in METHODS if a != "random" for r in radii}
    assert pairs == expected and len(result["comparisons"]) == len(expected)


def test_the_table_names_every_arm_and_says_whether_the_interval_is_above_zero(smoke):
    """The printed table, parsed back, holds the numbers of the results it came from."""
    result, table = smoke
    lines = [line.split() for line in table.splitlines()]
    # Accuracy: one line per arm, its mean budget (none for clean), its mean at each radius.
    accuracy = {w[0]: w[1:] for w in lines if w[:1] and w[0] in ARMS and w[1] not in REFERENCES}
    assert list(accuracy) == ARMS
    for row in result["rows"]:
        budget, *means = accuracy[row["arm"]]
        assert [float(m) for m in means] == pytest.approx(row["mean"], abs=5e-4), row["arm"]
        if row["arm"] == "clean":
            assert budget == "-"
        else:
            assert float(budget) == pytest.approx(np.mean(row["realised_budget"]), abs=5e-4)
    # Comparisons: one line per arm and reference, the difference at each radius (before its
    # interval), and whether the interval at eps is above zero.
    compared = {(w[0], w[1]): w[2:] for w in lines if w[1:2] and w[1] in REFERENCES}
    expected = {(c["arm"], c["reference"]) for c in result["comparisons"]}
    assert set(compared) == expected and len(compared) == 2 * len(METHODS) - 1
    at_eps = result["radii"].index(result["eps"])
    for (arm, ref), words in compared.items():
        mine = [c for c in result["comparisons"] if (c["arm"], c["reference"]) == (arm, ref)]
        shown = [float(w) for w in words[:-1] if not w.startswith("[")]
        assert shown == pytest.approx([c["difference"] for c in mine], abs=5e-4), (arm, ref)
        assert words[-1] == ("yes" if mine[at_eps]["above_zero"] else "no"), (arm, ref)


def test_two_runs_give_the_same_numbers(smoke):
    again = run_suites("robust", smoke=True)[0]["robust"]
    first = dict(smoke[0])
    first.pop("seconds"), again.pop("seconds")  # how long it took: the one thing measured
    assert again == first


def test_radius_zero_is_the_plain_accuracy_and_every_arm_starts_from_the_same_weights():
    cfg = RobustConfig(**SMOKE["robust"])
    data = splits(cfg, token_weights(cfg), seed=3)
    model, _ = train(cfg, data, 3, "moment", 0.05)
    tokens, labels = data["test"]
    with torch.no_grad():
        right = (model(tokens).argmax(dim=1) == labels).numpy()
    outcomes = attack(cfg, model, data["test"], [0.0, 0.05])
    np.testing.assert_array_equal(outcomes[0], right.astype(float))
    # Zero steps: the model as initialised, whatever the arm.
    untrained = RobustConfig(**{**SMOKE["robust"], "steps": 0})
    clean, _ = train(untrained, data, 3, None, 0.0)
    for method in ("moment", "neftune", "smart"):
        other, _ = train(untrained, data, 3, method, 0.05)
        for a, b in zip(clean.state_dict().values(), other.state_dict().values()):
            assert torch.equal(a, b), method


def test_paired_differences_by_hand():
    arm = np.array([[1, 1, 0, 1], [0, 1, 1, 1], [1, 1, 1, 1]], dtype=float)
    ref = np.array([[1, 0, 0, 0], [0, 1, 1, 1], [0, 0, 1, 1]], dtype=float)
    out = paired(arm, ref, 2000, seed=0)
    # Per sample d = [0 1 0 1], [0 0 0 0], [1 1 0 0]: per seed 1/2, 0, 1/2; their mean 1/3.
    assert out["per_seed"] == [0.5, 0.0, 0.5]
    assert out["difference"] == pytest.approx(1 / 3)
    low, high = out["ci95"]
    assert low <= 1 / 3 <= high
    assert paired(arm, ref, 2000, seed=0) == out  # a fixed generator: the same interval


def test_the_interval_resamples_test_samples_within_seeds_not_only_seeds():
    # Two seeds, each with d = [1, 0]: both seed means are 1/2, so a bootstrap over seeds alone
    # would give [0.5, 0.5]. Resampling the two samples within each drawn seed makes a seed's
    # mean 0, 1/2 or 1 with probability 1/4, 1/2, 1/4; the mean of two such seeds is 0 with
    # probability 1/16 and 1 with probability 1/16, both above 2.5%: the interval is [0, 1].
    arm, ref = np.array([[1.0, 0.0], [1.0, 0.0]]), np.zeros((2, 2))
    out = paired(arm, ref, 4000, seed=0)
    assert out["difference"] == 0.5
    assert out["ci95"] == [0.0, 1.0] and out["above_zero"] is False
    # Always right against always wrong: every resample's mean is 1.
    always = paired(np.ones((3, 5)), np.zeros((3, 5)), 500, seed=1)
    assert always["ci95"] == [1.0, 1.0] and always["above_zero"] is True
    worse = paired(np.zeros((3, 5)), np.ones((3, 5)), 500, seed=1)
    assert worse["ci95"] == [-1.0, -1.0] and worse["above_zero"] is False
    # One seed: no interval (resampling its samples would ignore seed-to-seed variance).
    assert paired(np.ones((1, 4)), np.zeros((1, 4)), 500, 0)["ci95"] is None
    with pytest.raises(ValueError, match="shapes"):
        paired(np.ones((2, 3)), np.ones((2, 4)), 10, 0)


def test_the_budget_rule_takes_the_first_radius_with_the_drop_on_the_seed_mean():
    grid = [0.025, 0.05, 0.1]
    # Seed means: clean 0.9; under attack 0.8, 0.6 (0.3 below), 0.3.
    val = np.array([[0.9, 0.85, 0.7, 0.4], [0.9, 0.75, 0.5, 0.2]])
    assert choose_eps(grid, val, drop=0.25) == 0.05
    assert choose_eps(grid, val, drop=0.05) == 0.025
    assert choose_eps(grid, val, drop=0.7) == 0.1  # never that far: the largest radius
