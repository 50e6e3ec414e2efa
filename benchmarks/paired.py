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

A per-arm interval is the same bootstrap of one arm's per-episode values.

>>> d = np.array([[1.0, 0.0], [0.0, 0.0]])  # 2 seeds x 2 episodes
>>> round(float(two_level_means(d, 20_000, seed=0).mean()), 2)  # the mean of the means: 0.25
0.25
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

METRICS = ("sr", "pwsr")
REFERENCES = ("dialmat-no-mat", "baseline")  # what each variant is compared with by default
Z_ALPHA, Z_POWER = 1.6448536, 0.8416212  # one-sided 5%; 80% power
MDE_TARGET = 0.03  # the effect the runner is meant to see; a larger MDE is warned about


class UnpairedError(ValueError):
    """Two arms were not evaluated on the same episodes in a seed: they cannot be paired."""


def episode_values(run: dict[str, Any], metric: str) -> dict[str, float]:
    """A run's per-episode value of `metric`: success (SR) or success * min(1, L*/L) (PWSR)."""
    if metric == "sr":
        return {e["key"]: float(e["success"]) for e in run["episodes"]}
    if metric == "pwsr":
        return {
            e["key"]: float(e["success"]) * min(1.0, e["expert_steps"] / max(e["steps"], 1))
            for e in run["episodes"]
        }
    raise ValueError(f"no per-episode values of metric {metric!r}; valid: {', '.join(METRICS)}")


def arm_matrix(results: dict[str, Any], variant: str, metric: str) -> np.ndarray:
    """(seeds, episodes) of one arm's values, seeds in order, episodes by key."""
    runs = _finished(results, variant)
    rows = [episode_values(runs[s], metric) for s in sorted(runs)]
    keys = sorted(rows[0]) if rows else []
    for seed, row in zip(sorted(runs), rows):
        if sorted(row) != keys:
            raise UnpairedError(
                f"{variant}: seed {seed} was evaluated on other episodes than seed "
                f"{min(runs)}; a per-arm interval needs the same episodes in every seed"
            )
    return np.array([[row[k] for k in keys] for row in rows])


def paired_matrix(results: dict[str, Any], variant: str, reference: str, metric: str) -> np.ndarray:
    """(shared seeds, episodes) of per-episode differences variant - reference."""
    mine, theirs = _finished(results, variant), _finished(results, reference)
    rows = []
    for seed in sorted(set(mine) & set(theirs)):
        a, b = episode_values(mine[seed], metric), episode_values(theirs[seed], metric)
        if sorted(a) != sorted(b):
            raise UnpairedError(
                f"seed {seed}: {variant} and {reference} were evaluated on different episodes "
                f"({len(a)} and {len(b)}, {len(set(a) ^ set(b))} not shared); paired "
                f"comparisons need the same split and episodes for every arm"
            )
        rows.append([a[k] - b[k] for k in sorted(a)])
    if rows and len({len(r) for r in rows}) > 1:
        raise UnpairedError(f"{variant} vs {reference}: the seeds hold different episode counts")
    return np.array(rows, dtype=float)


def two_level_means(
    values: np.ndarray, resamples: int = 10_000, seed: int = 0, chunk: int = 500
) -> np.ndarray:
    """Bootstrap means of a (seeds, episodes) array: seeds with replacement, then episodes with
    replacement within each drawn seed. In chunks, so 10 seeds x 550 episodes stay small."""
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
    """(low, high) of the two-level bootstrap of `values`' mean."""
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(two_level_means(values, resamples, seed), [tail, 100 - tail])
    return float(lo), float(hi)


def compare(
    results: dict[str, Any],
    references: Sequence[str] = REFERENCES,
    metrics: Sequence[str] = METRICS,
    resamples: int = 10_000,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Every finished variant against every finished reference, per metric. Two references are
    compared once, the earlier one against the later (w/o MAT - baseline, not its mirror). A
    pair not evaluated on the same episodes is left out with a warning that names it."""
    names = [v["name"] for v in results.get("variants", [])] or sorted(
        {r["variant"] for r in results["runs"]}
    )
    done = [n for n in names if _finished(results, n)]
    references = [r for r in references if r in done]
    rows = []
    for i, reference in enumerate(references):
        later = set(references[i:])  # itself, and the references it is compared against
        for variant in [n for n in done if n not in later]:
            for metric in metrics:
                try:
                    d = paired_matrix(results, variant, reference, metric)
                except UnpairedError as exc:  # the rest of the report still stands
                    warnings.warn(f"not compared: {exc}", stacklevel=2)
                    continue
                if d.size == 0:
                    continue  # no seed both have finished
                row = {"variant": variant, "reference": reference, "metric": metric}
                rows.append(row | {"delta": float(d.mean()), **_inference(d, resamples, seed)})
    return rows


def _inference(d: np.ndarray, resamples: int, seed: int) -> dict[str, Any]:
    """Interval, p-value and MDE of a (seeds, episodes) difference; None for each with one
    seed, where resampling the episodes alone would ignore the seed-to-seed variance."""
    out: dict[str, Any] = {"seeds": int(d.shape[0]), "episodes": int(d.shape[1])}
    if d.shape[0] < 2:
        return out | dict.fromkeys(("ci_low", "ci_high", "p_value", "mde"))
    means = two_level_means(d, resamples, seed)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return out | {
        "ci_low": float(lo),
        "ci_high": float(hi),
        "p_value": float((1 + np.sum(means <= 0)) / (1 + resamples)),
        "mde": float((Z_ALPHA + Z_POWER) * means.std()),
    }


def format_comparisons(rows: Sequence[dict[str, Any]], labels: dict[str, str]) -> str:
    """The paired table as printed and written to results.md, with a line for each MDE above
    the target."""
    lines = [
        "paired differences, variant - reference, on the same seeds and episodes [95% two-level "
        "bootstrap CI]; p one-sided (variant better); MDE at 80% power",
        "",
        "| variant | reference | metric | difference | p | MDE | seeds x episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        if r["ci_low"] is None:
            stats = f"{r['delta']:+.3f} (1 seed: no CI) | - | -"
        else:
            stats = (
                f"{r['delta']:+.3f} [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}] | "
                f"{r['p_value']:.3f} | {r['mde']:.3f}"
            )
        lines.append(
            f"| {labels.get(r['variant'], r['variant'])} | "
            f"{labels.get(r['reference'], r['reference'])} | {r['metric'].upper()} | "
            f"{stats} | {r['seeds']} x {r['episodes']} |"
        )
    weak = [r for r in rows if r["mde"] is not None and r["mde"] > MDE_TARGET]
    if weak:
        worst = max(r["mde"] for r in weak)
        lines += [
            "",
            f"Too little power: {len(weak)} of {len(rows)} comparisons cannot detect a "
            f"difference of {MDE_TARGET} (their MDE is up to {worst:.3f}); an interval that "
            f"contains 0 there is no evidence of no effect. More seeds and episodes shrink it.",
        ]
    return "\n".join(lines)


def _finished(results: dict[str, Any], variant: str) -> dict[int, dict[str, Any]]:
    return {
        r["seed"]: r
        for r in results["runs"]
        if r["variant"] == variant and r.get("summary") and r.get("episodes")
    }
