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
import hashlib
import io
import json
import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import paired
from benchmarks.metrics import EpisodeOutcome, summarize
from encoders.shared.atomic import atomic_open, atomic_write_text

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
        for m in METRICS:
            values = [r["summary"][m] for r in done]
            row[m] = float(np.mean(values)) if values else None
            row[f"{m}_ci"] = _arm_ci(results, name, m, values) if len(values) > 1 else None
            row[f"{m}_values"] = values
        row["paper"] = tuple(variant["paper"]) if variant["paper"] else None
        rows.append(row)
    return rows


def _arm_ci(results, variant: str, metric: str, values: list[float]) -> tuple[float, float]:
    """Two-level bootstrap where every run kept its episodes; the seeds' bootstrap otherwise."""
    runs = [r for r in results["runs"] if r["variant"] == variant and r.get("summary")]
    if metric in paired.METRICS and all(r.get("episodes") for r in runs):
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
    merged["variants"] = [rows[row["name"]] for row in variant_rows(list(rows))]  # table order
    merged["runs"] = [*results["runs"], *other["runs"]]
    merged.pop("comparisons", None)  # of the arms before the merge
    return merged


# The compact form of results.json, for committing: the episodes' keys and expert lengths once
# (every run of a split shares them), one config per variant (its runs differ only in the seed),
# each run's outcomes as columns, and no summary that its episodes give again. Lossless:
# `expand(compact(r)) == r`, checked before `compact` returns.
SEEDED = ("seed", "train.seed", "questioner.seed")  # what resolve(seed=) sets in a run's config
COLUMNS = ("success", "steps", "questions", "invalid_questions", "fails")  # per run
SHARED = ("key", "expert_steps")  # per episode, the same in every run


def compact(results: dict[str, Any]) -> dict[str, Any]:
    """`results` in columns (what `compact_json` writes); what a run does not share (another
    config, other episodes, a summary its episodes do not give) stays in that run's row.

    >>> outcomes = [EpisodeOutcome("t:0", True, steps=3, expert_steps=2)]
    >>> run = {"variant": "a", "seed": 0, "summary": summarize(outcomes),
    ...        "episodes": [o.to_dict() for o in outcomes]}
    >>> data = compact({"runs": [run]})
    >>> data["episodes"], data["runs"][0]["success"], data["runs"][0]["steps"]
    ({'key': ['t:0'], 'expert_steps': [2]}, [1], [3])
    >>> expand(data) == {"runs": [run]}
    True
    """
    runs = results["runs"]
    first = next((r["episodes"] for r in runs if r.get("episodes")), [])
    shared = {c: [e[c] for e in first] for c in SHARED}
    configs: dict[str, Any] = {}
    rows = []
    for run in runs:
        row = {"variant": run["variant"], "seed": run["seed"]}  # first, to read; other keys kept
        row |= {k: v for k, v in run.items() if k not in ("config", "summary", "episodes")}
        if "config" in run:
            base = configs.setdefault(run["variant"], _seeded(run["config"], None))
            if _seeded(base, run["seed"]) != run["config"]:
                row["config"] = run["config"]
        episodes = run.get("episodes") or []
        own = {c: [e[c] for e in episodes] for c in (*SHARED, *COLUMNS)}
        row |= {c: own[c] for c in SHARED if episodes and own[c] != shared[c]}
        row |= {c: [int(v) for v in own[c]] for c in COLUMNS if episodes}
        if run.get("summary") and (not episodes or _summary(own) != run["summary"]):
            row["summary"] = run["summary"]
        rows.append(row)
    out = {"layout": "columns", "full_sha256": _sha256(results)}
    out |= {k: v for k, v in results.items() if k != "runs"}
    out |= {"configs": configs, "episodes": shared, "runs": rows}
    if expand(out) != results:
        raise ValueError("these results do not survive the compact form: keep results.json")
    return out


def expand(data: dict[str, Any]) -> dict[str, Any]:
    """results.json as the runner writes it, from `compact`'s form (or as it is, if full)."""
    if data.get("layout") != "columns":
        return data
    runs = []
    for row in data["runs"]:
        run = {k: v for k, v in row.items() if k not in (*SHARED, *COLUMNS)}
        if "config" not in run and row["variant"] in data["configs"]:
            run["config"] = _seeded(data["configs"][row["variant"]], row["seed"])
        if "success" in row:
            columns = data["episodes"] | {c: row[c] for c in (*SHARED, *COLUMNS) if c in row}
            run["episodes"] = [o.to_dict() for o in _outcomes(columns)]
            run.setdefault("summary", _summary(columns))
        runs.append(run)
    drop = ("layout", "full_sha256", "configs", "episodes", "runs")
    return {k: v for k, v in data.items() if k not in drop} | {"runs": runs}


def compact_json(data: dict[str, Any], indent: str = "") -> str:
    """JSON with every list of numbers (a run's column) and every flat record on one line, so
    that the file reads and diffs a line per column.

    >>> print(compact_json({"run": {"seed": 0, "steps": [3, 9]}, "machine": {"cpus": 2}}))
    {
      "run": {
        "seed": 0,
        "steps": [3,9]
      },
      "machine": {"cpus": 2}
    }
    """
    children = data.values() if isinstance(data, dict) else data if isinstance(data, list) else ()
    if not any(isinstance(v, dict | list) for v in children):  # one line; a column without spaces
        return json.dumps(data, separators=(",", ":") if isinstance(data, list) else None)
    inner = indent + "  "
    if isinstance(data, dict):
        items = [f"{inner}{json.dumps(k)}: {compact_json(v, inner)}" for k, v in data.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    return "[\n" + ",\n".join(inner + compact_json(v, inner) for v in data) + f"\n{indent}]"


def write_compact(results: dict[str, Any], path: str | Path) -> Path:
    """`compact(results)` as `compact_json` to `path`; the path."""
    return atomic_write_text(path, compact_json(compact(results)) + "\n")


def load(path: str | Path) -> dict[str, Any]:
    """An ablation's results from its folder or results file, full or compact, in full form."""
    path = Path(path)
    return expand(json.loads((path / "results.json" if path.is_dir() else path).read_text()))


def _outcomes(columns: dict[str, list]) -> list[EpisodeOutcome]:
    rows = zip(*(columns[c] for c in (*SHARED, *COLUMNS)))
    return [
        EpisodeOutcome(key, bool(success), steps, expert, fails, questions, invalid_questions)
        for key, expert, success, steps, questions, invalid_questions, fails in rows
    ]


def _summary(columns: dict[str, list]) -> dict[str, float]:
    return summarize(_outcomes(columns))


def _seeded(config: dict[str, Any], seed: int | None) -> dict[str, Any]:
    """`config` with the fields the seed sets given `seed` (None: taken out)."""
    out = json.loads(json.dumps(config))  # a deep copy
    for path in SEEDED:
        *parents, name = path.split(".")
        node = out
        for parent in parents:
            node = node.get(parent, {})  # a missing section: a throwaway dict
        if seed is None:
            node.pop(name, None)
        else:
            node[name] = seed
    return out


def _sha256(results: dict[str, Any]) -> str:
    """Of results.json as the runner writes it (indented, keys sorted): the file this came from."""
    text = json.dumps(results, indent=2, sort_keys=True) + "\n"
    return hashlib.sha256(text.encode()).hexdigest()


def comparisons(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The paired differences results.json holds, or computed now (an older results.json)."""
    if "comparisons" in results:
        return results["comparisons"]
    return paired.compare(results)


def _labels(results: dict[str, Any]) -> dict[str, str]:
    return {v["name"]: v["label"] for v in _variants(results)}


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
    """The tables as printed and as written to results.md: the arms, then their differences."""
    tables = [format_arms(results)]
    pairs = comparisons(results)
    if pairs:
        tables.append(format_comparisons(pairs, _labels(results)))
    return "\n\n".join(tables)


def format_arms(results: dict[str, Any]) -> str:
    """The arms' table (the paper's Table 1 layout), with a line naming the unfinished runs."""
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
    missing = [
        f"{r['variant']} seed {', '.join(map(str, r['missing']))}" for r in rows if r["missing"]
    ]
    if missing:
        count = sum(len(r["missing"]) for r in rows)
        planned = sum(r["planned"] for r in rows)
        lines += [
            "",
            f"Partial: {count} of {planned} runs have not finished ({'; '.join(missing)}); "
            "their rows hold the seeds that have.",
        ]
    return "\n".join(lines)


def format_comparisons(rows: Sequence[dict[str, Any]], labels: dict[str, str]) -> str:
    """The paired table as printed and written to results.md, with the power line when an MDE
    is above the target."""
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
            stats = f"{_difference(r)} | {r['p_value']:.3f} | {r['mde']:.3f}"
        lines.append(
            f"| {labels.get(r['variant'], r['variant'])} | "
            f"{labels.get(r['reference'], r['reference'])} | {r['metric'].upper()} | "
            f"{stats} | {r['seeds']} x {r['episodes']} |"
        )
    weak = [r for r in rows if r["mde"] is not None and r["mde"] > paired.MDE_TARGET]
    if weak:
        lines += ["", power_line(rows)]
    return "\n".join(lines)


def power_line(rows: Sequence[dict[str, Any]]) -> str:
    """What the comparisons' MDEs say of the ablation's power against `paired.MDE_TARGET`."""
    mdes = [r["mde"] for r in rows if r["mde"] is not None]
    weak = [m for m in mdes if m > paired.MDE_TARGET]
    if not mdes:
        return "Power: no comparison has two seeds, so none has an interval or an MDE."
    if not weak:
        return (
            f"Power: every comparison can detect a difference of {paired.MDE_TARGET} (their "
            f"MDE is at most {max(mdes):.3f})."
        )
    return (
        f"Too little power: {len(weak)} of {len(rows)} comparisons cannot detect a "
        f"difference of {paired.MDE_TARGET} (their MDE is up to {max(weak):.3f}); an interval "
        f"that contains 0 there is no evidence of no effect. More seeds and episodes shrink it."
    )


def _difference(r: dict[str, Any]) -> str:
    return f"{r['delta']:+.3f} [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]"


def format_page(
    results: dict[str, Any],
    sources: Sequence[tuple[Path, dict[str, Any]]],
    command: str,
    page: Path,
    notes: str | None = None,
) -> str:
    """A results page in markdown, every number on it from `results`: the arms of `sources`
    ((results file, its contents) of each ablation, merged). A title, `command` (what makes the
    page again), each ablation's command and setup, the headline differences, `notes` (hand-
    written, verbatim), the arms, the paired differences and the power line."""
    cfg, pairs, labels = results["config"], comparisons(results), _labels(results)
    links = ", ".join(f"[{_link(p, page)}]({_link(p, page)})" for p, _ in sources)
    lines = [
        f"# Results of the `{cfg['preset']}` preset on {cfg['split']}",
        "",
        f"Generated by `{command}` from {links}: every number on this page comes from the "
        "data. Edit the data or the notes, not the page.",
        "",
        "## What was run",
        "",
    ]
    for path, source in sources:
        lines += ["```bash", ablate_command(source, path), "```", "", *_setup(source), ""]
    lines += ["## Headline", "", *_headline(pairs, labels), ""]
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    lines += ["## Arms", "", format_arms(results), ""]
    if pairs:
        lines += ["## Paired differences", "", format_comparisons(pairs, labels), ""]
        if not any(r["mde"] is not None and r["mde"] > paired.MDE_TARGET for r in pairs):
            lines += [power_line(pairs), ""]  # the table has the line when power is short
    return "\n".join(lines)


def write_page(page: Path, results: dict[str, Any], sources, command: str, notes=None) -> Path:
    """`format_page` to `page`; the path."""
    return atomic_write_text(page, format_page(results, sources, command, page, notes))


def ablate_command(results: dict[str, Any], path: Path) -> str:
    """The `dialmat ablate` command that runs these results again, every option explicit, into
    results/NAME (NAME: the folder of results.json at `path`)."""
    cfg = results["config"]
    name = path.parent.name if path.name == "results.json" else path.stem
    references = dict.fromkeys(c["reference"] for c in results.get("comparisons", []))
    parts = [
        f"dialmat ablate --preset {cfg['preset']} --out results/{name}",
        f"--split {cfg['split']} --questioner {cfg['questioner']}",
        f"--variants {','.join(cfg['variants'])}",
        f"--seeds {','.join(map(str, cfg['seeds']))}",
        *(f"--set {shlex.quote(f'{k}={v}')}" for k, v in _assignments(cfg["overrides"])),
    ]
    if references:
        parts.append(f"--compare-to {','.join(references)}")
    return " \\\n    ".join(parts)


def _assignments(overrides: dict[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    """Nested overrides as --set's KEY=VALUE pairs (VALUE JSON, a string bare)."""
    out = []
    for key, value in overrides.items():
        if isinstance(value, dict):
            out += _assignments(value, f"{prefix}{key}.")
        else:
            out.append((prefix + key, value if isinstance(value, str) else json.dumps(value)))
    return out


def _setup(results: dict[str, Any]) -> list[str]:
    """What an ablation ran, and on what: arms, seeds and episodes; software and machine."""
    cfg, runs = results["config"], [r for r in results["runs"] if r.get("episodes")]
    episodes = {tuple(e["key"] for e in r["episodes"]) for r in runs}
    size = f"{cfg['split']} episodes, not the same ones in every run"
    if len(episodes) == 1:
        size = f"{len(next(iter(episodes)))} {cfg['split']} episodes, the same in every run"
    arms = f"{len(cfg['variants'])} arms x {len(cfg['seeds'])} seeds x {size}"
    versions = ", ".join(f"{k} {v}" for k, v in results.get("versions", {}).items())
    machine = results.get("machine", {})
    lines = [f"- {arms}; questioner {cfg['questioner']}"]
    if len(runs) < len(results["runs"]):
        lines.append(f"- {len(runs)} of {len(results['runs'])} runs finished")
    if versions:
        lines.append(f"- {versions}; {machine.get('cpus')} CPUs, {machine.get('platform')}")
    return lines


def _headline(pairs: Sequence[dict[str, Any]], labels: dict[str, str]) -> list[str]:
    """One line per compared pair, its metrics' differences and intervals; then the intervals
    that exclude 0."""
    if not pairs:
        return ["No arms were compared."]
    by_pair: dict[tuple[str, str], list[str]] = {}
    for r in pairs:
        estimate = _difference(r) if r["ci_low"] is not None else f"{r['delta']:+.3f} (1 seed)"
        by_pair.setdefault((r["variant"], r["reference"]), []).append(
            f"{r['metric'].upper()} {estimate}"
        )
    lines = ["Paired differences, variant - reference, mean [95% CI]:", ""]
    for (variant, reference), stats in by_pair.items():
        lines.append(f"- {_pair(labels, variant, reference)}: {', '.join(stats)}")
    clear = [
        f"{_pair(labels, r['variant'], r['reference'])} {r['metric'].upper()} {_difference(r)}"
        for r in pairs
        if r["ci_low"] is not None and (r["ci_low"] > 0 or r["ci_high"] < 0)
    ]
    return lines + ["", f"Intervals that exclude 0: {'; '.join(clear) or 'none'}."]


def _pair(labels: dict[str, str], variant: str, reference: str) -> str:
    return f"{labels.get(variant, variant)} - {labels.get(reference, reference)}"


def _link(path: Path, page: Path) -> str:
    return os.path.relpath(path, page.parent)


def _cell(row: dict[str, Any], metric: str) -> str:
    if row["seeds"] == 0:
        return "not run"
    if row[metric + "_ci"] is None:
        return f"{row[metric]:.3f} (1 seed: no CI)"
    lo, hi = row[metric + "_ci"]
    return f"{row[metric]:.3f} [{lo:.3f}, {hi:.3f}]"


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


def write_comparisons_csv(results: dict[str, Any], path: str | Path) -> None:
    """One row per paired comparison (the keys of results.json's "comparisons")."""
    keys = ["variant", "reference", "metric", "delta", "ci_low", "ci_high", "p_value", "mde"]
    keys += ["seeds", "episodes"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for row in comparisons(results):
        writer.writerow({k: row[k] for k in keys})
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
    rows = table_rows(results)
    diffs = [c for c in comparisons(results) if c["metric"] == "sr" and c["ci_low"] is not None]
    height = 0.5 * max(len(rows), len(diffs)) + 2.2
    # constrained: each panel gets the room its own labels need (the differences' are long)
    fig = plt.figure(figsize=(16 if diffs else 10, height), layout="constrained")
    first = fig.add_subplot(1, 3 if diffs else 2, 1)
    axes = [first, fig.add_subplot(1, 3 if diffs else 2, 2, sharey=first)]
    for ax, metric, index in zip(axes, ("sr", "pwsr"), (0, 1)):
        _plot_arms(ax, rows, metric, index)
        ax.set_title(f"{metric.upper()} on {results['config']['split']}")
    axes[0].set_yticks(np.arange(len(rows)), [_plot_label(r) for r in rows])
    axes[0].invert_yaxis()
    plt.setp(axes[1].get_yticklabels(), visible=False)
    handles, labels = axes[1].get_legend_handles_labels()
    if handles:  # below the panels, where it hides no point
        fig.legend(handles, labels, loc="outside lower left", ncol=2, fontsize=8, frameon=False)
    if diffs:
        _plot_differences(fig.add_subplot(1, 3, 3), diffs, results)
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


def _plot_differences(ax, diffs: list[dict[str, Any]], results: dict[str, Any]) -> None:
    """Paired SR differences with their intervals, and the zero line they are read against."""
    labels = _labels(results)
    y = np.arange(len(diffs))
    delta = np.array([c["delta"] for c in diffs])
    lo = delta - np.array([c["ci_low"] for c in diffs])
    hi = np.array([c["ci_high"] for c in diffs]) - delta
    ax.errorbar(delta, y, xerr=[lo, hi], fmt="o", color="#c44e52", capsize=3)
    ax.axvline(0.0, color="k", lw=1)
    names = [f"{labels.get(c['variant'], c['variant'])} - " for c in diffs]
    ax.set_yticks(y, [n + labels.get(c["reference"], c["reference"]) for n, c in zip(names, diffs)])
    ax.invert_yaxis()
    ax.set_title("SR difference, paired")
    ax.locator_params(axis="x", nbins=5)
    ax.grid(axis="x", alpha=0.3)


def render(results: dict[str, Any], out: str | Path) -> list[Path]:
    """results.md, results.csv, comparisons.csv and results.png next to results.json; the paths
    written. Comparisons an older results.json lacks are computed once and kept in `results`."""
    out = Path(out)
    if "comparisons" not in results:  # an older results.json: bootstrap once, not per output
        results["comparisons"] = paired.compare(results)
    written = [atomic_write_text(out / "results.md", format_table(results) + "\n")]
    write_csv(results, out / "results.csv")
    write_comparisons_csv(results, out / "comparisons.csv")
    written += [out / "results.csv", out / "comparisons.csv"]
    if plot(results, out / "results.png"):
        written.append(out / "results.png")
    return written
