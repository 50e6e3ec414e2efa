"""Results are data first: `results.json` -> the paper's Table 1 layout, CSV, markdown, a plot.

Everything here reads the results alone, so `dialmat report RESULTS` re-renders a finished (or
half-finished) ablation without the runs. Confidence intervals are 95% percentile bootstraps
over seeds (rliable's way: resample the seeds of a variant, take the mean).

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

from encoders.atomic import atomic_open, atomic_write_text

METRICS = ("sr", "pwsr", "questions_per_episode")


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
    """Per variant, in the table's order (the variants' registration order): seeds done, and
    each metric's mean and CI; the label and the paper's numbers come from results.json."""
    runs = results["runs"]
    rows = []
    for variant in _variants(results):
        name = variant["name"]
        done = [r for r in runs if r["variant"] == name and r.get("summary")]
        if not done:
            continue
        row = {"variant": name, "label": variant["label"], "seeds": len(done)}
        for m in METRICS:
            values = [r["summary"][m] for r in sorted(done, key=lambda r: r["seed"])]
            row[m] = float(np.mean(values))
            row[f"{m}_ci"] = bootstrap_ci(values)
            row[f"{m}_values"] = values
        row["paper"] = tuple(variant["paper"]) if variant["paper"] else None
        rows.append(row)
    return rows


def _variants(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Each variant's name, label and paper numbers, in the table's order. A results.json of
    format 1 (before they were recorded) takes them from the variants registered now."""
    if "variants" in results:
        return results["variants"]
    return variant_rows(results["config"]["variants"])


def variant_rows(names: Sequence[str]) -> list[dict[str, Any]]:
    """Name, Table 1 label and the paper's numbers of each variant in `names`, in the order
    the variants registered (the table's); a name no plugin registers now keeps its name."""
    from policies.variants import variant_infos

    known = [e for e in variant_infos() if e.name in names]
    rows = [{"name": e.name, "label": e.label or e.name, "paper": e.paper} for e in known]
    seen = {e.name for e in known}
    return rows + [{"name": n, "label": n, "paper": None} for n in names if n not in seen]


def format_table(results: dict[str, Any]) -> str:
    """The table as printed and as written to results.md."""
    cfg = results["config"]
    lines = [
        f"{cfg['split']} of preset {cfg['preset']!r}: mean over seeds [95% bootstrap CI]; "
        f"questioner {cfg['questioner']}",
        "",
        "| method | seeds | SR | PWSR | questions / episode | paper SR / PWSR |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in table_rows(results):
        cells = [
            f"{row[m]:.3f} [{row[m + '_ci'][0]:.3f}, {row[m + '_ci'][1]:.3f}]"
            for m in ("sr", "pwsr")
        ]
        paper = "{:.2f} / {:.2f}".format(*row["paper"]) if row["paper"] else "-"
        lines.append(
            f"| {row['label']} (`{row['variant']}`) | {row['seeds']} | {cells[0]} | {cells[1]} "
            f"| {row['questions_per_episode']:.2f} | {paper} |"
        )
    return "\n".join(lines)


def write_csv(results: dict[str, Any], path: str | Path) -> None:
    """One row per run: variant, seed and its summary metrics."""
    keys = ["variant", "seed", "episodes", "sr", "pwsr", "plw_sr", "questions_per_episode"]
    keys += ["invalid_question_rate", "mean_fails"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for run in results["runs"]:
        if run.get("summary"):
            writer.writerow(
                {
                    "variant": run["variant"],
                    "seed": run["seed"],
                    **{k: run["summary"][k] for k in keys[2:]},
                }
            )
    atomic_write_text(path, buffer.getvalue())


def plot(results: dict[str, Any], path: str | Path) -> bool:
    """Bars of SR and PWSR per variant with their CIs, as a PNG; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    rows = table_rows(results)
    fig, axes = plt.subplots(1, 2, figsize=(10, 0.5 * len(rows) + 1.8), sharey=True)
    y = np.arange(len(rows))
    for ax, metric, title in zip(axes, ("sr", "pwsr"), ("SR", "PWSR")):
        values = [r[metric] for r in rows]
        lo = [r[metric] - r[metric + "_ci"][0] for r in rows]
        hi = [r[metric + "_ci"][1] - r[metric] for r in rows]
        ax.barh(y, values, xerr=[lo, hi], color="#4c72b0", capsize=3)
        for i, r in enumerate(rows):  # every seed's value, so 3 seeds are not read as many
            ax.plot(r[metric + "_values"], [i] * len(r[metric + "_values"]), "k.", ms=4)
        ax.set_title(f"{title} on {results['config']['split']}")
        ax.set_xlim(0, 1)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, [r["label"] for r in rows])
    axes[0].invert_yaxis()
    fig.suptitle(f"dialmat ablation, preset {results['config']['preset']!r} (95% bootstrap CI)")
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)
    return True


def render(results: dict[str, Any], out: str | Path) -> list[Path]:
    """results.md, results.csv and results.png next to results.json; the paths written."""
    out = Path(out)
    written = [atomic_write_text(out / "results.md", format_table(results) + "\n")]
    write_csv(results, out / "results.csv")
    written.append(out / "results.csv")
    if plot(results, out / "results.png"):
        written.append(out / "results.png")
    return written
