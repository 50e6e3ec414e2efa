"""Paired comparisons: the two-level bootstrap against an exact enumeration, what pairing buys,
and the comparisons an ablation's results give, with numbers worked out by hand."""

import itertools

import numpy as np
import pytest

from benchmarks.kinds import get_kind
from benchmarks.results import estimates, pages, plots, report
from benchmarks.stats import paired


def _exact_two_level(d: np.ndarray) -> np.ndarray:
    """Every equally likely outcome of the two-level bootstrap of a small (seeds, episodes)
    array: the seeds drawn, then each drawn seed's episodes drawn on their own."""
    s, e = d.shape
    draws = list(itertools.product(range(e), repeat=e))  # one slot's episode draws
    means = []
    for seeds in itertools.product(range(s), repeat=s):
        for slots in itertools.product(draws, repeat=s):
            means.append(np.mean([d[seed, list(eps)] for seed, eps in zip(seeds, slots)]))
    return np.array(means)


def _two_level_sd(x: np.ndarray) -> float:
    """The exact standard deviation of the two-level bootstrap's mean of a (seeds, episodes)
    array, by hand: the mean of s slots, each slot a seed drawn uniformly and the mean of e
    episodes drawn from it. A slot's variance is the variance of the seeds' means plus the mean
    within-seed variance over e (total variance), and the s slots are independent."""
    s, e = x.shape
    return float(np.sqrt((x.mean(axis=1).var() + x.var(axis=1).mean() / e) / s))


def _plain_two_level(x: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The two-level bootstrap again, one resample at a time: a second route to its quantiles."""
    rng = np.random.default_rng(seed)
    s, e = x.shape
    return np.array(
        [np.mean([x[k, rng.integers(0, e, e)] for k in rng.integers(0, s, s)]) for _ in range(n)]
    )


def test_the_two_level_bootstrap_matches_its_exact_enumeration():
    d = np.array([[1.0, 0.0], [0.5, -1.0]])  # 2 seeds x 2 episodes: 4 x 4 x 4 = 64 outcomes
    exact = _exact_two_level(d)
    assert len(exact) == 64
    # by hand: a seed's resampled mean is its mean +- half its spread with prob 1/4 each way,
    # so the exact P(mean <= 0) and the spread follow from the 64 outcomes above
    p_exact, sd_exact = float(np.mean(exact <= 0)), float(exact.std())
    assert sd_exact == pytest.approx(_two_level_sd(d))  # the formula the tests below use
    n = 200_000
    means = paired.two_level_means(d, n, seed=1)
    assert abs(means.mean() - d.mean()) < 4 * sd_exact / np.sqrt(n)
    assert abs(float(np.mean(means <= 0)) - p_exact) < 4 * np.sqrt(p_exact * (1 - p_exact) / n)
    assert abs(means.std() - sd_exact) < 0.01 * sd_exact
    # the interval's ends are outcomes of the enumeration's distribution at 2.5% and 97.5%
    lo, hi = paired.interval(d, n, seed=1)
    assert np.quantile(exact, 0.02) <= lo <= np.quantile(exact, 0.03)
    assert np.quantile(exact, 0.97) <= hi <= np.quantile(exact, 0.98)


def _results(arms: dict[str, np.ndarray], steps: dict[str, np.ndarray] | None = None) -> dict:
    """A results.json of arms given as (seeds, episodes) success arrays."""
    runs = []
    for name, success in arms.items():
        for seed, row in enumerate(success):
            taken = steps[name][seed] if steps else np.full(len(row), 4)
            episodes = [
                {"key": f"t{k}:0", "success": bool(v), "steps": int(n), "expert_steps": 2}
                for k, (v, n) in enumerate(zip(row, taken))
            ]
            runs.append(
                {"variant": name, "seed": seed, "summary": {"sr": row.mean()}, "episodes": episodes}
            )
    return {"runs": runs, "variants": [{"name": n, "label": n, "paper": None} for n in arms]}


def test_pairing_shrinks_the_interval_when_arms_share_their_episodes():
    """Two arms that agree on most episodes (shared difficulty): the paired interval of their
    difference is far narrower than what resampling each arm on its own gives."""
    rng = np.random.default_rng(0)
    easy = rng.random((3, 400)) < 0.4  # which episodes are solvable, per seed
    ref = easy.astype(float)
    var = ref.copy()
    var[:, :20] = 1.0  # the variant also solves 20 more episodes of each seed
    results = _results({"ref": ref, "var": var})
    (sr,) = [c for c in paired.compare(results, ("ref",)) if c["metric"] == "sr"]
    assert sr["delta"] == pytest.approx((var - ref).mean())
    # resampled on their own, the arms' means are independent: their variances add
    width_unpaired = 2 * 1.96 * np.hypot(_two_level_sd(var), _two_level_sd(ref))
    assert sr["ci_high"] - sr["ci_low"] < 0.5 * width_unpaired
    assert sr["ci_low"] > 0 and sr["p_value"] < 0.001


def test_comparisons_by_hand():
    """SR and PWSR differences worked out by hand; the MDE is 2.49 standard errors; two
    references are compared once; unpaired episodes are refused, naming the seed."""
    a = np.array([[1, 1, 0, 0], [1, 0, 0, 0]], float)
    b = np.array([[1, 0, 0, 0], [1, 0, 0, 0]], float)
    c = np.array([[0, 0, 0, 0], [0, 0, 0, 1]], float)
    steps = {n: np.array([[2, 4, 2, 2], [8, 2, 2, 2]]) for n in "abc"}
    results = _results({"a": a, "b": b, "c": c}, steps)
    rows = paired.compare(results, ("b", "c"))
    found = {(r["variant"], r["reference"], r["metric"]): r for r in rows}
    # a - b differs on episode 1 of seed 0 only: SR +1/8 overall; PWSR +min(1, 2/4)/8 = +1/16
    assert found["a", "b", "sr"]["delta"] == pytest.approx(1 / 8)
    assert found["a", "b", "pwsr"]["delta"] == pytest.approx(1 / 16)
    # b - c: seed 0 +1/4 (b's success on episode 0, 2 steps), seed 1 (1/4 * 2/8 - 1/4) / 1
    assert found["b", "c", "pwsr"]["delta"] == pytest.approx((1 / 4 + (2 / 8 - 1) / 4) / 2)
    assert ("c", "b", "sr") not in found and ("b", "b", "sr") not in found
    assert {r["variant"] for r in rows if r["reference"] == "c"} == {"a", "b"}
    r = found["a", "b", "sr"]
    assert (r["seeds"], r["episodes"]) == (2, 4)
    # d = [[0, 1, 0, 0], [0, 0, 0, 0]]: a resample's mean is T/8, T the draws of d[0, 1]. A slot
    # draws seed 1 (all 0) or seed 0 and misses episode 1 four times: P(0) = 1/2 + 1/2 (3/4)^4
    # = 337/512 per slot, so P(mean <= 0) = (337/512)^2 = 0.433, and the p-value is that
    p_zero, n = (337 / 512) ** 2, 10_000
    assert abs(r["p_value"] - p_zero) < 4 * np.sqrt(p_zero * (1 - p_zero) / n)
    # P(T <= 3) = 0.9696 and P(T <= 4) = 0.9932 (T a sum of two slots, each 0 w.p. 1/2 and
    # Binomial(4, 1/4) otherwise): the 2.5% and 97.5% quantiles are T = 0 and T = 4
    assert (r["ci_low"], r["ci_high"]) == (0.0, 4 / 8)
    # the MDE is (z_0.95 + z_0.80) = 2.486 exact standard deviations: sqrt((1/64 + 3/32 / 4) / 2)
    assert r["mde"] == pytest.approx(2.4864748 * np.sqrt(5 / 256), rel=0.03)
    assert set(r) == {
        "variant", "reference", "metric", "delta", "ci_low", "ci_high", "p_value", "mde",
        "no_variation", "seeds", "episodes",
    }  # fmt: skip
    assert r["no_variation"] is False
    results["runs"][0]["episodes"][0]["key"] = "other:0"
    with pytest.raises(paired.UnpairedError, match="seed 0: a and b were evaluated on different"):
        paired.paired_arrays(results, "a", "b", "sr")
    with pytest.warns(UserWarning, match="not compared: seed 0: a and b"):
        left = paired.compare(results, ("b",))
    assert {(r["variant"], r["reference"]) for r in left} == {("c", "b")}


def test_the_report_prints_the_paired_table_and_warns_of_low_power(tmp_path):
    rng = np.random.default_rng(1)
    ref = (rng.random((2, 60)) < 0.3).astype(float)
    var = np.maximum(ref, rng.random((2, 60)) < 0.1)
    results = _results({"dialmat-no-mat": ref, "dialmat": var})
    for run in results["runs"]:
        run["summary"] |= {"pwsr": 0.1, "questions_per_episode": 1.0}
    results["config"] = {"split": "pseudo_test", "preset": "tiny", "questioner": "never"}
    text = report.format_table(results)
    assert "| dialmat | dialmat-no-mat | SR |" in text and "Too little power" in text
    report.write_comparisons_csv(results, tmp_path / "c.csv")
    lines = (tmp_path / "c.csv").read_text().splitlines()
    assert lines[0].startswith("variant,reference,metric,delta") and len(lines) == 3
    # an arm's interval is the two-level one of its episodes, wider than its 2 seeds' range
    # (a bootstrap of the seeds alone stays inside it)
    (row,) = [r for r in estimates.table_rows(results) if r["variant"] == "dialmat"]
    lo, hi = row["sr_ci"]
    assert lo < var.mean(axis=1).min() and var.mean(axis=1).max() < hi
    again = np.percentile(_plain_two_level(var, 4000, seed=5), [2.5, 97.5])
    assert (lo, hi) == pytest.approx(again, abs=0.01)  # the means' grid: steps of 1/120


def test_a_partial_ablation_marks_what_is_missing_and_one_seed_has_no_interval(tmp_path):
    """Three arms planned with 3 seeds: `ref` finished, `one` finished a single seed, `none`
    nothing. No row is dropped, the unfinished runs are named, and one seed gives no interval
    (neither its arm nor its differences): with one seed the seed variance is unknown."""
    rng = np.random.default_rng(2)
    ref = (rng.random((3, 40)) < 0.5).astype(float)
    results = _results({"ref": ref, "one": ref[:1], "none": ref[:0]})
    rest = ("plw_sr", "questions_per_episode", "invalid_question_rate", "mean_fails")
    for run in results["runs"]:  # PWSR as its episodes give it: 4 steps where 2 would do
        run["summary"] |= dict.fromkeys(rest, 0.1) | {"episodes": 40}
        run["summary"]["pwsr"] = run["summary"]["sr"] / 2
    results["runs"] += [{"variant": "one", "seed": s} for s in (1, 2)]
    results["runs"] += [{"variant": "none", "seed": s} for s in (0, 1, 2)]
    results["config"] = {"split": "pseudo_test", "preset": "tiny", "questioner": "never"}
    rows = {r["variant"]: r for r in estimates.table_rows(results)}
    assert list(rows) == ["ref", "one", "none"]
    assert (rows["one"]["seeds"], rows["one"]["planned"], rows["one"]["missing"]) == (1, 3, [1, 2])
    assert rows["one"]["sr"] == ref[0].mean() and rows["one"]["sr_ci"] is None
    assert rows["none"]["sr"] is None and rows["ref"]["sr_ci"] is not None
    results["comparisons"] = paired.compare(results, ("ref",))
    (one,) = [c for c in results["comparisons"] if c["metric"] == "sr"]
    assert one["variant"] == "one" and one["delta"] == 0.0 and one["ci_low"] is None
    text = report.format_table(results)
    assert f"| one (`one`) | 1 of 3 | {ref[0].mean():.3f} (1 seed: no CI) |" in text
    assert "| none (`none`) | 0 of 3 | not run | not run | - | - |" in text
    assert "Partial: 5 of 9 runs have not finished (one seed 1, 2; none seed 0, 1, 2)" in text
    assert "| one | ref | SR | +0.000 (1 seed: no CI) | - | - | 1 x 40 |" in text
    written = report.render(results, tmp_path)  # the CSVs and the plot take the gaps too
    assert (tmp_path / "results.md").read_text() == text + "\n" and len(written) >= 3


def test_a_comparison_without_variation_says_so_instead_of_a_zero_width_interval(tmp_path):
    """Both arms at SR 0 in every episode (a tiny ablation's usual outcome), and an arm that
    equals its reference in every episode: the difference is exact, so no interval, p or MDE is
    given (an "MDE 0.000" would read as perfect power), the JSON and CSV carry the flag, and
    the tables and the power line say "no variation". A pair that differs somewhere keeps its
    interval. (An arm's own interval stays [0.000, 0.000]: true, and it claims no power.)"""
    rng = np.random.default_rng(3)
    same = (rng.random((3, 50)) < 0.4).astype(float)
    other = same.copy()
    other[1, 7] = 1 - other[1, 7]  # one episode of one seed differs
    zero = np.zeros((3, 50))
    results = _results({"ref": same, "twin": same.copy(), "near": other, "nil": zero})
    for run in results["runs"]:
        run["summary"] |= {"pwsr": 0.0, "questions_per_episode": 1.0}
    results["config"] = {"split": "pseudo_test", "preset": "tiny", "questioner": "never",
                         "variants": ["ref", "twin", "near", "nil"], "seeds": [0, 1, 2],
                         "overrides": {}}  # fmt: skip
    rows = {(r["variant"], r["metric"]): r for r in paired.compare(results, ("ref",))}
    twin, near = rows["twin", "sr"], rows["near", "sr"]
    assert twin["no_variation"] is True and twin["delta"] == 0.0
    assert (twin["ci_low"], twin["ci_high"], twin["p_value"], twin["mde"]) == (None,) * 4
    assert near["no_variation"] is False and near["ci_low"] < near["ci_high"]
    assert rows["nil", "sr"]["no_variation"] is False  # 0 - ref varies
    results["comparisons"] = list(rows.values())
    text = report.format_table(results)
    assert "| twin | ref | SR | +0.000 (no variation) | - | - | 3 x 50 |" in text
    assert "comparisons show no variation" in text and "MDE 0.000" not in text
    # a page says it once, after the table, whether or not power is short
    for within_target in (False, True):  # the MDEs as measured, then all set below the target
        small = {"mde": 0.001} if within_target else {}
        shown = results | {"comparisons": [r | (small if r["mde"] else {})
                                           for r in results["comparisons"]]}  # fmt: skip
        page = pages.format_page(shown, [(tmp_path / "r.json", shown)], "c", tmp_path / "p.md")
        assert page.count("comparisons show no variation") == 1, page
    report.write_comparisons_csv(results, tmp_path / "c.csv")
    csv = {tuple(line.split(",")[:3]): line for line in (tmp_path / "c.csv").read_text().split()}
    assert ",True,3,50" in csv["twin", "ref", "sr"] and ",False,3,50" in csv["near", "ref", "sr"]
    # two arms at SR 0 everywhere
    flat = _results({"a": zero, "b": zero.copy()})
    (sr,) = [c for c in paired.compare(flat, ("a",)) if c["metric"] == "sr"]
    assert sr["no_variation"] is True and sr["mde"] is None


def test_the_plot_zooms_to_the_data_and_marks_baseline_paper_and_few_seeds(tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(3)
    base = (rng.random((3, 200)) < 0.3).astype(float)
    results = _results({"baseline": base, "dialmat": np.maximum(base, rng.random((3, 200)) < 0.1)})
    for run in results["runs"]:
        run["summary"] |= {"pwsr": run["summary"]["sr"] / 2, "questions_per_episode": 1.0}
    results["variants"] = get_kind("embodied").arm_rows(["baseline", "dialmat"])
    rows = estimates.table_rows(results)
    ax = plt.figure().add_subplot()
    plots._plot_arms(ax, rows, "sr", 0)
    lo, hi = ax.get_xlim()
    drawn = [v for r in rows for v in (*r["sr_ci"], *r["sr_values"], r["paper"][0])]
    assert 0 < lo < min(drawn) and max(drawn) < hi < 1  # zoomed in, everything inside
    means = [line.get_xdata()[0] for line in ax.lines if line.get_label() == "baseline mean"]
    assert means == [pytest.approx(base.mean())]  # the baseline's SR over its seeds and episodes
    diamonds = [line for line in ax.lines if line.get_marker() == "D"]
    assert [float(d.get_xdata()[0]) for d in diamonds] == [0.31, 0.39]  # the paper's SR
    plt.close("all")
    results["config"] = {"split": "pseudo_test", "preset": "quick", "questioner": "learned"}
    assert plots.plot(results, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
