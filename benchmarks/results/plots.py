"""An ablation's results as pictures: each arm's SR and PWSR with their intervals and the paired
differences (`plot`), and robust accuracy against the radius (`plot_robust`); PNGs, written
only where matplotlib is installed. The numbers are `benchmarks.results.estimates`'.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.kinds import kind_of
from benchmarks.results.estimates import (
    arm_labels,
    comparisons,
    main_metrics,
    metric_label,
    robust_columns,
    robust_radii,
    table_rows,
)
from benchmarks.stats.metrics import CLEAN_ACCURACY
from mat.shared.atomic import atomic_open


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend, or None without matplotlib (the
    `plot` extra): a plot is then skipped, and the table, JSON and CSV still come."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot(results: dict[str, Any], path: str | Path) -> bool:
    """SR and PWSR per variant as interval estimates, as a PNG; False without matplotlib.

    rliable's practice: each arm's mean (a tick) with its 95% interval (a band) and every
    seed's value (dots) on an axis zoomed to the data, not bars from zero; the baseline's mean
    as a dashed line and the paper's number as a red diamond; a note when fewer than
    `FEW_SEEDS` seeds make the interval little more than the seeds' range. A third panel
    holds the paired SR differences against a zero line.

    Args:
        results: an ablation's results, as in results.json.
        path: the PNG file written.
    """
    plt = pyplot()
    if plt is None:
        return False
    rows, metrics = table_rows(results), main_metrics(results)[:2]
    if not metrics:
        return False
    first_metric = metrics[0]
    diffs = [c for c in comparisons(results) if c["metric"] == first_metric and _drawable(c)]
    height = 0.5 * max(len(rows), len(diffs)) + 2.2
    # constrained: each panel gets the room its own labels need (the differences' are long)
    panels = len(metrics) + bool(diffs)
    fig = plt.figure(figsize=(16 if panels == 3 else 10, height), layout="constrained")
    first = fig.add_subplot(1, panels, 1)
    axes = [first] + [fig.add_subplot(1, panels, 2, sharey=first)] * (len(metrics) == 2)
    for ax, metric, index in zip(axes, metrics, (0, 1)):
        _plot_arms(ax, rows, metric, index)
        ax.set_title(f"{metric_label(metric)} on {results['config']['split']}")
    axes[0].set_yticks(np.arange(len(rows)), [_plot_label(r) for r in rows])
    axes[0].invert_yaxis()
    for ax in axes[1:]:
        plt.setp(ax.get_yticklabels(), visible=False)
    handles, labels = axes[-1].get_legend_handles_labels()
    if handles:  # below the panels, where it hides no point
        fig.legend(handles, labels, loc="outside lower left", ncol=2, fontsize=8, frameon=False)
    if diffs:
        _plot_differences(fig.add_subplot(1, panels, panels), diffs, results, first_metric)
    fig.suptitle(
        f"dialmat ablation, preset {results['config']['preset']!r}: mean, 95% two-level "
        "bootstrap CI, seeds as dots"
    )
    seeds = [r["seeds"] for r in rows if r["seeds"]]
    if seeds and min(seeds) < FEW_SEEDS:
        fig.supxlabel(
            f"{min(seeds)} seeds: with fewer than {FEW_SEEDS} the interval is little more than "
            "the seeds' range; run more seeds before reading a difference into it",
            fontsize=9, color="#c44e52",
        )  # fmt: skip
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)
    return True


FEW_SEEDS = 5  # below it, a plot says its intervals are little more than the seeds' range


def _drawable(c: dict[str, Any]) -> bool:
    """A comparison a plot can draw: with an interval, or exact (no variation: a bare point)."""
    return c["ci_low"] is not None or bool(c.get("no_variation"))


def _ends(c: dict[str, Any]) -> tuple[float, float]:
    """A drawable comparison's interval; an exact one's is its point."""
    if c.get("no_variation"):
        return c["delta"], c["delta"]
    return c["ci_low"], c["ci_high"]


def _plot_arms(ax, rows: list[dict[str, Any]], metric: str, index: int) -> None:
    """One metric's panel: interval bands, mean ticks, seed dots, the paper's value and the
    baseline's line, on an axis zoomed to what is drawn."""
    drawn: list[float] = []
    for i, r in enumerate(rows):
        if r["seeds"] == 0:
            ax.text(0.5, i, "not run", va="center", ha="center", color="#c44e52",
                    transform=ax.get_yaxis_transform())  # fmt: skip
            continue
        if r[metric + "_ci"] is not None:
            lo, hi = r[metric + "_ci"]
            ax.plot([lo, hi], [i, i], color="#4c72b0", lw=7, alpha=0.45, solid_capstyle="butt")
            drawn += [lo, hi]
        ax.plot([r[metric]], [i], "|", color="#1f3f77", ms=16, mew=2.5)
        ax.plot(r[metric + "_values"], [i] * len(r[metric + "_values"]), "k.", ms=4)
        drawn += [r[metric], *r[metric + "_values"]]
        if r["paper"]:
            label = "paper" if not any(p.get_label() == "paper" for p in ax.lines) else None
            ax.plot([r["paper"][index]], [i], "D", color="#c44e52", ms=5, label=label)
            drawn.append(r["paper"][index])
    base = [r for r in rows if r["variant"] == "baseline" and r["seeds"]]
    if base:
        ax.axvline(base[0][metric], color="0.4", ls="--", lw=1, label="baseline mean")
    if drawn:
        span = max(drawn) - min(drawn)
        pad = max(0.1 * span, 0.01)
        ax.set_xlim(max(0.0, min(drawn) - pad), min(1.0, max(drawn) + pad))
    ax.grid(axis="x", alpha=0.3)


def _plot_label(row: dict[str, Any]) -> str:
    """The row's label, and its seeds when some have not finished or only one has (the reader
    should not take one seed's bar for an estimate)."""
    if row["missing"]:
        return f"{row['label']} ({row['seeds']} of {row['planned']} seeds)"
    return row["label"] + (" (1 seed)" if row["seeds"] == 1 else "")


def _plot_differences(
    ax, diffs: list[dict[str, Any]], results: dict[str, Any], metric: str = "sr"
) -> None:
    """Paired differences of the first main metric (SR) with their intervals, and the zero line
    they are read against."""
    labels = arm_labels(results)
    y = np.arange(len(diffs))
    delta = np.array([c["delta"] for c in diffs])
    lo = delta - np.array([_ends(c)[0] for c in diffs])
    hi = np.array([_ends(c)[1] for c in diffs]) - delta
    ax.errorbar(delta, y, xerr=[lo, hi], fmt="o", color="#c44e52", capsize=3)
    ax.axvline(0.0, color="k", lw=1)
    names = [f"{labels.get(c['variant'], c['variant'])} - " for c in diffs]
    ax.set_yticks(y, [n + labels.get(c["reference"], c["reference"]) for n, c in zip(names, diffs)])
    ax.invert_yaxis()
    ax.set_title(f"{metric_label(metric)} difference, paired")
    ax.locator_params(axis="x", nbins=5)
    ax.grid(axis="x", alpha=0.3)


def plot_robust(results: dict[str, Any], path: str | Path) -> bool:
    """Robust accuracy against the attack's radius, a curve per arm with its 95% interval as a
    band, and beside it, where the results hold them, the paired differences from the first
    reference (w/o MAT by default), as a PNG; False without matplotlib or without robust
    accuracy in `results`. The radii (a 1-3-10 ladder) are evenly spaced, the clean point
    first. The arms' bands share the seeds' spread and overlap; the paired panel is the one to
    read a difference from.

    Args:
        results: an ablation's results, as in results.json.
        path: the PNG file written.
    """
    columns = robust_columns(results)
    rows = [r for r in table_rows(results) if columns and r[CLEAN_ACCURACY + "_values"]]
    if not rows:
        return False
    plt = pyplot()
    if plt is None:
        return False
    pairs = [c for c in comparisons(results) if c["metric"] in columns and _drawable(c)]
    reference = pairs[0]["reference"] if pairs else None
    pairs = [c for c in pairs if c["reference"] == reference]
    fig, axes = plt.subplots(1, 2 if pairs else 1, figsize=(16 if pairs else 9, 5.5),
                             layout="constrained", squeeze=False)  # fmt: skip
    x = np.arange(len(columns))
    ticks = ["clean", *(f"{r:g} r" for r in robust_radii(results))]
    colours = plt.get_cmap("tab10" if len(rows) <= 10 else "tab20")
    colour_of = {row["variant"]: colours(i % colours.N) for i, row in enumerate(rows)}
    ax = axes[0][0]
    for row in rows:
        colour = colour_of[row["variant"]]
        ax.plot(x, [row[m] for m in columns], "o-", color=colour, lw=1.5, ms=4, label=row["label"])
        if all(row[m + "_ci"] is not None for m in columns):
            lo, hi = zip(*(row[m + "_ci"] for m in columns))
            ax.fill_between(x, lo, hi, color=colour, alpha=0.15, lw=0)
    ax.set_ylabel(kind_of(results).robust_axis)
    ax.legend(fontsize=8, frameon=False, loc="lower left")
    kind = kind_of(results)
    ax.set_title(f"per arm: mean over seeds and {kind.robust_unit}s, 95% two-level CI")
    if pairs:
        _plot_robust_differences(axes[0][1], pairs, columns, colour_of, arm_labels(results), kind)
    for ax in axes[0]:
        ax.set_xticks(x, ticks)
        ax.set_xlabel(f"L2 PGD radius on {kind.attacked} (a fraction of the clean r)")
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"robust accuracy on {results['config']['split']}, preset {results['config']['preset']!r}"
    )
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)
    return True


def _plot_robust_differences(ax, pairs, columns, colour_of, labels, kind) -> None:
    """Paired robust-accuracy differences from one reference, a curve per arm with its 95%
    interval as error bars, against a zero line."""
    reference = pairs[0]["reference"]
    by_variant: dict[str, dict[str, dict[str, Any]]] = {}
    for c in pairs:
        by_variant.setdefault(c["variant"], {})[c["metric"]] = c
    x = np.arange(len(columns))
    for k, (variant, cells) in enumerate(by_variant.items()):
        shift = (k - (len(by_variant) - 1) / 2) * 0.06  # side by side, not on top of each other
        shown = [m for m in columns if m in cells]
        at = np.array([columns.index(m) for m in shown]) + shift
        delta = np.array([cells[m]["delta"] for m in shown])
        lo = delta - np.array([_ends(cells[m])[0] for m in shown])
        hi = np.array([_ends(cells[m])[1] for m in shown]) - delta
        ax.errorbar(at, delta, yerr=[lo, hi], fmt="o-", ms=3, lw=1, capsize=2,
                    color=colour_of.get(variant), label=labels.get(variant, variant))  # fmt: skip
    ax.axhline(0.0, color="k", lw=1)
    ax.set_xlim(x[0] - 0.5, x[-1] + 0.5)
    ax.set_ylabel(f"difference from {labels.get(reference, reference)}")
    ax.legend(fontsize=8, frameon=False, loc="upper left")
    unit = kind.robust_unit
    ax.set_title(f"paired, arm - {labels.get(reference, reference)}: {unit} by {unit}, 95% CI")
