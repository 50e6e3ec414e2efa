"""A third-party kind of run, as a user would write one: a small MLP classifier on a
deterministic synthetic task, its arms two widths, its units the test points.

The runner does the rest (launchers, resume, results.json, pairing, tables): this module only
says what one run is.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from benchmarks.hookspecs import hookimpl
from benchmarks.kinds import RunKind
from mat.shared.atomic import atomic_write_json
from policies.overrides import apply, to_data

ARMS = {"narrow": 2, "wide": 16}  # arm -> hidden width


@dataclass(frozen=True)
class ParityConfig:
    variant: str
    preset: str
    seed: int = 0
    points: int = 64  # test points; as many training points
    epochs: int = 30


def _data(seed: int, n: int):
    """Points in the plane, labelled by the sign of x * y (XOR-like: a width-2 net struggles)."""
    g = torch.Generator().manual_seed(1000 + seed)
    x = torch.randn(n, 2, generator=g)
    return x, (x[:, 0] * x[:, 1] > 0).long()


class ParityKind(RunKind):
    name = "demo-parity"
    unit = "point"
    stages = ("eval",)
    default_split = "test"
    metrics = ("accuracy",)
    references = ("narrow",)

    @property
    def config_class(self):
        return ParityConfig

    def resolve(self, preset, arm, seed, overrides=None):
        from benchmarks.config import preset_info

        if arm not in ARMS:
            raise ValueError(f"unknown arm {arm!r}; valid: {', '.join(ARMS)}")
        config = apply(ParityConfig(arm, preset), preset_info(preset).value)
        return apply(config, {**(overrides or {}), "seed": seed})

    def check(self, runs, split, questioner):
        if split != "test":
            raise ValueError(f"--split {split!r}: this kind evaluates on test")

    def prepare(self, runs, split, progress):
        pass  # its data is made in each run, in no time

    def eval_file(self, folder, split, questioner):
        return Path(folder) / "eval" / f"{split}.json"

    def run(self, task, tracker=None):
        config = task.config
        torch.manual_seed(config.seed)
        width = ARMS[config.variant]
        net = torch.nn.Sequential(
            torch.nn.Linear(2, width), torch.nn.Tanh(), torch.nn.Linear(width, 2)
        )
        x, y = _data(config.seed, config.points)
        optimizer = torch.optim.Adam(net.parameters(), lr=0.05)
        for _ in range(config.epochs):
            optimizer.zero_grad()
            torch.nn.functional.cross_entropy(net(x), y).backward()
            optimizer.step()
        tx, ty = _data(config.seed + 500, config.points)
        right = (net(tx).argmax(1) == ty).long().tolist()
        keys = [f"p{i}" for i in range(len(right))]
        result = {
            "run": {"config": to_data(config)},
            "units": {"accuracy": {"keys": keys, "values": right}},
            "summary": {"points": len(right), "accuracy": sum(right) / len(right)},
        }
        atomic_write_json(self.eval_file(task.folder, task.split, task.questioner), result)
        return json.loads(json.dumps(result))


@hookimpl
def register_kinds(register):
    register("demo-parity", ParityKind(), description="an MLP on sign(x*y), two widths")


@hookimpl
def register_presets(register):
    register(
        "demo-parity",
        {"epochs": 30},
        description="the demo kind's preset",
        seeds=3,
        variants=tuple(ARMS),
        kind="demo-parity",
    )
