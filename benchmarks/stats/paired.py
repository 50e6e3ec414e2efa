"""Paired comparisons of an ablation's arms, and intervals that resample seeds and episodes.

Every arm is trained with the same seeds and evaluated on the same episodes, so a difference is
taken episode by episode within a seed: d[s, e] = x_variant[s, e] - x_reference[s, e]. Its
estimate is the mean over seeds of each seed's mean difference, and its 95% interval is a
two-level percentile bootstrap: draw the seeds with replacement, then, within each drawn seed,
its episodes with replacement, and take the mean, 10,000 times. Both arms are resampled
together (the same seeds, the same episodes), which is what pairing buys: what the arms share
(an episode's difficulty, a seed's luck) cancels in d.

- p-value (one-sided, the variant better than the reference): (1 + #{mean* <= 0}) / (1 + B),
  from the same resamples, so it agrees with the interval: about 0.025 or less when the
  interval's lower end is above 0.
- MDE, the minimum detectable effect: the smallest true difference a one-sided 5% test detects
  80% of the time with this many seeds and episodes, (z_0.95 + z_0.80) x the resamples' standard
  deviation (a normal approximation with the observed seed and episode variance).

A per-arm interval is the same bootstrap of one arm's per-episode values. Robust accuracy
(`benchmarks.stats.metrics.demo_values`) has one value per expert demo, keyed by its episode's
key, so it pairs the same way, demo by demo within a seed, when both arms were attacked alike.

The statistics take (seeds, episodes) arrays and return numbers, as rliable's interval
estimates do; `arm_matrix`, `paired_arrays` and `compare` only pull those arrays out of a
results.json. Rendering them is `benchmarks.results.report`'s.

>>> d = np.array([[1.0, 0.0], [0.0, 0.0]])  # 2 seeds x 2 episodes
>>> round(float(two_level_means(d, 20_000, seed=0).mean()), 2)  # the mean of the means: 0.25
0.25
>>> variant, reference = np.array([[1.0, 1.0], [1.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 0.0]])
>>> difference(variant, reference)["delta"]  # (1/2 + 1/2) / 2
0.5
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.stats.metrics import (
    ALL_SITES,
    CLEAN_ACCURACY,
    PER_EPISODE,
    demo_values,
    episode_values,
    parse_robust,
    robust_metric,
)

METRICS = PER_EPISODE  # the metrics every evaluation has a value of per episode
Z_ALPHA, Z_POWER = 1.6448536, 0.8416212  # one-sided 5%; 80% power
MDE_TARGET = 0.03  # the effect the runner is meant to see; a larger MDE is warned about


class UnpairedError(ValueError):
    """Two arms were not evaluated on the same episodes in a seed: they cannot be paired."""


def two_level_means(
    values: np.ndarray, resamples: int = 10_000, seed: int = 0, chunk: int = 500
) -> np.ndarray:
    """Bootstrap means of a (seeds, episodes) array: seeds with replacement, then episodes with
    replacement within each drawn seed. In chunks, so 10 seeds x 550 episodes stay small.

    Args:
        values: a (seeds, episodes) array.
        resamples: the bootstrap resamples.
        seed: the random generator's seed.
        chunk: resamples drawn at once.
    """
    s, e = values.shape
    rng = np.random.default_rng(seed)
    out = np.empty(resamples)
    for start in range(0, resamples, chunk):
        n = min(chunk, resamples - start)
        seeds = rng.integers(0, s, size=(n, s))
        episodes = rng.integers(0, e, size=(n, s, e))
        out[start : start + n] = values[seeds[:, :, None], episodes].mean(axis=(1, 2))
    return out


def interval(values: np.ndarray, resamples: int = 10_000, seed: int = 0, level: float = 0.95):
    """(low, high) of the two-level bootstrap of `values`' mean.

    Args:
        values: a (seeds, episodes) array.
        resamples: the bootstrap resamples.
        seed: the random generator's seed.
        level: the interval's coverage.
    """
    values = np.ascontiguousarray(values, dtype=float)
    return _interval(values.shape, values.tobytes(), resamples, seed, level)


@functools.lru_cache(maxsize=512)
def _interval(shape, data: bytes, resamples: int, seed: int, level: float) -> tuple[float, float]:
    # Deterministic in its inputs, and a report asks for each arm's interval once per table and
    # plot (8 metrics x 10 arms of 10 x 569 values: ~0.4 s each), so it is kept by value.
    values = np.frombuffer(data).reshape(shape)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(two_level_means(values, resamples, seed), [tail, 100 - tail])
    return float(lo), float(hi)


def difference(
    variant: np.ndarray, reference: np.ndarray, resamples: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """variant - reference of two (seeds, episodes) arrays, row s and column e the same seed and
    episode in both: its mean `delta`, the shape, and its interval, p-value and MDE.

    Those four are None with one seed, where resampling the episodes alone would ignore the
    seed variance. With two seeds or more they are None too, and `no_variation` True, when
    every pair differs by the same amount (both arms at SR 0 in every episode, or the same
    outcome everywhere): every resample is then that amount, and an interval of width 0 with
    "MDE 0" would read as perfect power where the data say nothing about it.

    Args:
        variant: the variant's (seeds, episodes) values.
        reference: the reference's, paired with them place by place.
        resamples: the bootstrap resamples.
        seed: the random generator's seed.

    >>> difference(np.zeros((3, 4)), np.zeros((3, 4)))["no_variation"]
    True
    """
    if variant.shape != reference.shape:
        raise UnpairedError(f"arrays of shapes {variant.shape} and {reference.shape}: not paired")
    d = variant - reference
    out: dict[str, Any] = {"delta": float(d.mean()), "seeds": d.shape[0], "episodes": d.shape[1]}
    out["no_variation"] = d.shape[0] >= 2 and d.size > 0 and bool(np.all(d == d.flat[0]))
    if d.shape[0] < 2 or out["no_variation"]:
        return out | dict.fromkeys(("ci_low", "ci_high", "p_value", "mde"))
    means = two_level_means(d, resamples, seed)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return out | {
        "ci_low": float(lo),
        "ci_high": float(hi),
        "p_value": float((1 + np.sum(means <= 0)) / (1 + resamples)),
        "mde": float((Z_ALPHA + Z_POWER) * means.std()),
    }


def pairs(names: Sequence[str], references: Sequence[str]) -> list[tuple[str, str]]:
    """(variant, reference) of every name against every reference among `names`, reference by
    reference. Two references are compared once, the earlier against the later (w/o MAT -
    baseline, not its mirror).

    Args:
        names: the arms, in order.
        references: the arms compared against, in order; those not in `names` are ignored.

    >>> pairs(["baseline", "dialmat-no-mat", "dialmat"], ["dialmat-no-mat", "baseline"])
    [('dialmat', 'dialmat-no-mat'), ('dialmat-no-mat', 'baseline'), ('dialmat', 'baseline')]
    """
    references = [r for r in references if r in names]
    out = []
    for i, reference in enumerate(references):
        later = set(references[i:])  # itself, and the references it is compared against
        out += [(n, reference) for n in names if n not in later]
    return out


def compared_metrics(results: dict[str, Any]) -> list[str]:
    """What `compare` compares by default: the kind's per-unit metrics (SR and PWSR for
    episodes; for runs that record `units`, those metrics, in their order), and where the runs
    measured robust accuracy, the clean accuracy and the accuracy under attack on all the
    attacked inputs at each radius (the radii of the first run that has them). The variant's
    own MAT sites differ from arm to arm, so their accuracy is reported per arm, not paired.

    >>> compared_metrics({"runs": [{"robust": {"attack": {"radii": [0.01, 0.1]}}}]})
    ['sr', 'pwsr', 'acc', 'rob@0.01', 'rob@0.1']
    >>> compared_metrics({"runs": [{"units": {"seen_acc": {"keys": [], "values": []}}}]})
    ['seen_acc']
    """
    units = next((r["units"] for r in results["runs"] if r.get("units")), None)
    main = list(METRICS) if units is None else list(units)
    block = next((r["robust"] for r in results["runs"] if r.get("robust")), None)
    if block is None:
        return main
    radii = block["attack"]["radii"]
    return [*main, CLEAN_ACCURACY, *(robust_metric(r, ALL_SITES) for r in radii)]


def is_robust(metric: str) -> bool:
    """Whether `metric` is robust accuracy's (clean or at a radius): its own tables."""
    return metric == CLEAN_ACCURACY or parse_robust(metric) is not None


def compare(
    results: dict[str, Any],
    references: Sequence[str],
    metrics: Sequence[str] | None = None,
    resamples: int = 10_000,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """`difference` of every finished variant against every finished reference (`pairs`), per
    metric (by default `compared_metrics`), from a results.json. A pair not evaluated on the
    same episodes (or, for robust accuracy, the same demos under the same attack) is left out
    with a warning that names it. `references` are usually the kind's
    (`benchmarks.kinds.kind_of(results).references`: w/o MAT and the baseline for the embodied
    kind, plain fine-tuning and the random control for text).

    Args:
        results: an ablation's results, as in results.json.
        references: the arms compared against, in order.
        metrics: the metrics compared; None for `compared_metrics(results)`.
        resamples: the bootstrap resamples of each difference.
        seed: the random generator's seed.
    """
    names = [v["name"] for v in results.get("variants", [])] or sorted(
        {r["variant"] for r in results["runs"]}
    )
    metrics = compared_metrics(results) if metrics is None else metrics
    rows = []
    for variant, reference in pairs([n for n in names if _finished(results, n)], references):
        for metric in metrics:
            try:
                mine, theirs = paired_arrays(results, variant, reference, metric)
            except UnpairedError as exc:  # the rest of the report still stands
                warnings.warn(f"not compared: {exc}", stacklevel=2)
                continue
            if mine.size == 0:
                continue  # no seed both have finished
            row = {"variant": variant, "reference": reference, "metric": metric}
            rows.append(row | difference(mine, theirs, resamples, seed))
    return rows


def run_values(run: dict[str, Any], metric: str) -> dict[str, float]:
    """A run's per-unit value of `metric`, by unit key: an episode's (SR, PWSR), a recorded
    unit's (`units`: per metric, the keys and values), or robust accuracy's per demo or
    example, by its key (a demo's is its episode's)."""
    units = run.get("units") or {}
    if metric in units:
        return dict(zip(units[metric]["keys"], units[metric]["values"]))
    if metric not in PER_EPISODE or units:
        if not run.get("robust"):
            raise UnpairedError(
                f"{run['variant']} seed {run['seed']} has no values of {metric}: its evaluation "
                "did not measure it (robust accuracy: eval.robust_radii=[]); evaluate it again "
                "to add it"
            )
        return demo_values(run["robust"], metric)
    episodes = run["episodes"]
    columns = {c: [e[c] for e in episodes] for c in ("success", "steps", "expert_steps")}
    values = episode_values(metric, **columns).tolist()
    return dict(zip((e["key"] for e in episodes), values))


def arm_matrix(results: dict[str, Any], variant: str, metric: str) -> np.ndarray:
    """(seeds, episodes) of one arm's values, seeds in order, episodes by key.

    Args:
        results: an ablation's results, as in results.json.
        variant: the arm's name.
        metric: the metric's name, e.g. "sr".
    """
    runs = _finished(results, variant)
    rows = [run_values(runs[s], metric) for s in sorted(runs)]
    keys = sorted(rows[0]) if rows else []
    for seed, row in zip(sorted(runs), rows):
        if sorted(row) != keys:
            raise UnpairedError(
                f"{variant}: seed {seed} was evaluated on other episodes than seed "
                f"{min(runs)}; a per-arm interval needs the same episodes in every seed"
            )
    return np.array([[row[k] for k in keys] for row in rows])


def paired_arrays(
    results: dict[str, Any], variant: str, reference: str, metric: str
) -> tuple[np.ndarray, np.ndarray]:
    """(shared seeds, episodes) of the two arms' values, the same seed and episode at the same
    place in both: what `difference` takes.

    Args:
        results: an ablation's results, as in results.json.
        variant: the arm whose values come first.
        reference: the arm they are paired with.
        metric: the metric's name, e.g. "sr".
    """
    mine, theirs = _finished(results, variant), _finished(results, reference)
    rows: tuple[list, list] = ([], [])
    for seed in sorted(set(mine) & set(theirs)):
        if is_robust(metric):
            _same_attack(mine[seed], theirs[seed], metric)
        a, b = run_values(mine[seed], metric), run_values(theirs[seed], metric)
        if sorted(a) != sorted(b):
            raise UnpairedError(
                f"seed {seed}: {variant} and {reference} were evaluated on different episodes "
                f"({len(a)} and {len(b)}, {len(set(a) ^ set(b))} not shared); paired "
                f"comparisons need the same split and episodes for every arm"
            )
        rows[0].append([a[k] for k in sorted(a)])
        rows[1].append([b[k] for k in sorted(a)])
    if len({len(r) for r in rows[0]}) > 1:
        raise UnpairedError(f"{variant} vs {reference}: the seeds hold different episode counts")
    return np.array(rows[0], dtype=float), np.array(rows[1], dtype=float)


def _same_attack(mine: dict[str, Any], theirs: dict[str, Any], metric: str) -> None:
    """Robust accuracies pair only under one attack: the same steps and norm (the sites are
    named by the metric), at a radius both runs measured. Their ladders of radii may differ:
    each radius is attacked afresh from the clean point (`mat.attack.robust_accuracy`), so the
    outcome at one radius does not depend on the others measured beside it."""
    blocks = [r.get("robust") or {} for r in (mine, theirs)]
    attacks = [
        {k: v for k, v in b.get("attack", {}).items() if k not in ("sets", "radii")} for b in blocks
    ]
    if attacks[0] and attacks[1] and attacks[0] != attacks[1]:
        raise UnpairedError(
            f"seed {mine['seed']}: {mine['variant']} and {theirs['variant']} were attacked "
            f"differently ({attacks[0]} and {attacks[1]}): {metric} does not pair"
        )
    parsed = parse_robust(metric)
    for run, block in zip((mine, theirs), blocks):
        radii = block.get("attack", {}).get("radii", [])
        if parsed and block and parsed[1] not in radii:
            raise UnpairedError(
                f"seed {run['seed']}: {run['variant']} was not attacked at {parsed[1]:g} r "
                f"(its radii: {', '.join(f'{r:g}' for r in radii)}): {metric} does not pair"
            )


def _finished(results: dict[str, Any], variant: str) -> dict[int, dict[str, Any]]:
    return {
        r["seed"]: r
        for r in results["runs"]
        if r["variant"] == variant and r.get("summary") and (r.get("episodes") or r.get("units"))
    }
