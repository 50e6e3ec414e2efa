"""The performance suite: every figure a ratio of two things measured side by side in one run.

`run_suites` runs the named suite (or all of them, then the summary table of every ratio); the
suites are `mat` (step time and memory of every adversarial method against a clean step),
`encoders` (the tiny encoders and MiniLM, and their feature cache), `cache` (the feature cache
at the paper's encoder sizes: ViT-L/14, DeBERTa-v3-base, ResNet-50, random weights), `tasks`
(dialgrid against the bare BabyAI bot), `policies` (training from the cache, batched
evaluation) and `robust` (not a timing: the accuracy under embedding-space PGD each adversarial
method buys a small classifier, paired against clean training and the random control).
`launchers` (the same ablation under the local and the Ray launcher; the `ray` extra, minutes)
and `hf` (inside the Hugging Face Trainer against its peers, minutes) run only when named.
`smoke=True` runs each at the small sizes of `SMOKE` (hf: its own): seconds (the paper-sized
encoders: half a minute), for tests.
"""

from __future__ import annotations

import dataclasses
from typing import Any

SUITES = ("mat", "encoders", "cache", "tasks", "policies", "robust")
# Not in "all": launchers needs the ray extra and runs whole ablations; hf takes minutes.
NAMED_ONLY = ("launchers", "hf")
# Per suite, the arguments of a seconds-long smoke run (`dialmat perf --quick`).
SMOKE: dict[str, dict[str, Any]] = {
    "mat": dict(vocab=50, d_model=16, layers=1, heads=2, seq_len=8, batch=4, rounds=3),
    "encoders": dict(items=64, repeats=1),
    "cache": dict(frames=2, sentences=4, batch_size=2, reads=2),  # builds take most of it
    "tasks": dict(per_level=10, rounds=1),
    "policies": dict(scale=0.02, batches=3, batch_size=8, episodes=4, envs=4, rounds=1),
    "robust": dict(seeds=2, train=128, val=64, test=64, steps=8, attack_steps=3, resamples=200),
}
SMOKE["mat"].update(memory_steps=2, warmup=1)
SMOKE["launchers"] = dict(
    variants=("baseline", "dialmat"),
    seeds=(0,),
    overrides=(("train.epochs", 1), ("questioner.rl_episodes", 4)),
)


def run_suites(
    suite: str = "all",
    device: str = "cpu",
    rounds: int | None = None,
    threads: int | None = None,
    memory: bool = True,
    smoke: bool = False,
    preset: str | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """(results, printable tables) of `suite` ("all" adds the summary of every ratio);
    `preset` is the launchers suite's ablation (default tiny)."""
    if suite != "all" and suite not in SUITES + NAMED_ONLY:
        valid = ", ".join(("all", *SUITES, *NAMED_ONLY))
        raise ValueError(f"unknown perf suite {suite!r}; valid: {valid}")
    if preset is not None and suite != "launchers":
        raise ValueError("--preset is the launchers suite's ablation: dialmat perf launchers")
    for name, value in (("rounds", rounds), ("threads", threads)):
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if threads:
        import torch

        torch.set_num_threads(threads)
    results: dict[str, Any] = {}
    tables: list[str] = []
    for name in SUITES if suite == "all" else (suite,):
        module = _suite(name)
        if name == "hf":  # its own SMOKE: the Trainer's models at their small sizes
            cfg = module.HFPerfConfig(**(module.SMOKE if smoke else {}))
            cfg = dataclasses.replace(cfg, device=device, memory=memory, threads=threads)
            cfg = cfg if rounds is None else dataclasses.replace(cfg, rounds=rounds)
            results[name] = module.run(cfg)
        elif name == "mat":
            cfg = module.MatPerfConfig(**(SMOKE[name] if smoke else {}))
            cfg = dataclasses.replace(cfg, device=device, memory=memory, threads=threads)
            cfg = cfg if rounds is None else dataclasses.replace(cfg, rounds=rounds)
            results[name] = module.run(cfg)
        elif name == "cache":
            results[name] = module.run(module.CachePerfConfig(**(SMOKE[name] if smoke else {})))
        elif name == "launchers":
            cfg = module.LauncherPerfConfig(**(SMOKE[name] if smoke else {}))
            cfg = cfg if preset is None else dataclasses.replace(cfg, preset=preset)
            results[name] = module.run(cfg)
        elif name == "robust":
            cfg = module.RobustConfig(**(SMOKE[name] if smoke else {}))
            results[name] = module.run(dataclasses.replace(cfg, device=device))
        else:
            results[name] = module.run(**(SMOKE[name] if smoke else {}))
        tables.append(module.format_table(results[name]))
    if suite == "all":
        from benchmarks.perf.summary import format_summary, summary_rows

        tables.append(format_summary(results))
        results["summary"] = [
            {"measurement": m, "ratio": r, "of": k} for m, r, k in summary_rows(results)
        ]
    return results, tables


def _suite(name: str):
    import importlib

    return importlib.import_module(f"benchmarks.perf.{name}")
