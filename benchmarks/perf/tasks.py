"""dialgrid's speed against its physical limits, measured side by side in one run.

- Generation: trajectories/s of our recorder (bot, subgoal split, oracle answers, frames) and of
  a full generation to disk, against the bare BabyAI bot with the same RGB rendering on the same
  levels and seeds (the most any generator built on it can do).
- Environment: steps/s of one DialGridEnv against a VectorEnv stepping many episodes, both
  driven by a random agent over the same episodes.

Each pair is measured in interleaved rounds; figures are medians over rounds.
"""

from __future__ import annotations

import statistics
import tempfile
import time

from minigrid.utils.baby_ai_bot import BabyAIBot

from benchmarks.tasks.base import VectorEnv
from benchmarks.tasks.dataset import load_split
from benchmarks.tasks.dialgrid.config import LEVELS, QUICK_SEEN, DialGridConfig, SplitSpec
from benchmarks.tasks.dialgrid.env import DialGridEnv
from benchmarks.tasks.dialgrid.generate import generate
from benchmarks.tasks.dialgrid.record import Rejected, record
from benchmarks.tasks.dialgrid.scripted import RandomAgent
from benchmarks.tasks.dialgrid.world import frame, quiet_reset
from benchmarks.tasks.rollout import rollout, rollout_many


def _bare_bot(envs: dict, seeds: range, tile: int) -> int:
    steps = 0
    for env in envs.values():
        for seed in seeds:
            quiet_reset(env, seed)
            bot = BabyAIBot(env)
            frame(env, tile)
            done = False
            while not done:
                _, _, term, trunc, _ = env.step(bot.replan())
                frame(env, tile)
                steps += 1
                done = term or trunc
    return steps


def _recorder(envs: dict, seeds: range, cfg: DialGridConfig) -> None:
    for name, env in envs.items():
        for seed in seeds:
            try:
                record(env, LEVELS[name], seed, "train", cfg)
            except Rejected:
                pass


def run(per_level: int = 50, rounds: int = 3, vector_envs: int = 16, progress: bool = True) -> dict:
    cfg = DialGridConfig(splits=(SplitSpec("train", QUICK_SEEN, per_level, 0),))
    envs = {name: LEVELS[name].make() for name in QUICK_SEEN}
    seeds = range(per_level)
    n = per_level * len(QUICK_SEEN)
    times: dict[str, list[float]] = {"bot": [], "record": [], "generate": []}
    for _ in range(rounds):
        start = time.perf_counter()
        _bare_bot(envs, seeds, cfg.tile_size)
        times["bot"].append(time.perf_counter() - start)
        start = time.perf_counter()
        _recorder(envs, seeds, cfg)
        times["record"].append(time.perf_counter() - start)
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            generate(cfg, out, jobs=1, progress=False)
            times["generate"].append(time.perf_counter() - start)
    rate = {k: n / statistics.median(v) for k, v in times.items()}

    with tempfile.TemporaryDirectory() as out:
        generate(cfg, out, jobs=1, progress=False)
        episodes = load_split(out, "train").episodes()
        single, vector = DialGridEnv(), VectorEnv(DialGridEnv, vector_envs)
        step_rates: dict[str, list[float]] = {"single": [], "vector": []}
        for _ in range(rounds):
            start = time.perf_counter()
            steps = sum(rollout(single, e, RandomAgent()).steps for e in episodes)
            step_rates["single"].append(steps / (time.perf_counter() - start))
            start = time.perf_counter()
            steps = sum(o.steps for o in rollout_many(vector, episodes, RandomAgent))
            step_rates["vector"].append(steps / (time.perf_counter() - start))
    env_rate = {k: statistics.median(v) for k, v in step_rates.items()}
    return {
        "trajectories": n,
        "levels": list(QUICK_SEEN),
        "bot_traj_per_s": rate["bot"],
        "record_traj_per_s": rate["record"],
        "generate_traj_per_s": rate["generate"],
        "record_over_bot": rate["record"] / rate["bot"],
        "generate_over_bot": rate["generate"] / rate["bot"],
        "episodes": len(episodes),
        "vector_envs": vector_envs,
        "single_steps_per_s": env_rate["single"],
        "vector_steps_per_s": env_rate["vector"],
        "vector_over_single": env_rate["vector"] / env_rate["single"],
    }


def format_table(r: dict) -> str:
    lines = [
        f"dialgrid: {r['trajectories']} trajectories of {', '.join(r['levels'])}, one process",
        "| measurement | rate | x first row of its pair |",
        "| --- | --- | --- |",
        f"| bare BabyAI bot + RGB frames | {r['bot_traj_per_s']:.0f} traj/s | 1.00 |",
        f"| recorder (subgoals, oracle, frames) | {r['record_traj_per_s']:.0f} traj/s | "
        f"{r['record_over_bot']:.2f} |",
        f"| generation to disk (json + npz) | {r['generate_traj_per_s']:.0f} traj/s | "
        f"{r['generate_over_bot']:.2f} |",
        f"| env, one episode at a time | {r['single_steps_per_s']:.0f} steps/s | 1.00 |",
        f"| env, VectorEnv x{r['vector_envs']} | {r['vector_steps_per_s']:.0f} steps/s | "
        f"{r['vector_over_single']:.2f} |",
    ]
    return "\n".join(lines)
