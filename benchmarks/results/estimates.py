"""What an ablation's tables and plots show, read from `results.json` alone: each arm's row
(every metric's mean and 95% interval over its finished seeds), the paired comparisons, the arms'
labels and the metrics' names. An arm's intervals are two-level bootstraps (seeds, then episodes
within each seed; `benchmarks.stats.paired`); `bootstrap_ci` (seeds alone, rliable's way) is kept
for metrics without per-unit values (questions per episode is shown as a mean).

>>> bootstrap_ci([0.3, 0.4, 0.5], resamples=2000, seed=0)  # 3 seeds: each extreme has mass 1/27
(0.3, 0.5)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.kinds import kind_of
from benchmarks.stats import paired
from benchmarks.stats.metrics import CLEAN_ACCURACY, METRIC_LABELS, parse_robust

MEAN_ONLY = ("questions_per_episode",)  # shown as a mean: no per-episode values to resample


def main_metrics(results: dict[str, Any]) -> list[str]:
    """The per-unit metrics of the arms' table (`paired.compared_metrics` but robust accuracy):
    SR and PWSR for episodes, a units kind's own (held-out and seen accuracy for text)."""
    return [m for m in paired.compared_metrics(results) if not paired.is_robust(m)]


def robust_columns(results: dict[str, Any]) -> list[str]:
    """The robust accuracy metrics the tables show (`paired.compared_metrics` past the main
    ones): clean accuracy, then every radius on all the attacked inputs; none when no run
    measured it."""
    return [m for m in paired.compared_metrics(results) if paired.is_robust(m)]


def robust_radii(results: dict[str, Any]) -> list[float]:
    return [parse_robust(m)[1] for m in robust_columns(results)[1:]]


def metric_label(metric: str) -> str:
    """A metric's name in words, as the tables and pages show it.

    >>> [metric_label(m) for m in ("sr", "acc", "rob@0.1", "rob-mat@0.1", "seen_acc")]
    ['SR', 'clean acc.', 'acc. at 0.1 r', 'own-site acc. at 0.1 r', 'seen acc.']
    """
    if metric == CLEAN_ACCURACY:
        return "clean acc."
    parsed = parse_robust(metric)
    if parsed is None:
        return METRIC_LABELS.get(metric, metric.upper())
    sites, radius = parsed
    return f"{'' if sites == 'all' else 'own-site '}acc. at {radius:g} r"


def bootstrap_ci(
    values: Sequence[float], resamples: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; one value gives a zero-width interval."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(1)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)


def table_rows(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Per variant, in the table's order (the variants' registration order): its runs finished
    (`seeds`) of those planned (`planned`), and each metric's mean and CI; the label and the
    paper's numbers come from results.json. A variant with no finished run keeps its row, with
    None for every metric; one finished seed has None for its intervals (there is no spread to
    estimate: an interval of the episodes alone would pass one seed's luck off as certainty).

    Args:
        results: an ablation's results, as in results.json.
    """
    runs = results["runs"]
    rows = []
    for variant in _variants(results):
        name = variant["name"]
        planned = [r for r in runs if r["variant"] == name]
        done = sorted((r for r in planned if r.get("summary")), key=lambda r: r["seed"])
        row = {"variant": name, "label": variant["label"], "seeds": len(done)}
        row["planned"] = len(planned)
        row["missing"] = sorted(r["seed"] for r in planned if not r.get("summary"))
        mean_only = () if has_units(results) else MEAN_ONLY
        for m in (*main_metrics(results), *mean_only, *robust_columns(results)):
            values = [r["summary"][m] for r in done if m in r["summary"]]
            row[m] = float(np.mean(values)) if values else None
            row[f"{m}_ci"] = _arm_ci(results, name, m, values) if len(values) > 1 else None
            row[f"{m}_values"] = values
        row["paper"] = tuple(variant["paper"]) if variant["paper"] else None
        rows.append(row)
    return rows


def _arm_ci(results, variant: str, metric: str, values: list[float]) -> tuple[float, float]:
    """Two-level bootstrap where every run kept its episodes; the seeds' bootstrap otherwise."""
    runs = [r for r in results["runs"] if r["variant"] == variant and r.get("summary")]
    if metric not in MEAN_ONLY and all(r.get("episodes") or r.get("units") for r in runs):
        try:
            return paired.interval(paired.arm_matrix(results, variant, metric))
        except paired.UnpairedError:
            pass  # seeds evaluated on different episodes: they are not one matrix
    return bootstrap_ci(values)


def merge(results: dict[str, Any], other: dict[str, Any], name: str) -> dict[str, Any]:
    """`results` with `other`'s arms added: another ablation on the same split with the same
    questioner, of other variants (a sweep's points share one reference arm this way). Pairing
    then checks that the seeds' episodes are the same ones.

    Args:
        results: an ablation's results, as in results.json.
        other: another ablation's results, of other variants.
        name: what `other` is called in an error, e.g. its file.
    """
    for key in ("split", "questioner"):
        mine, theirs = results["config"][key], other["config"][key]
        if mine != theirs:
            raise ValueError(f"{name}: {key} {theirs!r}, but these results are of {mine!r}")
    both = set(results["config"]["variants"]) & set(other["config"]["variants"])
    if both:
        raise ValueError(f"{name}: variants {sorted(both)} are in both; merge other variants")
    merged = dict(results)
    merged["config"] = dict(results["config"])
    merged["config"]["variants"] = [*results["config"]["variants"], *other["config"]["variants"]]
    rows = {row["name"]: row for row in [*_variants(results), *_variants(other)]}
    order = kind_of(results).arm_rows(list(rows))  # the table's order
    merged["variants"] = [rows[row["name"]] for row in order]
    merged["runs"] = [*results["runs"], *other["runs"]]
    merged.pop("comparisons", None)  # of the arms before the merge
    return merged


def comparisons(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The paired differences results.json holds, or computed now (an older results.json).

    Args:
        results: an ablation's results, as in results.json.
    """
    if "comparisons" in results:
        return results["comparisons"]
    return paired.compare(results, kind_of(results).references)


def arm_labels(results: dict[str, Any]) -> dict[str, str]:
    return {v["name"]: v["label"] for v in _variants(results)}


def _variants(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Each variant's name, label and paper numbers, in the table's order. A results.json of
    format 1 (before they were recorded) takes them from the variants registered now."""
    if "variants" in results:
        return results["variants"]
    return kind_of(results).arm_rows(results["config"]["variants"])


def has_units(results: dict[str, Any]) -> bool:
    """Whether the runs record `units` (a kind's own per-unit metrics), not episodes."""
    return any(r.get("units") for r in results["runs"])


def unit_plural(results: dict[str, Any]) -> str:
    """What a comparison pairs within a seed, plural: episodes, examples."""
    return kind_of(results).unit + "s"
