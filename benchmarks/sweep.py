"""A budget sweep's tables: each method's points, each paired with one reference arm, and the
rule that picks each method's budget (docs/notes/budgets.md).

A sweep is a folder of ablations, one per point, named `<method>-<budget>` (`freelb-0.03`), and
the reference's, `no-mat`, all on the same split, seeds and episodes. A point holds one arm,
which is paired with the reference arm (`report.merge`), episode by episode within a seed. An
optional `plan.json` ({method: [budgets]}) names the points planned, so that a point not started
yet counts as unfinished and its method gets no budget before it has run.

The rule (docs/notes/budgets.md): a method's budget is the point with the highest mean SR, a
tie at three decimals going to the smaller budget.

>>> choose({"moment": {0.003: 0.3504, 0.03: 0.3496}, "r3f": {0.0003: 0.31, 0.003: 0.3102}})
{'moment': 0.003, 'r3f': 0.0003}
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks import paired, report, results_file

REFERENCE = "no-mat"  # the folder of the reference arm
PLAN = "plan.json"  # optional: {method: [budgets]}, the points planned
POINT = re.compile(r"^(?P<method>[a-z0-9_]+(?:-[a-z0-9_]+)*?)-(?P<budget>\d[\d.e+-]*)$")


@dataclass(frozen=True)
class Point:
    """One point of a sweep: its method, budget, folder, arm (variant) and results."""

    method: str
    budget: float
    folder: Path
    variant: str
    results: dict[str, Any]


def load(folder: str | Path) -> tuple[list[Point], dict[str, Any], list[str]]:
    """The finished points of a sweep folder, by method then budget, the reference's results,
    and the names of the points not finished yet (no results.json, or runs missing from it:
    the rule reads mean SRs, so their methods get no budget until they finish)."""
    folder = Path(folder)
    reference = folder / REFERENCE
    if not (reference / "results.json").is_file():
        raise FileNotFoundError(
            f"{folder}: no {REFERENCE}/results.json; a sweep pairs every point with one "
            f"reference arm in {reference}"
        )
    points, pending = [], []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and p.name != REFERENCE):
        match = POINT.match(sub.name)
        if not match:
            raise ValueError(
                f"{sub}: not a sweep point; a point is a folder <method>-<budget> (e.g. "
                f"freelb-0.03) holding an ablation's results.json"
            )
        results = results_file.load(sub) if (sub / "results.json").is_file() else None
        if results is None or not all(r.get("summary") for r in results["runs"]):
            pending.append(sub.name)
            continue
        variants = results["config"]["variants"]
        if len(variants) != 1:
            raise ValueError(f"{sub}: a point runs one arm, this one {len(variants)}")
        budget = float(match["budget"])
        points.append(Point(match["method"], budget, sub, variants[0], results))
    points.sort(key=lambda p: (p.method, p.budget))
    plan = folder / PLAN
    if plan.is_file():
        planned = json.loads(plan.read_text())
        names = {f"{method}-{b:g}" for method, budgets in planned.items() for b in budgets}
        started = {p.folder.name for p in points} | set(pending)
        pending = sorted(set(pending) | (names - started))  # and those not started yet
    return points, results_file.load(reference), pending


def rows(points: list[Point], reference: dict[str, Any]) -> list[dict[str, Any]]:
    """Per point: its mean SR with its interval, and its paired SR difference from the
    reference arm (`paired.difference`: interval, p and MDE)."""
    ref = reference["config"]["variants"][0]
    out = []
    for point in points:
        merged = report.merge(point.results, reference, str(point.folder))
        (arm,) = [r for r in report.table_rows(merged) if r["variant"] == point.variant]
        mine, theirs = paired.paired_arrays(merged, point.variant, ref, "sr")
        out.append(
            {
                "method": point.method,
                "budget": point.budget,
                "variant": point.variant,
                "seeds": arm["seeds"],
                "sr": arm["sr"],
                "sr_ci": arm["sr_ci"],
                "vs_reference": paired.difference(mine, theirs),
            }
        )
    return out


def choose(means: Mapping[str, Mapping[float, float]]) -> dict[str, float]:
    """The rule: per method, the budget of the highest mean SR rounded to three decimals, a tie
    going to the smaller budget."""
    return {method: min(by, key=lambda b: (-round(by[b], 3), b)) for method, by in means.items()}


def format_sweep(
    table: list[dict[str, Any]], reference: dict[str, Any], pending: list[str] = ()
) -> str:
    """The sweep's two tables: SR per method and budget with the budget chosen (none yet for a
    method with a point in `pending`), then every point's paired difference from the
    reference."""
    means: dict[str, dict[float, float]] = {}
    for row in table:
        means.setdefault(row["method"], {})[row["budget"]] = row["sr"]
    waiting = {POINT.match(name)["method"] for name in pending}
    chosen = {m: (f"{b:g}" if m not in waiting else "not yet") for m, b in choose(means).items()}
    budgets = sorted({row["budget"] for row in table})
    ref = report.table_rows(reference)[0]
    split = reference["config"]["split"]
    lines = [
        f"mean SR on {split} per budget (a fraction of the clean norm r; `-`: not a point of "
        f"that method); the reference, {ref['label']}: {ref['sr']:.3f}",
        "",
        "| method | " + " | ".join(f"{b:g} r" for b in budgets) + " | chosen |",
        "| --- | " + " | ".join("---" for _ in budgets) + " | --- |",
    ]
    for method, by in means.items():
        cells = [f"{by[b]:.3f}" if b in by else "-" for b in budgets]
        lines.append(f"| {method} | {' | '.join(cells)} | {chosen[method]} |")
    lines += [
        "",
        f"paired SR difference, point - {ref['label']}, on the same seeds and episodes [95% "
        "two-level bootstrap CI]; p one-sided; MDE at 80% power",
        "",
        "| method | budget | arm | seeds | SR | difference | p | MDE |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in table:
        d = row["vs_reference"]
        if d["ci_low"] is None:
            raise ValueError(f"{row['method']}-{row['budget']:g}: one seed has no interval")
        lo, hi = row["sr_ci"]
        lines.append(
            f"| {row['method']} | {row['budget']:g} | `{row['variant']}` | {row['seeds']} | "
            f"{row['sr']:.3f} [{lo:.3f}, {hi:.3f}] | {report.format_difference(d)} | "
            f"{d['p_value']:.3f} | {d['mde']:.3f} |"
        )
    if pending:
        lines += ["", f"Not finished: {', '.join(pending)}."]
    return "\n".join(lines)
