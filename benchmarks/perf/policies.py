"""The policy's speed, side by side in one run.

- Training: samples/s of the performer (DialMAT, MAT on all four sites) fed from the feature
  cache, against re-encoding every batch's frames and text with the frozen encoders as the
  reference code does. Same model, same batches, interleaved rounds.
- Online evaluation: episodes/s and steps/s of `run_episodes` stepping many episodes at once
  (one featurisation and one performer forward per tick for all), against one at a time.

Figures are medians over rounds.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time

import torch

from benchmarks.config import resolve
from benchmarks.kinds.embodied.data import demos_from_episodes, make_spec
from benchmarks.tasks import create_task
from benchmarks.tasks.base import VectorEnv
from policies.features import FeatureTables, LiveSource
from policies.online import run_episodes
from policies.policy import Performer
from policies.questioner import NeverAsk
from policies.train import train_performer


def run(
    scale: float = 0.1,
    batches: int = 6,
    batch_size: int = 32,
    episodes: int = 32,
    envs: int = 32,
    rounds: int = 3,
    variant: str = "dialmat",
) -> dict:
    task = create_task("dialgrid")
    with tempfile.TemporaryDirectory() as root:
        task.generate("quick", root, jobs=1, progress=False, scale=scale)
        train = demos_from_episodes(task.load(root, "train").episodes(), task)
        test = task.load(root, "pseudo_test").episodes()[:episodes]
        torch.manual_seed(0)
        quick = resolve("quick", variant)  # the quick preset's model and optimiser
        performer = Performer(make_spec(variant, quick.policy, task, train))
        start = time.perf_counter()
        tables = FeatureTables(performer.featurizer, train)
        featurise_s = time.perf_counter() - start
        live = LiveSource(performer.featurizer, train)
        config = dataclasses.replace(
            quick.train, epochs=1, batch_size=batch_size, checkpoint_every=10**9
        )
        if batches * batch_size > len(train):  # stay inside one epoch: no validation pass
            raise ValueError(
                f"perf policies: {batches} batches of {batch_size} need more than the "
                f"{len(train)} training demos at scale {scale}"
            )
        initial = {k: v.clone() for k, v in performer.model.state_dict().items()}
        times: dict[str, list[float]] = {"cached": [], "live": [], "batched": [], "single": []}
        steps = {}
        for _ in range(rounds):
            for name, source in (("cached", tables), ("live", live)):
                performer.model.load_state_dict(initial)
                with tempfile.TemporaryDirectory() as out:
                    start = time.perf_counter()
                    train_performer(
                        performer, config, train, source, train[:1], tables, out, False, batches
                    )
                    times[name].append(time.perf_counter() - start)
            for name, n in (("batched", envs), ("single", 1)):
                venv = VectorEnv(task.make_env, n)
                texts = [e.subgoal.instruction for e in test]
                start = time.perf_counter()
                records = run_episodes(performer, venv, test, texts, NeverAsk())
                times[name].append(time.perf_counter() - start)
                steps[name] = sum(r.steps for r in records)
    med = {k: statistics.median(v) for k, v in times.items()}
    samples = batches * config.batch_size
    return {
        "variant": variant,
        "train_demos": len(train),
        "batch_size": config.batch_size,
        "batches": batches,
        "featurise_s": featurise_s,
        "cached_samples_per_s": samples / med["cached"],
        "live_samples_per_s": samples / med["live"],
        "cached_over_live": med["live"] / med["cached"],
        "episodes": len(test),
        "envs": envs,
        "batched_steps_per_s": steps["batched"] / med["batched"],
        "single_steps_per_s": steps["single"] / med["single"],
        "batched_over_single": med["single"] / med["batched"],
        "same_steps": steps["batched"] == steps["single"],
    }


def format_table(r: dict) -> str:
    return "\n".join(
        [
            f"policy ({r['variant']}): training on {r['train_demos']} demos, batches of "
            f"{r['batch_size']}; evaluation of {r['episodes']} episodes",
            "| measurement | rate | x first row of its pair |",
            "| --- | --- | --- |",
            f"| training, features re-encoded every batch | {r['live_samples_per_s']:.0f} "
            f"samples/s | 1.00 |",
            f"| training, features from the cache | {r['cached_samples_per_s']:.0f} samples/s | "
            f"{r['cached_over_live']:.2f} |",
            f"| evaluation, one episode at a time | {r['single_steps_per_s']:.0f} steps/s | 1.00 |",
            f"| evaluation, {r['envs']} episodes at once | {r['batched_steps_per_s']:.0f} "
            f"steps/s | {r['batched_over_single']:.2f} |",
            f"(building the cache once took {r['featurise_s']:.1f} s)",
        ]
    )
