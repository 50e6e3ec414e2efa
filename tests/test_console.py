"""What a person watching sees: stage headers with times, a line per finished run or epoch,
plain lines (no carriage returns) when stderr is not a terminal, and where things were saved."""

import json
import re

import pytest
from clirun import dialmat

from benchmarks.infra import console
from encoders.progress import INTERVAL, progress_bar
from policies.train import TrainState, _epoch_line

SMALL = ["--set", "train.epochs=2", "--set", "questioner.rl_episodes=4"]


@pytest.mark.slow
def test_an_ablation_tells_its_stages_runs_and_files(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    proc = dialmat(
        "ablate", "--preset", "tiny", "--out", out, "--data", tiny_dataset,
        "--variants", "baseline,dialmat", "--seeds", "0", "--jobs", "2", *SMALL, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert "\r" not in err  # stderr is a pipe: lines, not redraws
    headers = re.findall(r"^== (\w+): ", err, re.M)
    assert headers == ["data", "features", "runs", "report"]
    # each stage ends with its time (its format: test_a_stage_tells_its_time_as_minutes_and_seconds)
    assert re.findall(r"^   (\w+): done in \S+$", err, re.M) == headers
    assert "2 variants x 1 seeds, 2 to run, 2 at a time" in err
    results = json.loads((out / "results.json").read_text())
    for run in results["runs"]:  # one line per run, with the numbers results.json holds
        s = run["summary"]
        line = f"   {run['variant']} seed 0: SR {s['sr']:.3f}  PWSR {s['pwsr']:.3f}  ("
        assert line in err, line
    bars = re.findall(r"^ablation stages: .*?(\d+)/(\d+)", err, re.M)
    assert bars and bars[-1] == ("6", "6")  # 3 stages x 2 runs, all counted
    assert err.rstrip().splitlines()[-1].startswith(f"wrote {out / 'results.json'}, ")
    assert re.search(r"featurising (train|pseudo_valid) (texts|frames) with tiny-", err)
    assert "| Baseline (`baseline`) |" in proc.stdout  # the table stays on stdout
    assert "== " not in proc.stdout


@pytest.mark.slow
def test_train_prints_each_epoch_and_where_it_saved(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--out", out,
             "--data", tiny_dataset, *SMALL]  # fmt: skip
    proc = dialmat(*train, env=env)
    assert proc.returncode == 0, proc.stderr
    line = r"^epoch (\d): train loss \d+\.\d{4}  val loss (\d+\.\d{4})  lr \S+  \S+ s"
    epochs = re.findall(line, proc.stderr, re.M)
    history = json.loads((out / "performer" / "history.json").read_text())
    assert [int(e) for e, _ in epochs] == [0, 1]
    assert [v for _, v in epochs] == [f"{row['val_loss']:.4f}" for row in history["history"]]
    best = history["best"]
    assert proc.stdout.startswith(f"trained: baseline (seed 0), best epoch {best['epoch']} of 2")
    assert str(out / "performer" / "best.pt") in proc.stdout
    assert "questioner pretraining" in proc.stderr and "\r" not in proc.stderr
    again = dialmat(*train, env=env)
    assert again.stdout.startswith("already trained: baseline (seed 0)")


def test_plain_progress_lines_are_spaced(monkeypatch, capsys):
    """Off a terminal (stderr captured) a bar writes its first line, then one whenever INTERVAL
    seconds have passed since the last, and its last. On a clock of its own: one second per
    item, whatever the machine's speed."""
    import tqdm

    now = [0.0]
    monkeypatch.setattr(tqdm.std, "time", lambda: now[0])  # the clock tqdm reads
    monkeypatch.setattr(tqdm.tqdm, "monitor_interval", 0)  # no thread that reads the real one
    for _ in progress_bar(range(50), desc="work"):
        now[0] += 1.0
    err = capsys.readouterr().err
    assert "\r" not in err
    # By hand, INTERVAL = 15 s at 1 item/s over 50 s: lines at 0, 15, 30 and 45 items, then 50.
    assert INTERVAL == 15
    shown = re.findall(r"^work: +\d+%.*? (\d+)/50 \[(\d\d:\d\d)<", err, re.M)
    assert shown == [("0", "00:00"), ("15", "00:15"), ("30", "00:30"), ("45", "00:45"),
                     ("50", "00:50")], err  # fmt: skip
    assert len(err.splitlines()) == 5


def test_a_stage_tells_its_time_as_minutes_and_seconds(monkeypatch, capsys):
    """On a clock of its own (75.4 s in the stage): `M:SS`, and `H:MM:SS` from an hour."""
    now = iter([100.0, 175.4])
    monkeypatch.setattr(console.time, "perf_counter", lambda: next(now))
    with console.stage("runs", "2 to run"):
        pass
    assert capsys.readouterr().err.splitlines() == ["== runs: 2 to run", "   runs: done in 1:15"]
    # By hand: 59.5 s rounds to a minute; 3599.4 s is 59:59; 3725 s is 1 h 2 min 5 s.
    shown = [console.duration(s) for s in (0, 59.4, 59.5, 3599.4, 3600, 3725)]
    assert shown == ["0:00", "0:59", "1:00", "59:59", "1:00:00", "1:02:05"]
    assert console.run_line("baseline", 0, "SR 0.500  PWSR 0.250", 61) == (
        "   baseline seed 0: SR 0.500  PWSR 0.250  (1:01)"
    )


def test_an_epoch_line_tells_the_losses_the_rate_and_the_time():
    state = TrainState(
        history=[{"epoch": 3, "train_loss": 1.23456, "val_loss": 0.5, "lr": 0.00025}],
        best={"epoch": 3, "val_loss": 0.5},
    )
    assert _epoch_line(state, 12.34) == (
        "epoch 3: train loss 1.2346  val loss 0.5000  lr 2.50e-04  12.3 s (best so far)"
    )
