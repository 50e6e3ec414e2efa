"""results.json's two forms: the runner's (full) and a compact one for committing
(`dialmat report --compact`), which `load` reads alike.

The compact form holds the episodes' keys and expert lengths once (every run of a split shares
them), and so the demos' keys and steps of robust accuracy, one config per variant (its runs
differ only in the seed), each run's outcomes as columns, and no summary that its episodes and
demos give again. Lossless: `expand(compact(r)) == r`,
checked before `compact` returns, and it keeps the sha256 of the full file it came from.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from benchmarks.stats.metrics import EpisodeOutcome, robust_summary, summarize
from mat.shared.atomic import DamagedFileError, atomic_write_text, json_text, read_json

SEEDED = ("seed", "train.seed", "questioner.seed")  # what resolve(seed=) sets in a run's config
COLUMNS = ("success", "steps", "questions", "invalid_questions", "fails")  # per run
SHARED = ("key", "expert_steps")  # per episode, the same in every run
DEMO_SHARED = ("key", "steps")  # per demo of robust accuracy, the same in every run
REBUILD = (  # what to do about a damaged results.json
    "the dialmat ablate command that made it rebuilds it from the runs in runs/ (its config is "
    "in ablate.json); or put back a good copy"
)


def compact(results: dict[str, Any]) -> dict[str, Any]:
    """`results` in columns (what `compact_json` writes); what a run does not share (another
    config, other episodes, a summary its episodes do not give) stays in that run's row.

    Args:
        results: an ablation's results, in full form.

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
    demos = next((r["robust"]["demos"] for r in runs if r.get("robust")), [])
    shared_demos = {c: [d[c] for d in demos] for c in DEMO_SHARED}
    configs: dict[str, Any] = {}
    rows = []
    for run in runs:
        row = {"variant": run["variant"], "seed": run["seed"]}  # first, to read; other keys kept
        drop = ("config", "summary", "episodes", "robust")
        row |= {k: v for k, v in run.items() if k not in drop}
        if "config" in run:
            base = configs.setdefault(run["variant"], _seeded(run["config"], None))
            if _seeded(base, run["seed"]) != run["config"]:
                row["config"] = run["config"]
        episodes = run.get("episodes") or []
        own = {c: [e[c] for e in episodes] for c in (*SHARED, *COLUMNS)}
        row |= {c: own[c] for c in SHARED if episodes and own[c] != shared[c]}
        row |= {c: [int(v) for v in own[c]] for c in COLUMNS if episodes}
        if run.get("robust"):
            row["robust"] = _robust_columns(run["robust"], shared_demos)
        given = _summary(own, run.get("robust")) if episodes else None
        if run.get("summary") and given != run["summary"]:
            row["summary"] = run["summary"]
        rows.append(row)
    out = {"layout": "columns", "full_sha256": _sha256(results)}
    out |= {k: v for k, v in results.items() if k != "runs"}
    out |= {"configs": configs, "episodes": shared, "runs": rows}
    if demos:
        out["demos"] = shared_demos
    if expand(out) != results:
        raise ValueError("these results do not survive the compact form: keep results.json")
    return out


def expand(data: dict[str, Any]) -> dict[str, Any]:
    """results.json as the runner writes it, from `compact`'s form (or as it is, if full).

    Args:
        data: results in compact or full form.
    """
    if data.get("layout") != "columns":
        return data
    runs = []
    for row in data["runs"]:
        run = {k: v for k, v in row.items() if k not in (*SHARED, *COLUMNS)}
        if "config" not in run and row["variant"] in data["configs"]:
            run["config"] = _seeded(data["configs"][row["variant"]], row["seed"])
        if "robust" in row:
            run["robust"] = _robust_block(row["robust"], data["demos"])
        if "success" in row:
            columns = data["episodes"] | {c: row[c] for c in (*SHARED, *COLUMNS) if c in row}
            run["episodes"] = [o.to_dict() for o in _outcomes(columns)]
            run.setdefault("summary", _summary(columns, run.get("robust")))
        runs.append(run)
    drop = ("layout", "full_sha256", "configs", "episodes", "demos", "runs")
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
    """`compact(results)` as `compact_json` to `path`; the path.

    Args:
        results: an ablation's results, in full form.
        path: the file written.
    """
    return atomic_write_text(path, compact_json(compact(results)) + "\n")


def load(path: str | Path, fix: str = REBUILD) -> dict[str, Any]:
    """An ablation's results from its folder or results file, full or compact, in full form;
    a damaged file is a `DamagedFileError` that ends with `fix`.

    Args:
        path: an ablation's folder, or its results file.
        fix: what to do about a damaged file, ending its error.
    """
    path = Path(path)
    file = path / "results.json" if path.is_dir() else path
    data = read_json(file, fix)
    if not isinstance(data.get("runs"), list):  # a JSON object, but not results
        raise DamagedFileError.of(file, "holds no list of runs", fix)
    return expand(data)


def _outcomes(columns: dict[str, list]) -> list[EpisodeOutcome]:
    rows = zip(*(columns[c] for c in (*SHARED, *COLUMNS)))
    return [
        EpisodeOutcome(key, bool(success), steps, expert, fails, questions, invalid_questions)
        for key, expert, success, steps, questions, invalid_questions, fails in rows
    ]


def _summary(columns: dict[str, list], robust: dict[str, Any] | None = None) -> dict[str, float]:
    """What `eval_run` writes as the summary: the episodes', then the demos' robust accuracy."""
    summary = summarize(_outcomes(columns))
    return summary | robust_summary(robust) if robust else summary


def _robust_columns(block: dict[str, Any], shared: dict[str, list]) -> dict[str, Any]:
    """A run's robust block as columns: the attack, the clean counts, per site set a column of
    robust counts per radius; the demos' keys and steps only where they are not `shared`."""
    demos = block["demos"]
    out: dict[str, Any] = {"attack": block["attack"]}
    out |= {c: [d[c] for d in demos] for c in DEMO_SHARED if [d[c] for d in demos] != shared[c]}
    out["clean"] = [d["clean"] for d in demos]
    sets = block["attack"]["sets"]
    out["robust"] = {
        name: [[d["robust"][name][i] for d in demos] for i in range(len(block["attack"]["radii"]))]
        for name in sets
    }
    return out


def _robust_block(columns: dict[str, Any], shared: dict[str, list]) -> dict[str, Any]:
    """The robust block `eval_run` writes, from `_robust_columns`' form."""
    given = shared | {c: columns[c] for c in DEMO_SHARED if c in columns}
    robust = columns["robust"]
    demos = [
        {
            "key": key,
            "steps": steps,
            "clean": columns["clean"][j],
            "robust": {name: [radius[j] for radius in per] for name, per in robust.items()},
        }
        for j, (key, steps) in enumerate(zip(given["key"], given["steps"]))
    ]
    return {"attack": columns["attack"], "demos": demos}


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
    """Of results.json as the runner writes it (`json_text`): the file this came from."""
    return hashlib.sha256(json_text(results).encode()).hexdigest()
