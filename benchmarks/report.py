"""Results are data first: `results.json` -> the paper's Table 1 layout, CSV, markdown, a plot.

Everything here reads the results alone, so `dialmat report RESULTS` re-renders a finished (or
half-finished) ablation without the runs. An arm's SR and PWSR intervals are 95% two-level
bootstraps (seeds, then episodes within each seed; `benchmarks.paired`), and the second table
holds the paired differences between arms. `bootstrap_ci` (seeds alone, rliable's way) is kept
for metrics without per-episode values (questions per episode is shown as a mean).

>>> bootstrap_ci([0.3, 0.4, 0.5], resamples=2000, seed=0)  # 3 seeds: each extreme has mass 1/27
(0.3, 0.5)
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import paired
from benchmarks.kinds import kind_of
from benchmarks.metrics import CLEAN_ACCURACY, METRIC_LABELS, parse_robust
from mat.shared.atomic import atomic_open, atomic_write_text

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
    estimate: an interval of the episodes alone would pass one seed's luck off as certainty)."""
    runs = results["runs"]
    rows = []
    for variant in _variants(results):
        name = variant["name"]
        planned = [r for r in runs if r["variant"] == name]
        done = sorted((r for r in planned if r.get("summary")), key=lambda r: r["seed"])
        row = {"variant": name, "label": variant["label"], "seeds": len(done)}
        row["planned"] = len(planned)
        row["missing"] = sorted(r["seed"] for r in planned if not r.get("summary"))
        mean_only = () if _has_units(results) else MEAN_ONLY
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
    then checks that the seeds' episodes are the same ones."""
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
    """The paired differences results.json holds, or computed now (an older results.json)."""
    if "comparisons" in results:
        return results["comparisons"]
    return paired.compare(results)


def arm_labels(results: dict[str, Any]) -> dict[str, str]:
    return {v["name"]: v["label"] for v in _variants(results)}


def _variants(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Each variant's name, label and paper numbers, in the table's order. A results.json of
    format 1 (before they were recorded) takes them from the variants registered now."""
    if "variants" in results:
        return results["variants"]
    return kind_of(results).arm_rows(results["config"]["variants"])


def _has_units(results: dict[str, Any]) -> bool:
    """Whether the runs record `units` (a kind's own per-unit metrics), not episodes."""
    return any(r.get("units") for r in results["runs"])


def _units(results: dict[str, Any]) -> str:
    """What a comparison pairs within a seed, plural: episodes, examples."""
    return kind_of(results).unit + "s"


def format_table(results: dict[str, Any]) -> str:
    """The tables as printed and as written to results.md: the arms, then their differences;
    then, where it was measured, robust accuracy per arm and its paired differences."""
    tables = [format_arms(results)]
    pairs, labels, kind = comparisons(results), arm_labels(results), kind_of(results)
    if pairs:
        tables.append(format_comparisons(pairs, labels, kind.unit))
    if robust_columns(results):
        tables.append(format_robust_arms(results))
        if any(parse_robust(r["metric"]) for r in pairs):
            tables.append(format_robust_comparisons(pairs, labels, kind.robust_unit))
    return "\n\n".join(tables)


def format_robust_arms(results: dict[str, Any]) -> str:
    """Robust accuracy per arm: teacher-forced action accuracy on the split's expert demos,
    clean and under L2 PGD on all four input projections at each radius."""
    columns, radii = robust_columns(results), robust_radii(results)
    attack = next(r["robust"]["attack"] for r in results["runs"] if r.get("robust"))
    caption = kind_of(results).robust_caption
    lines = [
        caption.format(split=results["config"]["split"], steps=attack["steps"]),
        "",
        "| method | seeds | clean | " + " | ".join(f"{r:g} r" for r in radii) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in radii) + " |",
    ]
    for row in table_rows(results):
        if not row[CLEAN_ACCURACY + "_values"]:
            continue  # not run, or evaluated without it
        cells = " | ".join(_cell(row, m) for m in columns)
        seeds = len(row[CLEAN_ACCURACY + "_values"])  # those measured (all, unless turned off)
        lines.append(f"| {row['label']} (`{row['variant']}`) | {seeds} | {cells} |")
    return "\n".join(lines)


def format_robust_comparisons(
    rows: Sequence[dict[str, Any]], labels: dict[str, str], unit: str = "demo"
) -> str:
    """Paired differences in robust accuracy, a row per pair, a column per radius (demo by demo,
    or example by example, within a seed, the same two-level bootstrap); the largest MDE of
    the row beside it."""
    by_pair: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in rows:
        if r["metric"] == CLEAN_ACCURACY or parse_robust(r["metric"]):
            by_pair.setdefault((r["variant"], r["reference"]), {})[r["metric"]] = r
    metrics = list(next(iter(by_pair.values())))
    names = ["clean" if m == CLEAN_ACCURACY else f"{parse_robust(m)[1]:g} r" for m in metrics]
    lines = [
        f"paired differences in robust accuracy, variant - reference, {unit} by {unit} within a "
        "seed [95% two-level bootstrap CI]; MDE at 80% power, the largest of the row",
        "",
        "| variant | reference | " + " | ".join(names) + f" | MDE | seeds x {unit}s |",
        "| --- | --- | " + " | ".join("---" for _ in names) + " | --- | --- |",
    ]
    for (variant, reference), cells in by_pair.items():
        shown = [format_difference(cells[m]) if m in cells else "-" for m in metrics]
        mdes = [c["mde"] for c in cells.values() if c["mde"] is not None]
        mde = f"{max(mdes):.3f}" if mdes else "-"
        first = next(iter(cells.values()))
        lines.append(
            f"| {labels.get(variant, variant)} | {labels.get(reference, reference)} | "
            f"{' | '.join(shown)} | {mde} | {first['seeds']} x {first['episodes']} |"
        )
    return "\n".join(lines)


def format_arms(results: dict[str, Any]) -> str:
    """The arms' table (the paper's Table 1 layout for episodes; a column per main metric for
    a units kind), with a line naming the unfinished runs."""
    if _has_units(results):
        return format_unit_arms(results)
    cfg = results["config"]
    lines = [
        f"{cfg['split']} of preset {cfg['preset']!r}: mean over seeds [95% two-level bootstrap "
        f"CI: seeds, then episodes]; questioner {cfg['questioner']}",
        "",
        "| method | seeds | SR | PWSR | questions / episode | paper SR / PWSR |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    rows = table_rows(results)
    for row in rows:
        cells = [_cell(row, m) for m in ("sr", "pwsr")]
        paper = "{:.2f} / {:.2f}".format(*row["paper"]) if row["paper"] else "-"
        seeds = f"{row['seeds']}" + (f" of {row['planned']}" if row["missing"] else "")
        questions = "-" if row["seeds"] == 0 else f"{row['questions_per_episode']:.2f}"
        lines.append(
            f"| {row['label']} (`{row['variant']}`) | {seeds} | {cells[0]} | {cells[1]} "
            f"| {questions} | {paper} |"
        )
    return "\n".join(lines + _partial(rows))


def format_unit_arms(results: dict[str, Any]) -> str:
    """The arms' table of a units kind: a column per main metric (`main_metrics`), each mean
    over seeds and units with its two-level interval."""
    cfg, metrics = results["config"], main_metrics(results)
    lines = [
        f"{cfg['split']} of preset {cfg['preset']!r}: mean over seeds [95% two-level bootstrap "
        f"CI: seeds, then {_units(results)}]",
        "",
        "| method | seeds | " + " | ".join(metric_label(m) for m in metrics) + " |",
        "| --- | --- | " + " | ".join("---" for _ in metrics) + " |",
    ]
    rows = table_rows(results)
    for row in rows:
        seeds = f"{row['seeds']}" + (f" of {row['planned']}" if row["missing"] else "")
        cells = " | ".join(_cell(row, m) for m in metrics)
        lines.append(f"| {row['label']} (`{row['variant']}`) | {seeds} | {cells} |")
    return "\n".join(lines + _partial(rows))


def _partial(rows: list[dict[str, Any]]) -> list[str]:
    """The line naming the runs that have not finished, if any."""
    missing = [
        f"{r['variant']} seed {', '.join(map(str, r['missing']))}" for r in rows if r["missing"]
    ]
    lines: list[str] = []
    if missing:
        count = sum(len(r["missing"]) for r in rows)
        planned = sum(r["planned"] for r in rows)
        lines += [
            "",
            f"Partial: {count} of {planned} runs have not finished ({'; '.join(missing)}); "
            "their rows hold the seeds that have.",
        ]
    return lines


def format_comparisons(
    rows: Sequence[dict[str, Any]], labels: dict[str, str], unit: str = "episode"
) -> str:
    """The paired table as printed and written to results.md, with the power line when an MDE
    is above the target."""
    lines = [
        f"paired differences, variant - reference, on the same seeds and {unit}s [95% two-level "
        "bootstrap CI]; p one-sided (variant better); MDE at 80% power",
        "",
        f"| variant | reference | metric | difference | p | MDE | seeds x {unit}s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    rows = [r for r in rows if not paired.is_robust(r["metric"])]  # robust: its own table
    for r in rows:
        if r.get("no_variation"):
            stats = f"{format_difference(r)} | - | -"
        elif r["ci_low"] is None:
            stats = f"{r['delta']:+.3f} (1 seed: no CI) | - | -"
        else:
            stats = f"{format_difference(r)} | {r['p_value']:.3f} | {r['mde']:.3f}"
        lines.append(
            f"| {labels.get(r['variant'], r['variant'])} | "
            f"{labels.get(r['reference'], r['reference'])} | {metric_label(r['metric'])} | "
            f"{stats} | {r['seeds']} x {r['episodes']} |"
        )
    weak = [r for r in rows if r["mde"] is not None and r["mde"] > paired.MDE_TARGET]
    if weak or any(r.get("no_variation") for r in rows):
        lines += ["", power_line(rows)]
    return "\n".join(lines)


def power_line(rows: Sequence[dict[str, Any]]) -> str:
    """What the comparisons' MDEs say of the ablation's power against `paired.MDE_TARGET`."""
    mdes = [r["mde"] for r in rows if r["mde"] is not None]
    weak = [m for m in mdes if m > paired.MDE_TARGET]
    flat = sum(bool(r.get("no_variation")) for r in rows)
    still = (
        f" {flat} of {len(rows)} comparisons show no variation (the same difference in every "
        "unit of every seed), so they have no interval and no MDE: their data say nothing of "
        "power."
        if flat
        else ""
    )
    if not mdes:
        if flat:
            return "Power:" + still
        return "Power: no comparison has two seeds, so none has an interval or an MDE."
    if not weak:
        every = "every comparison with variation" if flat else "every comparison"
        return (
            f"Power: {every} can detect a difference of {paired.MDE_TARGET} (their "
            f"MDE is at most {max(mdes):.3f})." + still
        )
    return (
        f"Too little power: {len(weak)} of {len(rows)} comparisons cannot detect a "
        f"difference of {paired.MDE_TARGET} (their MDE is up to {max(weak):.3f}); an interval "
        f"that contains 0 there is no evidence of no effect. More seeds and episodes shrink it."
        + still
    )


def format_difference(r: dict[str, Any]) -> str:
    """A paired difference and its interval; with one seed (no interval) the mean alone; where
    the difference never varies (`paired.difference`'s `no_variation`), the mean and that."""
    if r.get("no_variation"):
        return f"{r['delta']:+.3f} (no variation)"
    if r["ci_low"] is None:
        return f"{r['delta']:+.3f} (1 seed)"
    return f"{r['delta']:+.3f} [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]"


def _cell(row: dict[str, Any], metric: str) -> str:
    if row["seeds"] == 0:
        return "not run"
    if row[metric + "_ci"] is None:
        return f"{row[metric]:.3f} (1 seed: no CI)"
    lo, hi = row[metric + "_ci"]
    return f"{row[metric]:.3f} [{lo:.3f}, {hi:.3f}]"


def write_csv(results: dict[str, Any], path: str | Path) -> None:
    """One row per run: variant, seed and its summary metrics."""
    every = list(dict.fromkeys(k for r in results["runs"] for k in r.get("summary", {})))
    if _has_units(results):  # a units kind's summary, in its own order
        keys = ["variant", "seed", *every]
    else:
        keys = ["variant", "seed", "episodes", "sr", "pwsr", "plw_sr", "questions_per_episode"]
        keys += ["invalid_question_rate", "mean_fails"]
        keys += [k for k in every if paired.is_robust(k)]  # own sites too
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for run in results["runs"]:
        if run.get("summary"):
            writer.writerow(
                {
                    "variant": run["variant"],
                    "seed": run["seed"],
                    **{k: run["summary"].get(k, "") for k in keys[2:]},
                }
            )
    atomic_write_text(path, buffer.getvalue())


def write_comparisons_csv(results: dict[str, Any], path: str | Path) -> None:
    """One row per paired comparison (the keys of results.json's "comparisons")."""
    keys = ["variant", "reference", "metric", "delta", "ci_low", "ci_high", "p_value", "mde"]
    keys += ["no_variation", "seeds", "episodes"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for row in comparisons(results):
        writer.writerow({k: row.get(k, False) if k == "no_variation" else row[k] for k in keys})
    atomic_write_text(path, buffer.getvalue())


def plot(results: dict[str, Any], path: str | Path) -> bool:
    """SR and PWSR per variant as interval estimates, as a PNG; False without matplotlib.

    rliable's practice: each arm's mean (a tick) with its 95% interval (a band) and every
    seed's value (dots) on an axis zoomed to the data, not bars from zero; the baseline's mean
    as a dashed line and the paper's number as a red diamond; a note when fewer than
    `FEW_SEEDS` seeds make the interval little more than the seeds' range. A third panel
    holds the paired SR differences against a zero line."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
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
    read a difference from."""
    columns = robust_columns(results)
    rows = [r for r in table_rows(results) if columns and r[CLEAN_ACCURACY + "_values"]]
    if not rows:
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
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


def render(results: dict[str, Any], out: str | Path) -> list[Path]:
    """results.md, results.csv, comparisons.csv, results.png and (where robust accuracy was
    measured) robust.png next to results.json; the paths written. Comparisons an older
    results.json lacks are computed once and kept in `results`."""
    out = Path(out)
    if "comparisons" not in results:  # an older results.json: bootstrap once, not per output
        results["comparisons"] = paired.compare(results)
    written = [atomic_write_text(out / "results.md", format_table(results) + "\n")]
    write_csv(results, out / "results.csv")
    write_comparisons_csv(results, out / "comparisons.csv")
    written += [out / "results.csv", out / "comparisons.csv"]
    if plot(results, out / "results.png"):
        written.append(out / "results.png")
    if plot_robust(results, out / "robust.png"):
        written.append(out / "robust.png")
    return written
