"""The text kind end to end on text-tiny, real runs: `dialmat ablate` and `dialmat report` on it,
its files and paired numbers (recomputed here from the eval files, by key), resume (a rerun and
a SIGKILLed run), determinism, its refusals, the kind registry, and the Ray launcher.

One ablation (3 arms x 2 seeds, ~30 s) serves the module, in a DIALMAT_HOME of its own.
"""

import csv
import dataclasses
import glob
import importlib.util
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from clirun import HANG_S, command, wait_for

from benchmarks.cli import main
from benchmarks.kinds.text.config import TextRunConfig, TrainConfig, resolve
from benchmarks.kinds.text.run import evaluate, train
from benchmarks.runner.ablate import run_dir
from benchmarks.stats import paired
from policies.overrides import from_data, to_data

ARMS = ("plain", "freelb", "random")
SEEDS = (0, 1)
# text-tiny as registered learns nothing (every run predicts one class, at chance, so every
# paired delta is 0): ten epochs at a larger step make the arms differ example by example
SET = {"train.epochs": 10, "train.lr": 0.005}
RADII = (0.1, 0.3)  # text-tiny's eval.robust_radii
METRICS = ["heldout_acc", "seen_acc", "acc", *(f"rob@{r:g}" for r in RADII)]


def _argv(out, arms=ARMS, *extra):
    """`dialmat ablate` of `arms` x SEEDS on text-tiny with SET, into `out`."""
    argv = ["ablate", "--preset", "text-tiny", "--out", str(out), "--variants", ",".join(arms)]
    argv += ["--seeds", ",".join(map(str, SEEDS)), "--no-progress", *extra]
    return argv + [a for key, value in SET.items() for a in ("--set", f"{key}={value}")]


def _overrides(**train):
    return {"train": {"epochs": SET["train.epochs"], "lr": SET["train.lr"], **train}}


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A DIALMAT_HOME for the module (the wording data is generated there once)."""
    saved = os.environ.get("DIALMAT_HOME")
    path = tmp_path_factory.mktemp("text-home")
    os.environ["DIALMAT_HOME"] = str(path)
    yield path
    os.environ.pop("DIALMAT_HOME") if saved is None else os.environ.update(DIALMAT_HOME=saved)


@pytest.fixture(scope="module")
def ablation(home, tmp_path_factory):
    out = tmp_path_factory.mktemp("text-ablation") / "results"
    assert main([*_argv(out), "--jobs", "2"]) == 0
    results = json.loads((out / "results.json").read_text())
    return SimpleNamespace(out=out, results=results, md=(out / "results.md").read_text())


def _eval(out, arm, seed) -> dict:
    return json.loads((run_dir(out, arm, seed) / "eval" / "heldout_test.json").read_text())


def _values(result: dict, metric: str) -> dict[str, int]:
    """An eval file's per-example values of `metric`, by key, read from its blocks directly."""
    if metric in result["units"]:
        units = result["units"][metric]
        return dict(zip(units["keys"], units["values"]))
    demos = result["robust"]["demos"]
    if metric == "acc":
        return {d["key"]: d["clean"] for d in demos}
    i = list(RADII).index(float(metric.removeprefix("rob@")))
    return {d["key"]: d["robust"]["all"][i] for d in demos}


def _keys(data: str, split: str) -> list[str]:
    lines = (Path(data) / f"{split}.jsonl").read_text().splitlines()
    return [json.loads(line)["key"] for line in lines]


def test_ablation_results_are_the_eval_files_and_pairs_are_example_by_example(ablation):
    out, results = ablation.out, ablation.results
    assert results["kind"] == "text"
    assert [(r["variant"], r["seed"]) for r in results["runs"]] == [
        (a, s) for a in ARMS for s in SEEDS
    ]
    data = results["runs"][0]["config"]["data"]
    heldout, seen = _keys(data, "heldout_test"), _keys(data, "test")
    evals = {(a, s): _eval(out, a, s) for a in ARMS for s in SEEDS}
    for entry in results["runs"]:
        result = evals[entry["variant"], entry["seed"]]
        assert {k: entry[k] for k in ("summary", "units", "robust")} == {
            k: result[k] for k in ("summary", "units", "robust")
        }
        units, summary = result["units"], result["summary"]
        assert units["heldout_acc"]["keys"] == heldout and units["seen_acc"]["keys"] == seen
        assert summary["examples"] == len(heldout)
        for metric in METRICS:
            values = list(_values(result, metric).values())
            assert set(values) <= {0, 1}
            assert summary[metric] == pytest.approx(sum(values) / len(values), abs=1e-12)
        # the attack's clean point is the clean measurement; robust implies right when clean
        assert _values(result, "acc") == _values(result, "heldout_acc")
        clean = _values(result, "acc")
        for r in RADII:
            assert all(clean[k] for k, v in _values(result, f"rob@{r:g}").items() if v)

    # every arm against plain, then against random (plain - random once: the earlier reference)
    pairs = [("freelb", "plain"), ("plain", "random"), ("freelb", "random")]
    rows = results["comparisons"]
    assert [(c["variant"], c["reference"], c["metric"]) for c in rows] == [
        (v, r, m) for v, r in pairs for m in METRICS
    ]
    differs = 0
    for row in rows:
        per_seed, arrays = [], ([], [])
        for seed in SEEDS:
            mine = _values(evals[row["variant"], seed], row["metric"])
            theirs = _values(evals[row["reference"], seed], row["metric"])
            d = [mine[k] - theirs[k] for k in theirs]
            per_seed.append(sum(d) / len(d))
            differs += any(d)
            for array, values in zip(arrays, (mine, theirs)):
                array.append([values[k] for k in sorted(values)])  # by key, as pairing orders
        assert row["delta"] == pytest.approx(sum(per_seed) / len(per_seed), abs=1e-12)
        assert (row["seeds"], row["episodes"]) == (len(SEEDS), len(heldout))
        again = paired.difference(np.array(arrays[0], float), np.array(arrays[1], float))
        assert {k: row[k] for k in again} == pytest.approx(again)
        if row["no_variation"]:  # every example differs by the same amount: no interval
            assert len({x - y for x, y in zip(*map(np.ravel, arrays))}) == 1
            assert row["ci_low"] is row["ci_high"] is row["mde"] is None
        else:
            assert row["ci_low"] <= row["delta"] <= row["ci_high"]
    assert differs, "no two arms differed on any example: the pairing went untested"
    assert any(row["delta"] != 0 for row in rows)


def test_tables_and_csv_show_every_arm_and_run(ablation):
    out, md = ablation.out, ablation.md
    evals = {(a, s): _eval(out, a, s) for a in ARMS for s in SEEDS}
    assert "| method | seeds | held-out acc. | seen acc. |" in md
    labels = {"plain": "plain fine-tuning", "freelb": "FreeLB", "random": "random control"}
    for arm, label in labels.items():
        means = [np.mean([evals[arm, s]["summary"][m] for s in SEEDS]) for m in METRICS[:2]]
        row = next(line for line in md.splitlines() if line.startswith(f"| {label} (`{arm}`) |"))
        assert row.startswith(f"| {label} (`{arm}`) | 2 | {means[0]:.3f} [")
        assert f"| {means[1]:.3f} [" in row
    assert "| method | seeds | clean | 0.1 r | 0.3 r |" in md
    assert "paired differences in robust accuracy" in md and "example by example" in md
    assert "| FreeLB | plain fine-tuning | " in md
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["variant"], int(r["seed"])) for r in rows] == [(a, s) for a in ARMS for s in SEEDS]
    for row in rows:
        summary = evals[row["variant"], int(row["seed"])]["summary"]
        assert {m: float(row[m]) for m in METRICS} == pytest.approx(
            {m: summary[m] for m in METRICS}
        )


def test_report_renders_the_same_results_md(ablation, capsys):
    (ablation.out / "results.md").unlink()
    assert main(["report", str(ablation.out)]) == 0
    assert (ablation.out / "results.md").read_text() == ablation.md
    assert "held-out acc." in capsys.readouterr().out


def test_a_rerun_trains_nothing_and_gives_the_same_runs(ablation):
    out = ablation.out
    files = sorted((out / "runs").glob("*/eval/heldout_test.json")) + sorted(
        (out / "runs").glob("*/run.json")
    )
    assert len(files) == 2 * len(ARMS) * len(SEEDS)
    stamps = [p.stat().st_mtime_ns for p in files]
    assert main([*_argv(out), "--jobs", "2"]) == 0
    assert [p.stat().st_mtime_ns for p in files] == stamps
    assert not list((out / "runs").glob("*/trainer")) and not list((out / "runs").glob("*/model"))
    assert json.loads((out / "results.json").read_text())["runs"] == ablation.results["runs"]


def test_the_same_config_twice_gives_the_same_eval_file(ablation, tmp_path):
    """freelb seed 1 again, in this process, against the ablation worker's run: equal files."""
    config = resolve("text-tiny", "freelb", 1, _overrides())
    recorded = json.loads((run_dir(ablation.out, "freelb", 1) / "run.json").read_text())
    assert from_data(TextRunConfig, recorded["config"]) == config  # what --set resolved to
    train(config, tmp_path / "again")
    assert evaluate(config, tmp_path / "again", "heldout_test") == _eval(ablation.out, "freelb", 1)


# -- a killed run ----------------------------------------------------------------------------

KILL_SET = {"save_steps": 4, "epochs": 4, "keep_model": True}  # 32 steps, a checkpoint every 4


def _child(config, folder, kill_at_save: int = 0) -> subprocess.Popen:
    """train() of `config` in a process of its own; with `kill_at_save`, the process SIGKILLs
    itself in that checkpoint's save, once its weights are written and before its RNG states."""
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, json.dumps(to_data(config)), str(folder), str(kill_at_save)],
        env=dict(os.environ),
    )


CHILD = """
import json, os, signal, sys
from benchmarks.kinds.text.config import TextRunConfig
from benchmarks.kinds.text.run import train
from policies.overrides import from_data
config, folder, kill_at = json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3])
if kill_at:
    import transformers
    save, calls = transformers.Trainer._save_rng_state, []
    def killing(self, output_dir):
        calls.append(output_dir)
        if len(calls) == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        save(self, output_dir)
    transformers.Trainer._save_rng_state = killing
train(from_data(TextRunConfig, config), folder)
"""


def _complete_checkpoint(folder: Path) -> bool:
    """A checkpoint whose trainer_state.json (the Trainer's last file of a save) reads whole."""
    for state in glob.glob(str(folder / "trainer" / "checkpoint-*" / "trainer_state.json")):
        try:
            json.loads(Path(state).read_text())
            return True
        except (OSError, ValueError):
            continue
    return False


def _weights(folder: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(folder / "model" / "model.safetensors"))


def _resume_and_compare(config, killed: Path, whole: Path) -> None:
    """Resume `killed` in this process and compare it with an uninterrupted run in `whole`."""
    import torch

    train(config, killed)
    assert not (killed / "trainer").exists()  # its checkpoints went once it finished
    a = evaluate(config, killed, "heldout_test")
    train(config, whole)
    b = evaluate(config, whole, "heldout_test")
    assert (a["units"], a["robust"], a["summary"]) == (b["units"], b["robust"], b["summary"])
    x, y = _weights(killed), _weights(whole)
    assert sorted(x) == sorted(y) and all(torch.equal(x[k], y[k]) for k in x)  # bit for bit


@pytest.mark.slow
@pytest.mark.parametrize("arm", ["plain", "moment", "random"])
def test_a_killed_run_resumes_to_the_uninterrupted_numbers(arm, home, tmp_path):
    """SIGKILL, by pid, once a checkpoint is whole: the resumed run restores the Trainer's RNG
    states (and the method's site state: MAT's moments, the random control's generator)."""
    config = resolve("text-tiny", arm, 0, _overrides(**KILL_SET))
    _generate(config)
    killed = tmp_path / "killed"
    child = _child(config, killed)
    wait_for(
        lambda: _complete_checkpoint(killed), f"a whole checkpoint in {killed}", child, poll=0.005
    )
    os.kill(child.pid, signal.SIGKILL)
    assert child.wait() == -signal.SIGKILL, "training finished before a checkpoint was seen"
    assert not (killed / "model" / "done").exists()
    checkpoints = glob.glob(str(killed / "trainer" / "checkpoint-*"))  # save_total_limit=1
    assert len(checkpoints) == 1, f"killed while it wrote the next one (see below): {checkpoints}"
    assert int(checkpoints[0].rsplit("-", 1)[1]) < 32  # killed mid-training
    _resume_and_compare(config, killed, tmp_path / "whole")


@pytest.mark.slow
def test_a_run_killed_while_it_writes_a_checkpoint_resumes_from_the_last_whole_one(home, tmp_path):
    config = resolve("text-tiny", "moment", 0, _overrides(**KILL_SET))
    _generate(config)
    killed = tmp_path / "killed"
    assert _child(config, killed, kill_at_save=2).wait() == -signal.SIGKILL
    assert sorted(os.listdir(killed / "trainer")) == ["checkpoint-4", "checkpoint-8"]
    assert not (killed / "trainer" / "checkpoint-8" / "trainer_state.json").exists()
    _resume_and_compare(config, killed, tmp_path / "whole")


def _generate(config) -> None:
    from benchmarks.tasks import create_task

    create_task("wording").generate(config.task.preset, config.data, progress=False)


# -- refusals, the registry, Ray -------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--questioner", "never"], ["--questioner never: the text kind has no Questioner"]),
        (["--split", "train"], ["--split 'train'", "valid, test, heldout_valid, heldout_test"]),
        (["--split", "pseudo_test"], ["--split 'pseudo_test'", "heldout_valid, heldout_test"]),
        (
            ["--variants", "dialmat"],
            [
                "unknown text arm 'dialmat'; valid: plain, moment, random, freelb, pgd, fgm, "
                "smart, r3f, neftune"
            ],
        ),
        (["--set", "method.name=x"], ["method.name", "--variants"]),
        (["--set", "train.epoch=3"], ["'train.epoch'", "Did you mean: epochs?"]),
    ],
)
def test_refusals_name_the_thing_in_one_line_before_any_work(extra, words, tmp_path, env):
    out = tmp_path / "results"
    argv = ["ablate", "--preset", "text-tiny", "--out", str(out), *extra, "--no-progress"]
    with pytest.raises(SystemExit) as exit:
        main(argv)
    message = str(exit.value)
    assert message.startswith("dialmat ablate: ") and "\n" not in message
    for word in words:
        assert word in message, (word, message)
    if "train.epoch=3" in extra:  # every key of the train table, named
        assert all(f.name in message for f in dataclasses.fields(TrainConfig))
    assert not out.exists() and not (tmp_path / "home").exists()  # no data made either


def test_data_that_is_not_a_finished_dataset_is_refused(tmp_path, env):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("not a dataset")
    out = tmp_path / "results"
    argv = ["ablate", "--preset", "text-tiny", "--out", str(out), "--set", f"data={folder}"]
    with pytest.raises(SystemExit) as exit:
        main([*argv, "--no-progress"])
    assert str(exit.value) == (
        f"dialmat ablate: data {folder} is not a finished dataset of task 'wording': make one "
        f"with dialmat data --task wording --out {folder}, or leave data unset to use the "
        "preset's"
    )
    assert not out.exists()


def test_an_unknown_kind_suggests_names_and_the_embodied_resolver_refuses_text():
    from benchmarks import config
    from benchmarks.kinds import UnknownKindError, get_kind

    with pytest.raises(UnknownKindError) as exc:
        get_kind("nope")
    assert exc.value.args[0] == "Unknown kind 'nope'. Available: embodied, text"
    with pytest.raises(UnknownKindError) as exc:
        get_kind("txt")
    assert exc.value.args[0] == "Unknown kind 'txt'. Did you mean: text? Available: embodied, text"
    with pytest.raises(ValueError) as exc:
        config.resolve("text-tiny", "plain")
    assert str(exc.value) == (
        "preset 'text-tiny' is of the text kind, not a policy's: run it with dialmat ablate "
        "(its kind resolves its runs)"
    )


@pytest.mark.slow
def test_the_ray_launcher_gives_the_local_runs(ablation, tmp_path):
    """`--launcher ray` (a cluster of its own, in a process of its own, every socket on
    127.0.0.1) runs freelb x 2 seeds as the local launcher did in the module's ablation."""
    if importlib.util.find_spec("ray") is None:  # not imported here: test_ray's cluster
        pytest.skip("ray is not installed (the ray extra)")  # must be its first import
    from test_ray import SocketWatch

    from benchmarks.runner.launchers.ray import PROXIES

    out = tmp_path / "results"
    environ = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    environ = {k: v for k, v in environ.items() if k not in PROXIES}
    environ.update(HOME=str(tmp_path / "user"))
    argv = command(*_argv(out, ("freelb",), "--launcher", "ray", "--jobs", "2"))
    proc = subprocess.Popen(argv, env=environ, stderr=subprocess.PIPE, text=True)
    with SocketWatch(proc.pid) as watch:
        _, stderr = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0, stderr
    watch.check()
    runs = json.loads((out / "results.json").read_text())["runs"]
    local = [r for r in ablation.results["runs"] if r["variant"] == "freelb"]
    assert [(r["variant"], r["seed"]) for r in runs] == [("freelb", s) for s in SEEDS]
    assert runs == local


def test_the_seed_and_the_arm_are_not_overrides():
    """A text run's seed is ablate's --seeds (it sets train.seed too) and its arm --variants:
    an override of either is refused, naming the flag, not applied and then overwritten."""
    from policies.overrides import ConfigError

    for overrides, flag in (
        ({"train": {"seed": 5}}, "train.seed is not an override: give it with --seeds"),
        ({"seed": 3}, "seed is not an override: give it with --seeds"),
        ({"variant": "x"}, "variant is not an override: give it with --variants"),
    ):
        with pytest.raises(ConfigError, match=flag):
            resolve("text-tiny", "plain", 0, overrides)


@pytest.mark.slow  # MLflow's store
def test_a_tracked_text_run_logs_its_trainer_steps_and_its_numbers(home, tmp_path):
    """--track mlflow: each text run's MLflow run holds the Trainer's logged steps (loss,
    learning rate, the method's delta norms) and, at the end, its held-out and seen accuracy
    and robust accuracy per radius, equal to its summary."""
    pytest.importorskip("mlflow")
    out = tmp_path / "tracked"
    assert main([*_argv(out, ["freelb"]), "--jobs", "1", "--track", "mlflow"]) == 0
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{out / 'mlflow.db'}")
    experiments = client.search_experiments()
    runs = client.search_runs([e.experiment_id for e in experiments])
    assert sorted(r.info.run_name for r in runs) == [f"freelb-s{s}" for s in SEEDS]
    for run in runs:
        seed = int(run.info.run_name.rsplit("s", 1)[1])
        summary = _eval(out, "freelb", seed)["summary"]
        metrics = run.data.metrics
        assert metrics["heldout_acc"] == pytest.approx(summary["heldout_acc"])
        assert metrics["seen_acc"] == pytest.approx(summary["seen_acc"])
        assert {f"rob_at_{r:g}" for r in RADII} <= set(metrics)
        log = json.loads((out / "runs" / f"freelb-s{seed}" / "history.json").read_text())["log"]
        steps = [e["step"] for e in log if "loss" in e]
        history = client.get_metric_history(run.info.run_id, "train_loss")
        assert [m.step for m in history] == steps and steps
        assert "delta_norm_relative/input_embeddings" in metrics
