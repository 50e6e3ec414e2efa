"""`--track mlflow|tensorboard`: what each run logs, read back with each library's own reader
(`mlflow.search_runs` and the metric history; TensorBoard's `EventAccumulator`), held to the
run's own history.json and evaluation; a killed and resumed run goes on in one MLflow run."""

import json
import os
import signal
import subprocess

import pytest
from clirun import HANG_S, command, wait_for

from benchmarks.cli import main
from benchmarks.infra.tracking import QUIET, Tracking, epoch_metrics, flatten
from benchmarks.runner import ablate
from policies.overrides import to_data

ARGS = {"train.epochs": 3, "questioner.rl_episodes": 4}


def _config(data):
    return ablate.AblationConfig("tiny", ("baseline", "dialmat"), (0,), {**ARGS, "data": str(data)})


def _history(out, variant, seed=0):
    path = ablate.run_dir(out, variant, seed) / "performer" / "history.json"
    return json.loads(path.read_text())["history"]


def _mlflow(out):
    """The MLflow runs of the ablation (or run) in `out` by name, and a client of its store."""
    os.environ.update(QUIET)
    import mlflow

    uri = f"sqlite:///{out / 'mlflow.db'}"
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["dialmat"], output_format="list")
    client = mlflow.MlflowClient(uri)
    return {run.info.run_name: run for run in runs}, client


def check_mlflow(out, results: dict, configs: dict) -> dict:
    """The ablation in `out` logged one MLflow run per run of `results`: its RunConfig (of
    `configs`, by variant and seed) as parameters, each epoch once as history.json has it, and
    its SR and PWSR, and ended FINISHED. Returns the MLflow runs by name."""
    runs, client = _mlflow(out)
    names = {f"{e['variant']}-s{e['seed']}": e for e in results["runs"]}
    assert sorted(runs) == sorted(names)
    for name, entry in names.items():
        run, key = runs[name], (entry["variant"], entry["seed"])
        assert run.data.params == flatten(to_data(configs[key]))  # the RunConfig, whole
        assert run.info.status == "FINISHED"
        assert run.data.metrics["sr"] == entry["summary"]["sr"]
        assert run.data.metrics["pwsr"] == entry["summary"]["pwsr"]
        history = _history(out, *key)
        for metric in epoch_metrics(history[0]):
            logged = client.get_metric_history(run.info.run_id, metric)
            expected = [(row["epoch"], epoch_metrics(row)[metric]) for row in history]
            assert sorted((m.step, m.value) for m in logged) == expected, (name, metric)
    return runs


def check_tensorboard(out, results: dict) -> None:
    """Each run of `results` has event files in its folder with every epoch and its SR, read
    back with TensorBoard's EventAccumulator."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for entry in results["runs"]:
        key = (entry["variant"], entry["seed"])
        events = EventAccumulator(str(ablate.run_dir(out, *key) / "tensorboard"))
        events.Reload()
        history = _history(out, *key)
        for metric in epoch_metrics(history[0]):
            scalars = events.Scalars(metric)
            assert [e.step for e in scalars] == [row["epoch"] for row in history], metric
            expected = [epoch_metrics(row)[metric] for row in history]
            assert [e.value for e in scalars] == pytest.approx(expected, rel=1e-6), metric  # f32
        assert events.Scalars("eval/sr")[0].value == pytest.approx(entry["summary"]["sr"])


@pytest.mark.slow
def test_mlflow_holds_each_runs_config_epochs_and_result(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    config = _config(tiny_dataset)
    results = ablate.ablate(config, out, progress=False, track=Tracking("mlflow"))
    runs = check_mlflow(out, results, config.runs())
    sites = {"txt", "ans", "img", "act"}
    assert {k.split("/")[1] for k in runs["dialmat-s0"].data.metrics if "/" in k} == sites
    assert not [k for k in runs["baseline-s0"].data.metrics if k.startswith("delta_norm")]
    assert 0 < runs["dialmat-s0"].data.metrics["delta_norm_relative/txt"] < 1


@pytest.mark.slow
def test_tensorboard_has_each_epoch_in_the_run_folder(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    track = Tracking("tensorboard")
    check_tensorboard(out, ablate.ablate(_config(tiny_dataset), out, progress=False, track=track))


@pytest.mark.slow
def test_a_killed_run_resumes_in_the_same_mlflow_run(tiny_dataset, tmp_path, env):
    """SIGKILL of the ablation while a run trains, then the same command: one MLflow run per
    variant x seed, each epoch logged once, as history.json has it."""
    out = tmp_path / "results"
    argv = ["ablate", "--preset", "tiny", "--variants", "dialmat", "--seeds", "0", "--jobs", "1"]
    argv += ["--data", str(tiny_dataset), "--out", str(out), "--no-progress", "--track", "mlflow"]
    argv += ["--set", "train.epochs=12", "--set", "questioner.rl_episodes=4"]
    first = subprocess.Popen(command(*argv), env=env, start_new_session=True)
    record = ablate.run_dir(out, "dialmat", 0) / "tracking.json"
    # some epochs logged, others to come
    wait_for(lambda: _logged(record) >= 1, f"an epoch logged in {record}", first)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    assert 1 <= _logged(record) < 12
    rerun = subprocess.run(command(*argv), env=env, capture_output=True, text=True, timeout=HANG_S)
    assert rerun.returncode == 0, rerun.stderr
    runs, client = _mlflow(out)
    assert list(runs) == ["dialmat-s0"]
    logged = client.get_metric_history(runs["dialmat-s0"].info.run_id, "val_loss")
    expected = [(row["epoch"], row["val_loss"]) for row in _history(out, "dialmat")]
    assert sorted((m.step, m.value) for m in logged) == expected


@pytest.mark.slow
def test_dialmat_train_tracks_its_run_and_a_refused_folder_gets_none(
    tiny_dataset, tmp_path, env, capsys
):
    """`dialmat train --track mlflow`: one MLflow run in OUT/mlflow.db with the config and
    every epoch. The same command on a folder of another run is refused before anything is
    logged or written there."""
    out = tmp_path / "run"
    argv = ["train", "--preset", "tiny", "--variant", "dialmat", "--out", str(out)]
    argv += ["--set", f"data={tiny_dataset}", "--set", "train.epochs=2"]
    argv += ["--set", "questioner.rl_episodes=4", "--no-progress", "--track", "mlflow"]
    assert main(argv) == 0
    assert capsys.readouterr().err == ""  # none of MLflow's warnings or INFO lines
    runs, client = _mlflow(out)
    assert list(runs) == ["dialmat-s0"]
    history = json.loads((out / "performer" / "history.json").read_text())["history"]
    logged = client.get_metric_history(runs["dialmat-s0"].info.run_id, "train_loss")
    assert sorted((m.step, m.value) for m in logged) == [
        (row["epoch"], row["train_loss"]) for row in history
    ]
    assert runs["dialmat-s0"].data.params["train.epochs"] == "2"
    other = tmp_path / "other"
    assert main([*argv[:6], str(other), *argv[7:-2], "--no-progress"]) == 0  # not tracked
    before = sorted(p.name for p in other.iterdir())
    with pytest.raises(SystemExit, match="holds another run"):
        main([*argv[:6], str(other), *argv[7:], "--seed", "1"])
    assert sorted(p.name for p in other.iterdir()) == before  # no mlflow.db, no tracking.json


def _logged(record) -> int:
    try:
        return json.loads(record.read_text())["logged_epochs"]
    except (OSError, ValueError, KeyError):
        return 0


def test_a_tracking_uri_without_mlflow_is_refused(tmp_path):
    argv = ["ablate", "--preset", "tiny", "--out", str(tmp_path / "r"), "--track-uri", "x"]
    with pytest.raises(SystemExit) as exit:
        main(argv)
    assert str(exit.value) == (
        "dialmat ablate: --track-uri is MLflow's tracking URI; add --track mlflow"
    )
    assert not (tmp_path / "r").exists()
