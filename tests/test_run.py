"""Whole runs through the command line: train, eval, a real SIGKILL and resume, DDP, bad input."""

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from clirun import HANG_S, command, wait_for

from benchmarks.cli import main
from benchmarks.config import resolve
from benchmarks.kinds.embodied.evaluate import eval_run, split_loss
from benchmarks.kinds.embodied.folder import RunFolderError, read_run
from benchmarks.kinds.embodied.train import train_run

NO_DROPOUT = ["--set", "policy.dropout=0.0", "--set", "policy.input_dropout=0.0"]
NO_DROPOUT += ["--set", "policy.attention_dropout=0.0"]
LONGER = ["--set", "train.epochs=4", "--set", "questioner.rl_episodes=24"]


def _train_cmd(out, data, *extra):
    return command(
        "train", "--preset", "tiny", "--out", out, "--data", data, "--no-progress", *extra
    )


def _weights(path, key):
    return torch.load(path, map_location="cpu", weights_only=False)[key]


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _kill_when(cmd, env, path: Path, timeout=HANG_S) -> bool:
    """Start cmd, SIGKILL it as soon as `path` exists; True if it was still running then."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(path.exists, str(path), proc, timeout, poll=0.005)
    except AssertionError:
        proc.kill()  # a hang: not left running
        raise
    running = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return running


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_numbers(tiny_dataset, tmp_path, env):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(_train_cmd(whole, tiny_dataset, *LONGER), env=env, check=True)
    # Killed twice: in the middle of performer training, then in the middle of RL.
    assert _kill_when(
        _train_cmd(killed, tiny_dataset, *LONGER), env, killed / "performer" / "last.pt"
    )
    assert not (killed / "performer" / "done").exists()
    assert _kill_when(_train_cmd(killed, tiny_dataset, *LONGER), env, killed / "questioner-rl.pt")
    assert not (killed / "questioner.pt").exists()
    subprocess.run(_train_cmd(killed, tiny_dataset, *LONGER), env=env, check=True)
    assert not list(killed.rglob(".*.tmp"))  # no half-written file left behind
    for name, key in (("performer/best.pt", "model"), ("questioner.pt", "net")):
        assert _same(_weights(whole / name, key), _weights(killed / name, key)), name
    history = [json.loads((f / "performer" / "history.json").read_text()) for f in (whole, killed)]
    assert history[0] == history[1]
    rl = [_weights(f / "questioner.pt", "history") for f in (whole, killed)]
    assert rl[0] == rl[1]
    results = []
    for folder in (whole, killed):
        assert main(["eval", "--run", str(folder), "--split", "pseudo_test", "--no-progress"]) == 0
        results.append(json.loads((folder / "eval" / "pseudo_test-learned.json").read_text()))
    assert results[0]["episodes"] == results[1]["episodes"]
    assert results[0]["summary"] == results[1]["summary"]


@pytest.mark.slow
def test_torchrun_with_two_processes_matches_one(tiny_dataset, tmp_path, env):
    one, two = tmp_path / "one", tmp_path / "two"
    steps = ["--set", "questioner.rl_episodes=4", "--variant", "dialmat", *NO_DROPOUT]
    subprocess.run(_train_cmd(one, tiny_dataset, *steps), env=env, check=True)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    cmd = _train_cmd(two, tiny_dataset, *steps)
    subprocess.run([*torchrun, *cmd[1:]], env=env, check=True)
    a = _weights(one / "performer" / "best.pt", "model")
    b = _weights(two / "performer" / "best.pt", "model")
    assert a.keys() == b.keys()
    # Gradients summed in another order are equal up to rounding, not bit for bit; where a true
    # gradient is ~0 (attention's key bias) AdamW's g / sqrt(v) turns that rounding into steps
    # of up to lr * 1e-2; so weights agree to 1e-4 and losses to 1e-4 relative (a rank that
    # normalised by its own share instead of the global batch would be off by ~2x).
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-4, rtol=0), k
    one_state = _weights(one / "performer" / "last.pt", "state")
    two_state = _weights(two / "performer" / "last.pt", "state")
    assert one_state["step"] == two_state["step"] > 0
    for h1, h2 in zip(one_state["history"], two_state["history"], strict=True):
        assert h1["train_loss"] == pytest.approx(h2["train_loss"], rel=1e-4)
        assert h1["val_loss"] == pytest.approx(h2["val_loss"], rel=1e-4)
        assert h1["grad_norm"] == pytest.approx(h2["grad_norm"], rel=1e-4)  # AdamW hides a scale


def test_train_and_eval_through_the_cli(tiny_dataset, tmp_path, env, capsys):
    out = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--out", str(out), "--data", str(tiny_dataset)]
    assert main([*args, "--variant", "baseline", "--no-progress"]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["config"]["variant"] == "baseline"
    assert info["config"]["policy"]["text"] == ["words"]
    # run.json rebuilds the very config the command resolved from its arguments
    assert read_run(out) == resolve("tiny", "baseline", 0, {"data": str(tiny_dataset)})
    assert "torch" in info["versions"]
    for questioner in ("never", "all"):
        assert main(["eval", "--run", str(out), "--questioner", questioner, "--no-progress"]) == 0
    never = json.loads((out / "eval" / "pseudo_test-never.json").read_text())
    asked = json.loads((out / "eval" / "pseudo_test-all.json").read_text())
    assert never["summary"]["questions_per_episode"] == 0
    assert asked["summary"]["questions_per_episode"] >= 1
    assert len(never["episodes"]) == never["summary"]["episodes"] > 0
    printed = capsys.readouterr().out
    assert "SR" in printed
    clean = f"clean {never['summary']['acc']:.3f}  0.001 r {never['summary']['rob@0.001']:.3f}"
    assert f"robust accuracy on its expert demos: {clean}" in printed
    # --loss: the kept checkpoint is the one with the lowest pseudo_valid loss, so measuring
    # that loss again gives the history's minimum; another split gives its own
    history = json.loads((out / "performer" / "history.json").read_text())["history"]
    best = min(row["val_loss"] for row in history)
    valid = ["eval", "--run", str(out), "--split", "pseudo_valid", "--questioner", "never"]
    assert main([*valid, "--loss", "--no-progress"]) == 0
    assert f"loss {best:.4f}" in capsys.readouterr().out
    saved = json.loads((out / "eval" / "pseudo_valid-never.json").read_text())
    assert saved["summary"]["loss"] == pytest.approx(best, rel=1e-5)
    assert split_loss(out, "valid_seen") != pytest.approx(best, rel=1e-3)
    # Trained already: a rerun with the same arguments does nothing and changes nothing.
    before = (out / "questioner.pt").stat().st_mtime_ns
    assert main([*args, "--variant", "baseline", "--no-progress"]) == 0
    assert (out / "questioner.pt").stat().st_mtime_ns == before


def test_a_run_folder_of_another_run_is_refused(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    short = {"train.epochs": 1, "questioner.rl_episodes": 4, "data": str(tiny_dataset)}
    train_run(resolve("tiny", "dialmat-no-mat", 0, short), out, progress=False)
    with pytest.raises(RunFolderError, match="differs in: .*policy.mat.sites.*variant"):
        train_run(resolve("tiny", "dialmat", 0, short), out, progress=False)
    with pytest.raises(RunFolderError, match="differs in: questioner.seed, seed, train.seed"):
        train_run(resolve("tiny", "dialmat-no-mat", 1, short), out, progress=False)
    info = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**info, "format": 0}))
    with pytest.raises(RunFolderError, match="run format 0"):
        eval_run(out, "pseudo_test", progress=False)


def test_bad_input_gets_a_clear_error(tiny_dataset, tmp_path, env, capsys):
    out = str(tmp_path / "run")
    data = ["--data", str(tiny_dataset)]
    cases = [
        (["train", "--variant", "dialmatt", "--out", out, *data], "Did you mean: dialmat"),
        (["train", "--preset", "huge", "--out", out, *data], "Unknown preset 'huge'"),
        (["train", "--out", out, "--set", "train.epoch=3", *data], "Did you mean: epochs"),
        (["train", "--out", out, "--set", "train.epochs=three", *data], "train.epochs must be int"),
        (["train", "--out", out, "--set", "epochs=3", *data], "unknown config key 'epochs'"),
        (["train", "--out", out, "--set", "train.seed=3", *data], "give it with --seed"),
        (["eval", "--run", str(tmp_path)], "not a run folder"),
        (["eval", "--run", out, "--questioner", "oracle"], "unknown questioner 'oracle'"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as err:
            main(argv)
        assert message in str(err.value), (argv, str(err.value))
    assert not (tmp_path / "run").exists()  # nothing started


def test_an_unknown_split_is_named(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    short = {"train.epochs": 1, "questioner.rl_episodes": 4, "data": str(tiny_dataset)}
    train_run(resolve("tiny", "dialmat-no-mat", 0, short), out, progress=False)
    with pytest.raises(SystemExit, match="pseudo_tset"):
        main(["eval", "--run", str(out), "--split", "pseudo_tset"])


def test_policies_lists_every_variant(capsys):
    assert main(["policies"]) == 0
    out = capsys.readouterr().out
    for name in ("baseline", "dialmat-no-mat", "dialmat-clip-text", "dialmat-mat-action"):
        assert name in out
    assert "words" in out and "txt, ans, img, act" in out


def test_a_demo_cap_trains_every_run_on_the_same_few_demos(tiny_dataset, tmp_path, env):
    """train.max_demos=5: each epoch is ceil(5 / batch) updates; two seeds (and two arms)
    pick the same demos, whatever order they are listed in."""
    from benchmarks.kinds.embodied.data import demos_from_episodes
    from benchmarks.tasks import create_task
    from policies.data import cap_demos

    task = create_task("dialgrid")
    every = demos_from_episodes(task.load(tiny_dataset, "train").episodes(), task)
    assert len(every) > 5
    chosen = [d.key for d in cap_demos(every, 5)]
    assert chosen == [d.key for d in cap_demos(every[::-1], 5)][::-1] and len(chosen) == 5
    short = {"data": str(tiny_dataset), "train.max_demos": 5, "questioner.rl_episodes": 4}
    for seed in (0, 1):
        out = tmp_path / f"capped-{seed}"
        config = train_run(resolve("tiny", "dialmat-no-mat", seed, short), out, progress=False)
        history = json.loads((out / "performer" / "history.json").read_text())
        per_epoch = -(-5 // config.train.batch_size)
        assert history["step"] == per_epoch * config.train.epochs
    with pytest.raises(ValueError, match="max_demos must be >= 0"):
        resolve("tiny", "dialmat", 0, {"train.max_demos": -1})
