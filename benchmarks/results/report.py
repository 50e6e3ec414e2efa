"""An ablation's results as text: the paper's Table 1 layout in markdown, the paired
comparisons, CSVs; `render` writes them (and the plots, `benchmarks.results.plots`) beside
results.json.

Everything here reads the results alone, so `dialmat report RESULTS` re-renders a finished (or
half-finished) ablation without the runs. The numbers are `benchmarks.results.estimates`'.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.kinds import kind_of
from benchmarks.results import plots
from benchmarks.results.estimates import (
    arm_labels,
    comparisons,
    has_units,
    main_metrics,
    metric_label,
    robust_columns,
    robust_radii,
    table_rows,
    unit_plural,
)
from benchmarks.stats import paired
from benchmarks.stats.metrics import CLEAN_ACCURACY, parse_robust
from mat.shared.atomic import atomic_write_text


def format_table(results: dict[str, Any]) -> str:
    """The tables as printed and as written to results.md: the arms, then their differences;
    then, where it was measured, robust accuracy per arm and its paired differences.

    Args:
        results: an ablation's results, as in results.json.
    """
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
    if has_units(results):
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
        f"CI: seeds, then {unit_plural(results)}]",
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
    if power_in_table(rows):
        lines += ["", power_line(rows)]
    return "\n".join(lines)


def power_in_table(rows: Sequence[dict[str, Any]]) -> bool:
    """Whether the paired table carries the power line: an MDE is above `paired.MDE_TARGET`,
    or a comparison has no variation (a page shows the line after the table otherwise)."""
    weak = any(r["mde"] is not None and r["mde"] > paired.MDE_TARGET for r in rows)
    return weak or any(r.get("no_variation") for r in rows)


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
    if has_units(results):  # a units kind's summary, in its own order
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


def render(results: dict[str, Any], out: str | Path) -> list[Path]:
    """results.md, results.csv, comparisons.csv, results.png and (where robust accuracy was
    measured) robust.png next to results.json; the paths written. Comparisons an older
    results.json lacks are computed once and kept in `results`.

    Args:
        results: an ablation's results, as in results.json. Comparisons it lacks are added.
        out: the folder the files are written to.
    """
    out = Path(out)
    results["comparisons"] = comparisons(results)  # an older results.json: bootstrap once
    written = [atomic_write_text(out / "results.md", format_table(results) + "\n")]
    write_csv(results, out / "results.csv")
    write_comparisons_csv(results, out / "comparisons.csv")
    written += [out / "results.csv", out / "comparisons.csv"]
    if plots.plot(results, out / "results.png"):
        written.append(out / "results.png")
    if plots.plot_robust(results, out / "robust.png"):
        written.append(out / "robust.png")
    return written
