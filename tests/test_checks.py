"""A failed start writes nothing, and the fixed command then runs: every check (device, data,
split, output folder) comes before the first write. Through the CLI in a subprocess, as a user
meets it: one line on stderr, exit 1, no traceback."""

import json
import shutil
import subprocess

import pytest
from clirun import dialmat, refused

SMALL = ["--set", "train.epochs=1", "--set", "questioner.rl_episodes=4", "--no-progress"]


@pytest.mark.slow
def test_a_failed_start_writes_nothing_and_the_fixed_rerun_trains(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--out", out, *SMALL]
    refused(dialmat(*train, "--data", tiny_dataset, "--device", "cuda", env=env), "train", "CUDA")
    refused(dialmat(*train, "--data", tiny_dataset, "--device", "gpu", env=env), "train", "'gpu'")
    refused(dialmat(*train, "--data", tmp_path / "nowhere", env=env), "train", "nowhere")
    assert not out.exists() and not (tmp_path / "nowhere").exists()  # nothing written
    assert dialmat(*train, "--data", tiny_dataset, env=env).returncode == 0  # the fixed one
    assert json.loads((out / "run.json").read_text())["config"]["data"] == str(tiny_dataset)
    # A folder of another run: refused, naming --restart; with it, that run starts over there.
    other = ["--data", tiny_dataset, "--set", "train.lr=0.002"]
    refused(dialmat(*train, *other, env=env), "train", "differs in: train.lr", "--restart")
    assert dialmat(*train, *other, "--restart", env=env).returncode == 0
    assert json.loads((out / "run.json").read_text())["config"]["train"]["lr"] == 0.002


def test_a_misspelt_split_fails_before_the_ablation_trains(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    ablate = ["ablate", "--preset", "tiny", "--variants", "baseline", "--seeds", "0"]
    proc = dialmat(*ablate, "--out", out, "--data", tiny_dataset, "--split", "pseudo_tset", env=env)
    refused(proc, "ablate", "unknown split 'pseudo_tset'", "pseudo_test")
    refused(dialmat(*ablate, "--out", out, "--device", "cuda", env=env), "ablate", "CUDA")
    assert not out.exists()


@pytest.mark.slow
def test_an_out_that_is_a_file_is_named(tiny_dataset, tmp_path, env):
    (tmp_path / "file").write_text("mine")
    for out in (tmp_path / "file", tmp_path / "file" / "run"):
        for command in (
            ["train", "--preset", "tiny", "--data", tiny_dataset],
            ["ablate", "--preset", "tiny", "--variants", "baseline", "--data", tiny_dataset],
        ):
            proc = dialmat(*command, "--out", out, *SMALL, env=env)
            refused(proc, command[0], f"--out {out}: {tmp_path / 'file'} is a file")
    assert (tmp_path / "file").read_text() == "mine"


@pytest.mark.slow
def test_a_dataset_made_with_overrides_is_used_as_it_is(tmp_path, env):
    """`dialmat data --set ...` makes a dataset no preset describes; train reads it (its
    manifest says what it is) instead of refusing it as a preset's dataset of another config."""
    data = tmp_path / "data"
    made = dialmat("data", "--preset", "tiny", "--out", data, "--set", "seed=7", env=env)
    assert made.returncode == 0, made.stderr
    manifest = (data / "dataset.json").read_bytes()
    out = tmp_path / "run"
    proc = dialmat("train", "--preset", "tiny", "--out", out, "--data", data, *SMALL, env=env)
    assert proc.returncode == 0, proc.stderr
    assert (data / "dataset.json").read_bytes() == manifest  # read, not regenerated
    assert not (tmp_path / "home" / "data").exists()  # nor the preset's made beside it


@pytest.mark.slow
def test_eval_reads_a_done_evaluation_and_follows_moved_data(tiny_dataset, tmp_path, env):
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--out", out, "--data", data]
    assert dialmat(*train, *SMALL, env=env).returncode == 0
    evaluate = ["eval", "--run", out, "--questioner", "never", "--no-progress"]
    first = dialmat(*evaluate, env=env)
    path = out / "eval" / "pseudo_test-never.json"
    stamp = path.stat().st_mtime_ns
    again = dialmat(*evaluate, env=env)  # done: read back, the same line printed
    assert again.stdout == first.stdout and path.stat().st_mtime_ns == stamp
    # the first N episodes have a file of their own: the whole split's result stays whole
    assert dialmat(*evaluate, "--episodes", 3, env=env).returncode == 0
    assert (
        json.loads((out / "eval" / "pseudo_test-never-first3.json").read_text())["summary"][
            "episodes"
        ]
        == 3
    )
    assert path.stat().st_mtime_ns == stamp
    data.rename(tmp_path / "moved")
    refused(dialmat(*evaluate, "--restart", env=env), "eval", str(data), "--data")
    redo = dialmat(*evaluate, "--restart", "--data", tmp_path / "moved", env=env)
    assert redo.returncode == 0 and redo.stdout == first.stdout  # the same numbers, recomputed
    assert path.stat().st_mtime_ns != stamp


@pytest.mark.slow
def test_training_that_diverges_exits_non_zero_in_one_line(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--out", out]
    proc = dialmat(
        *train, "--data", tiny_dataset, "--set", "train.lr=1e6", "--no-progress", env=env
    )
    refused(proc, "train", "non-finite loss or gradient", "more than 10%", "train.lr")
    assert "trained" not in proc.stdout and not (out / "performer" / "done").exists()
    assert "Warning" not in proc.stderr  # skips are counted in the history, not printed


@pytest.mark.slow
def test_a_damaged_dataset_is_repaired_to_the_same_bytes(tmp_path, env):
    data = tmp_path / "data"
    assert (
        dialmat("data", "--preset", "tiny", "--out", data, "--no-progress", env=env).returncode == 0
    )
    manifest = json.loads((data / "dataset.json").read_text())
    first, second, third = sorted(manifest["files"])[:6:2]  # three files of three trajectories
    before = {rel: (data / rel).read_bytes() for rel in (first, second, third)}
    assert manifest["files"][first]["bytes"] == len(before[first])
    flipped = bytearray(before[first])
    flipped[len(flipped) // 2] ^= 0xFF  # same size, other bytes
    (data / first).write_bytes(bytes(flipped))
    (data / second).write_bytes(before[second][:10])  # truncated
    (data / third).unlink()
    proc = dialmat("data", "--preset", "tiny", "--out", data, "--no-progress", env=env)
    assert proc.returncode == 0, proc.stderr
    repaired = [line for line in proc.stdout.splitlines() if line.startswith("repaired")]
    assert len(repaired) == 3 and "corrupted" in repaired[0] and "truncated" in repaired[1]
    assert "missing" in repaired[2]
    for rel, content in before.items():
        assert (data / rel).read_bytes() == content, rel
    assert json.loads((data / "dataset.json").read_text()) == manifest  # the manifest as it was
    again = dialmat("data", "--preset", "tiny", "--out", data, "--no-progress", env=env)
    assert "repaired" not in again.stdout and "files checked" in again.stdout


@pytest.mark.slow
def test_damaged_files_a_user_meets_are_named_in_one_line(tiny_dataset, tmp_path, env):
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    frames = sorted((data / "train").glob("*/frames.npz"))[0]
    frames.write_bytes(frames.read_bytes()[:100])  # truncated
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--out", out, *SMALL]
    refused(dialmat(*train, "--data", data, env=env), "train", str(frames), "cannot be read")
    run_json = tmp_path / "other" / "run.json"
    run_json.parent.mkdir()
    run_json.write_text('{"format": 2, "config": {')  # cut short
    refused(dialmat("eval", "--run", run_json.parent, env=env), "eval", str(run_json), "not valid")
    seeds = ["ablate", "--preset", "tiny", "--out", tmp_path / "r", "--seeds", "0,x"]
    refused(dialmat(*seeds, env=env), "ablate", "--seeds wants comma-separated integers")


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 KiB filesystem (tmpfs), read-write; skipped where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)]).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=True)


@pytest.mark.slow
def test_a_full_or_read_only_disk_is_named_as_such(tiny_dataset, tmp_path, env, small_disk):
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--data", tiny_dataset, *SMALL]
    full = dialmat(*train, "--out", small_disk / "run", env=env)
    refused(full, "train", "No space left on device (ENOSPC)", str(small_disk / "run"))
    assert not list((small_disk / "run").rglob(".*.tmp"))  # no half-written file left behind
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    read_only = dialmat(*train, "--out", small_disk / "run2", env=env)
    refused(read_only, "train", "Read-only file system (EROFS)", "write elsewhere")


@pytest.mark.slow
def test_report_on_a_file_that_is_not_results_is_named(tmp_path, env):
    for text in ("not json at all", '{"some": "other json"}'):
        path = tmp_path / "results.json"
        path.write_text(text)
        refused(dialmat("report", path, env=env), "report", f"{path} is not an ablation's results")
    refused(dialmat("report", tmp_path / "none", env=env), "report", "run dialmat ablate first")
