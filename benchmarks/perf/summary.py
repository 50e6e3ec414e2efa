"""One table of every ratio `dialmat perf` measured, each side by side within its own run.

>>> rows = summary_rows({"tasks": {"record_over_bot": 0.9, "generate_over_bot": 0.8,
...                                "vector_over_single": 1.0}})
>>> [(r[0], r[1]) for r in rows][:1]
[('dialgrid recorder over the bare BabyAI bot', 0.9)]
"""

from __future__ import annotations

from typing import Any


def summary_rows(results: dict[str, Any]) -> list[tuple[str, float, str]]:
    """(measurement, ratio, what the ratio is) for every suite present in `results`."""
    rows: list[tuple[str, float, str]] = []
    for r in results.get("mat", {}).get("rows", []):
        if r["mode"] == "clean":
            continue
        # MAT's rows keep the names the performance guide cites; the others are their method's (its
        # schedule is in the suite's table).
        name = f"MAT {r['mode']}" if r["method"] == "moment" else r["method"]
        rows.append((f"{name} step over a clean step", r["ratio"], "time"))
        if r.get("memory_ratio") is not None:
            rows.append((f"{name} peak memory over clean", r["memory_ratio"], "memory"))
    for r in results.get("encoders", {}).get("rows", []):
        rows.append((f"{r['encoder']}: cache read over encoding", r["speedup"], "speed"))
    for r in results.get("cache", {}).get("rows", []):
        if r["available"]:  # an unavailable one has no ratio; its suite's table says why
            weights = "" if r["weights"] != "random" else " (random weights)"
            measurement = f"{r['encoder']}{weights}: cached features over encoding"
            rows.append((measurement, r["speedup"], "speed"))
    tasks = results.get("tasks")
    if tasks:
        rows.append(
            ("dialgrid recorder over the bare BabyAI bot", tasks["record_over_bot"], "speed")
        )
        rows.append(("dialgrid generation over the bare bot", tasks["generate_over_bot"], "speed"))
        rows.append(("VectorEnv over one env (steps/s)", tasks["vector_over_single"], "speed"))
    pol = results.get("policies")
    if pol:
        rows.append(("training from the cache over re-encoding", pol["cached_over_live"], "speed"))
        rows.append(("batched evaluation over one at a time", pol["batched_over_single"], "speed"))
    launchers = results.get("launchers")
    if launchers:
        name = f"Ray launcher's run phase over the local one ({launchers['preset']})"
        rows.append((name, launchers["ray_over_local"], "time"))
    return rows


def format_summary(results: dict[str, Any]) -> str:
    lines = [
        "summary: every ratio of this run",
        "| measurement | ratio | of |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {name} | {ratio:.2f} | {kind} |" for name, ratio, kind in summary_rows(results)]
    return "\n".join(lines)
