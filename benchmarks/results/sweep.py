"""A budget sweep's tables: each method's points, each paired with one reference arm, and the
rule that picks each method's budget (docs/notes/budgets.md; the text kind's: the text guide).

A sweep is a folder of ablations, one per point, named `<method>-<budget>` (`freelb-0.03`), and
the reference's (`no-mat` for the embodied kind, `plain` for text), all on the same split,
seeds and units. A point holds one arm, which is paired with the reference arm
(`estimates.merge`), unit by unit within a seed, on the kind's first metric (SR; held-out
accuracy). An optional `plan.json` ({method: [budgets]}) names the points planned, so that a
point not started yet counts as unfinished and its method gets no budget before it has run.

The rule: a method's budget is the point with the highest mean of that metric, a tie at three
decimals going to the smaller budget. `edge` says whether the choice is interior (a point with
a lower mean on each side) or at an end of the method's grid; `placements` adds the floor (a
choice at the lowest point that cannot be told from the reference, `at_floor`), and the page
names the next point (`asked_for`) for a choice at an end that is not at the floor.

>>> choose({"moment": {0.003: 0.3504, 0.03: 0.3496}, "r3f": {0.0003: 0.31, 0.003: 0.3102}})
{'moment': 0.003, 'r3f': 0.0003}
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.kinds import kind_of
from benchmarks.results import estimates, report, store
from benchmarks.results.plots import pyplot
from benchmarks.stats import paired
from benchmarks.stats.metrics import robust_metric
from mat.shared.atomic import read_json

REFERENCES = ("no-mat", "plain")  # the folder of the reference arm: the embodied kind's, text's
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
    found = [folder / name for name in REFERENCES if (folder / name / "results.json").is_file()]
    if len(found) != 1:
        names = " or ".join(f"{name}/results.json" for name in REFERENCES)
        raise FileNotFoundError(
            f"{folder}: {'no' if not found else 'more than one'} {names}; a sweep pairs every "
            "point with one reference arm there"
        )
    reference = found[0]
    points, pending = [], []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and p.name not in REFERENCES):
        match = POINT.match(sub.name)
        if not match:
            raise ValueError(
                f"{sub}: not a sweep point; a point is a folder <method>-<budget> (e.g. "
                f"freelb-0.03) holding an ablation's results.json"
            )
        results = store.load(sub) if (sub / "results.json").is_file() else None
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
        fix = "restore it from git, or delete it to report only the points started"
        planned = read_json(plan, fix)
        names = {f"{method}-{b:g}" for method, budgets in planned.items() for b in budgets}
        started = {p.folder.name for p in points} | set(pending)
        pending = sorted(set(pending) | (names - started))  # and those not started yet
    return points, store.load(reference), pending


def metric(reference: dict[str, Any]) -> str:
    """What the sweep chooses by: the kind's first metric (SR; held-out accuracy)."""
    return estimates.main_metrics(reference)[0]


def rows(points: list[Point], reference: dict[str, Any]) -> list[dict[str, Any]]:
    """Per point: its mean of the sweep's `metric` (`value`) with its interval, its paired
    difference from the reference arm (`paired.difference`: interval, p and MDE), its robust
    accuracy per radius where measured (`robust`: metric -> (mean, interval)) and that
    accuracy's paired difference from the reference arm's (`robust_vs_reference`)."""
    ref, name = reference["config"]["variants"][0], metric(reference)
    out = []
    for point in points:
        merged = estimates.merge(point.results, reference, str(point.folder))
        (arm,) = [r for r in estimates.table_rows(merged) if r["variant"] == point.variant]
        mine, theirs = paired.paired_arrays(merged, point.variant, ref, name)
        robust = {m: (arm[m], arm[m + "_ci"]) for m in estimates.robust_columns(merged)}
        robust = {m: v for m, v in robust.items() if v[0] is not None}
        robust_vs = {
            m: paired.difference(*paired.paired_arrays(merged, point.variant, ref, m))
            for m in robust
        }
        out.append(
            {
                "method": point.method,
                "budget": point.budget,
                "variant": point.variant,
                "seeds": arm["seeds"],
                "metric": name,
                "value": arm[name],
                "value_ci": arm[name + "_ci"],
                "robust": robust,
                "vs_reference": paired.difference(mine, theirs),
                "robust_vs_reference": robust_vs,
            }
        )
    return out


def choose(means: Mapping[str, Mapping[float, float]]) -> dict[str, float]:
    """The rule: per method, the budget of the highest mean rounded to three decimals, a tie
    going to the smaller budget."""
    return {method: min(by, key=lambda b: (-round(by[b], 3), b)) for method, by in means.items()}


def edge(by: Mapping[float, float], chosen: float) -> str:
    """Where the chosen budget lies in its method's grid: "interior" (a point on each side
    with a lower mean, at three decimals), else "lowest" or "highest" (no lower point on that
    side: the grid should go on there, or stop at a floor that is stated), or "only".

    >>> edge({0.001: 0.30, 0.003: 0.35, 0.01: 0.31}, 0.003)
    'interior'
    >>> edge({0.001: 0.36, 0.003: 0.35}, 0.001)
    'lowest'
    """
    if len(by) == 1:
        return "only"
    best = round(by[chosen], 3)
    below = [b for b in by if b < chosen and round(by[b], 3) < best]
    above = [b for b in by if b > chosen and round(by[b], 3) < best]
    if below and above:
        return "interior"
    return "lowest" if not below else "highest"


def at_floor(difference: Mapping[str, Any]) -> bool:
    """Whether a point cannot be told from the reference: the 95% interval of its paired
    difference (`paired.difference`) contains 0, or, with no variation, the difference is 0.
    A choice at the lowest point of its grid stands there ("best at the floor") only then;
    otherwise the grid goes a step lower (docs/notes/budgets.md).

    >>> at_floor({"delta": 0.02, "ci_low": -0.01, "ci_high": 0.05, "no_variation": False})
    True
    """
    if difference.get("no_variation"):
        return difference["delta"] == 0
    return difference["ci_low"] <= 0 <= difference["ci_high"]


LADDER = sorted(round(m * 10.0**e, 12) for e in range(-9, 4) for m in (1, 3))  # 1-3-10


def next_step(budget: float, down: bool) -> float:
    """The grid's next budget below (`down`) or above `budget`, on the 1-3-10 ladder.

    >>> next_step(0.0003, down=True), next_step(0.0001, down=True), next_step(0.3, down=False)
    (0.0001, 3e-05, 1.0)
    """
    if down:
        return max(b for b in LADDER if b < budget * (1 - 1e-9))
    return min(b for b in LADDER if b > budget * (1 + 1e-9))


def asked_for(placed: Mapping[str, tuple[float, str]]) -> dict[str, float]:
    """method -> the point the rule asks for next (`next_step`), for each choice of `placed`
    (`placements`) at an end of its grid that is not at the floor.

    >>> asked_for({"fgm": (0.0003, "lowest"), "r3f": (0.0003, "floor"), "pgd": (0.3, "highest")})
    {'fgm': 0.0001, 'pgd': 1.0}
    """
    ends = {m: v for m, v in placed.items() if v[1] in ("lowest", "highest")}
    return {m: next_step(budget, where == "lowest") for m, (budget, where) in ends.items()}


def placements(table: list[dict[str, Any]]) -> dict[str, tuple[float, str]]:
    """method -> (its chosen budget, where it lies): `edge`'s, except that a choice at the
    lowest point that `at_floor` says cannot be told from the reference is "floor"."""
    means = means_of(table)
    by_point = {(row["method"], row["budget"]): row for row in table}
    out = {}
    for method, budget in choose(means).items():
        where = edge(means[method], budget)
        if where == "lowest" and at_floor(by_point[method, budget]["vs_reference"]):
            where = "floor"
        out[method] = (budget, where)
    return out


def _chosen(budget: float, where: str) -> str:
    """A chosen budget as the table shows it, with where it lies when not interior."""
    if where == "only":
        return f"{budget:g} (its only point)"
    if where == "floor":
        return f"{budget:g} (best at the floor)"
    return f"{budget:g}" + ("" if where == "interior" else f" ({where} of its grid)")


def means_of(table: list[dict[str, Any]]) -> dict[str, dict[float, float]]:
    """method -> budget -> mean of the sweep's metric, from `rows`."""
    means: dict[str, dict[float, float]] = {}
    for row in table:
        means.setdefault(row["method"], {})[row["budget"]] = row["value"]
    return means


def format_sweep(
    table: list[dict[str, Any]],
    reference: dict[str, Any],
    pending: list[str] = (),
    frontiers: Sequence[str] = (),
) -> str:
    """The sweep's two tables: SR per method and budget with the budget chosen (none yet for a
    method with a point in `pending`), then every point's paired difference from the
    reference; and for each robust metric in `frontiers` (a frontier drawn), its question
    answered (`frontier_answer`)."""
    for row in table:  # the floor and the tables read every point's interval
        d = row["vs_reference"]
        if d["ci_low"] is None and not d.get("no_variation"):
            raise ValueError(f"{row['method']}-{row['budget']:g}: one seed has no interval")
    means = means_of(table)
    waiting = {POINT.match(name)["method"] for name in pending}
    placed = {m: v for m, v in placements(table).items() if m not in waiting}
    chosen = {m: "not yet" if m in waiting else _chosen(*placed[m]) for m in means}
    budgets = sorted({row["budget"] for row in table})
    name = metric(reference)
    label, units = estimates.metric_label(name), kind_of(reference).unit + "s"
    ref = estimates.table_rows(reference)[0]
    split = reference["config"]["split"]
    lines = [
        f"mean {label} on {split} per budget (a fraction of the clean norm r; `-`: not a point "
        f"of that method); the reference, {ref['label']}: {ref[name]:.3f}",
        "",
        "| method | " + " | ".join(f"{b:g} r" for b in budgets) + " | chosen |",
        "| --- | " + " | ".join("---" for _ in budgets) + " | --- |",
    ]
    for method, by in means.items():
        cells = [f"{by[b]:.3f}" if b in by else "-" for b in budgets]
        lines.append(f"| {method} | {' | '.join(cells)} | {chosen[method]} |")
    lines += [
        "",
        f"paired {label} difference, point - {ref['label']}, on the same seeds and {units} "
        "[95% two-level bootstrap CI]; p one-sided; MDE at 80% power",
        "",
        f"| method | budget | arm | seeds | {label} | difference | p | MDE |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in table:
        d = row["vs_reference"]
        lo, hi = row["value_ci"]
        power = "- | -" if d.get("no_variation") else f"{d['p_value']:.3f} | {d['mde']:.3f}"
        lines.append(
            f"| {row['method']} | {row['budget']:g} | `{row['variant']}` | {row['seeds']} | "
            f"{row['value']:.3f} [{lo:.3f}, {hi:.3f}] | {report.format_difference(d)} | {power} |"
        )
    flat = [f"{r['method']} {r['budget']:g}" for r in table if r["vs_reference"]["no_variation"]]
    if flat:
        lines += [
            "",
            f"No variation ({', '.join(flat)}): the point differs from {ref['label']} by the "
            f"same amount on every one of its {units} in every seed, so it has no interval, p or "
            "MDE.",
        ]
    if pending:
        lines += ["", f"Not finished: {', '.join(pending)}."]
    steps = asked_for(placed)
    if steps:
        lines += [
            "",
            "The rule asks for a point more (a choice at an end of its grid, not at the "
            f"floor): {', '.join(f'{m} at {b:g} r' for m, b in steps.items())}.",
        ]
    for robust in frontiers:
        lines += ["", frontier_answer(table, robust, ref["label"])]
    return "\n".join(lines)


CONTROL = "random"  # the method drawn in every panel of the frontier: noise of the same size
OWN = "own"  # the frontier's robust accuracy at each point's own budget, its training radius


def robust_at(row: Mapping[str, Any], robust: str) -> str:
    """The robust metric the frontier reads for `row`: `robust` itself, or, for `OWN`, robust
    accuracy at the row's own budget.

    >>> robust_at({"budget": 0.003}, "own"), robust_at({"budget": 0.003}, "rob@0.1")
    ('rob@0.003', 'rob@0.1')
    """
    return robust_metric(row["budget"]) if robust == OWN else robust


def frontier_label(robust: str) -> str:
    """The frontier's robust accuracy in words: "acc. at 0.1 r", or at each point's own budget."""
    return "acc. at each point's own budget" if robust == OWN else estimates.metric_label(robust)


def _above(d: Mapping[str, Any]) -> bool:  # the interval lies above 0 (no variation: > 0)
    return d["delta"] > 0 if d.get("no_variation") else d["ci_low"] > 0


def _not_worse(d: Mapping[str, Any]) -> bool:  # the interval reaches above 0 (no variation: >= 0)
    return d["delta"] >= 0 if d.get("no_variation") else d["ci_high"] > 0


def frontier_answer(table: list[dict[str, Any]], robust: str, against: str) -> str:
    """The frontier's question in one line, read from the same pairs the picture draws: which
    budgets are more robust than the reference (the robust difference's interval above 0) and
    not shown worse in the sweep's metric (its interval reaching above 0), each with both
    differences (`against`: the reference's label); the lower end of the metric's interval
    says how much worse it could be.

    >>> d = {"delta": 0.02, "ci_low": 0.01, "ci_high": 0.03, "no_variation": False}
    >>> row = {"method": "moment", "budget": 0.001, "metric": "sr", "vs_reference": d,
    ...        "robust_vs_reference": {"rob@0.1": d}}
    >>> frontier_answer([row], "rob@0.1", "w/o MAT").split(": ", 1)[1]
    'moment 0.001 r (robust +0.020 [+0.010, +0.030]; SR +0.020 [+0.010, +0.030]).'
    """
    measured = [
        (row, row["robust_vs_reference"][robust_at(row, robust)])
        for row in table
        if robust_at(row, robust) in row["robust_vs_reference"]
    ]
    label = estimates.metric_label(table[0]["metric"]) if table else ""
    found = ", ".join(
        f"{row['method']} {row['budget']:g} r (robust {report.format_difference(rob)}; "
        f"{label} {report.format_difference(row['vs_reference'])})"
        for row, rob in measured
        if _above(rob) and _not_worse(row["vs_reference"])
    )
    return (
        f"More robust than {against} in {frontier_label(robust)} (interval above 0) and not shown "
        f"worse in {label} (interval reaching above 0), of the {len(measured)} points that "
        f"measured it: {found or 'none'}."
    )


def plot_frontier(
    table: list[dict[str, Any]], reference: dict[str, Any], path: str | Path, robust: str
) -> bool:
    """The trade-off each budget buys, as a PNG of one panel per method: each budget a point,
    its paired difference from the reference arm in the sweep's metric (held-out accuracy,
    SR) against its paired difference in robust accuracy at one radius (`robust`, a metric
    name such as "rob@0.01", or `OWN`: each point at its own budget), both with their 95%
    intervals, the budgets joined in order.
    The reference arm is the origin; the random control's points (noise of the same size),
    where the sweep has them, are drawn grey in every other panel. A point above and right of
    the origin, its intervals clear of the dashed lines, is both more robust and better.
    Differences, not means: the seeds move every arm together far more than one arm moves
    from another, so unpaired intervals would hide what the pairs show. False without
    matplotlib, or when no point measured `robust`."""
    points = [row for row in table if robust_at(row, robust) in row["robust_vs_reference"]]
    if not points:
        return False
    plt = pyplot()
    if plt is None:
        return False
    methods = list(dict.fromkeys(row["method"] for row in points))
    columns = min(4, len(methods))
    lines = -(-len(methods) // columns)
    fig, axes = plt.subplots(lines, columns, figsize=(3.2 * columns, 2.9 * lines), sharex=True,
                             sharey=True, layout="constrained", squeeze=False)  # fmt: skip
    tab10 = plt.get_cmap("tab10").colors
    colours = [c for i, c in enumerate(tab10) if i != 7]  # tab10's 8th is the control's grey
    for i, method in enumerate(methods):
        ax = axes.flat[i]
        ax.axhline(0, color="0.5", lw=0.8, ls="--")
        ax.axvline(0, color="0.5", lw=0.8, ls="--")
        if method != CONTROL and CONTROL in methods:
            _frontier_line(ax, points, CONTROL, robust, "0.65", labels=False)
        _frontier_line(ax, points, method, robust, colours[i % 9], labels=True)
        ax.plot([0], [0], "*", ms=10, color="k")
        ax.set_title(method, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(methods) :]:
        ax.set_visible(False)
    name = metric(reference)
    ref, split = estimates.table_rows(reference)[0], reference["config"]["split"]
    fig.supxlabel(
        f"{frontier_label(robust)} - {ref['label']}'s, on {split} "
        f"(L2 PGD on {kind_of(reference).attacked})",
        fontsize=9,
    )
    fig.supylabel(f"{estimates.metric_label(name)} - {ref['label']}'s, on {split}", fontsize=9)
    control = f"; grey: the {CONTROL} control" if CONTROL in methods else ""
    fig.suptitle(
        f"each budget (labels: a fraction of r), paired with {ref['label']} (the star) on the "
        f"same seeds and {kind_of(reference).unit}s, 95% two-level CIs{control}",
        fontsize=9,
    )
    from mat.shared.atomic import atomic_open

    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)
    return True


def _frontier_line(ax, points, method: str, robust: str, colour, labels: bool) -> None:
    """One method's budgets in one panel of the frontier, in budget order."""
    rows = sorted((r for r in points if r["method"] == method), key=lambda r: r["budget"])
    x = [r["robust_vs_reference"][robust_at(r, robust)] for r in rows]
    y = [r["vs_reference"] for r in rows]
    alpha = 0.9 if labels else 0.6
    ax.errorbar([d["delta"] for d in x], [d["delta"] for d in y], xerr=_bars(x), yerr=_bars(y),
                fmt="o-", ms=3, lw=1, capsize=2, color=colour, alpha=alpha)  # fmt: skip
    if labels:
        for r, dx, dy in zip(rows, x, y):
            ax.annotate(f"{r['budget']:g}", (dx["delta"], dy["delta"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points", color=colour)  # fmt: skip


def _bars(differences: list[dict[str, Any]]) -> list[list[float]]:
    """Matplotlib's (below, above) error bars of paired differences; none for a difference
    with no interval (no variation, or one seed)."""
    below = [0.0 if d["ci_low"] is None else d["delta"] - d["ci_low"] for d in differences]
    above = [0.0 if d["ci_high"] is None else d["ci_high"] - d["delta"] for d in differences]
    return [below, above]
