"""A damaged file, a full disk, an output that is a folder: what a user meets is one line that
names the file, says what is wrong and what to do, or, where the rest of the folder holds what
was lost, the file rebuilt; never a parser's or torch's bare error. Through the CLI in a real
process, on a finished tiny ablation."""

import json
import os
import re
import resource
import shutil
import subprocess

import pytest
from clirun import HANG_S, command, dialmat, refused

SMALL = ["--set", "train.epochs=1", "--set", "questioner.rl_episodes=4", "--no-progress"]
EVAL = "runs/baseline-s0/eval/pseudo_test-learned.json"

# how a file is damaged (its bytes -> the damaged bytes), and the words that say how
DAMAGE = {
    "truncated": (lambda data: data[: len(data) // 2], "(not valid JSON: "),
    "empty": (lambda data: b"", "(empty)"),
    "binary": (lambda data: bytes(range(128, 256)), "(binary, not JSON text)"),
    "an array": (lambda data: b"[1, 2]\n", "(holds a JSON array, not a JSON object)"),
}


@pytest.fixture(scope="module")
def finished(tiny_dataset, tmp_path_factory):
    """A finished tiny ablation (baseline, seed 0), the argv of the ablate command that made
    it (without --out), and its DIALMAT_HOME, whose feature cache makes a rerun cheap."""
    root = tmp_path_factory.mktemp("finished")
    env = dict(os.environ, DIALMAT_HOME=str(root / "home"))
    argv = ["ablate", "--preset", "tiny", "--variants", "baseline", "--seeds", "0",
            "--data", tiny_dataset, *SMALL]  # fmt: skip
    dialmat(*argv, "--out", root / "results", env=env, check=True)
    return root / "results", argv, env


def copy(finished, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(finished[0], out)
    return out


def damage(path, how: str) -> bytes:
    """Damage `path` as `how` says; the bytes it held."""
    data = path.read_bytes()
    path.write_bytes(DAMAGE[how][0](data))
    return data


def files(out) -> dict:
    """Every file under `out` and its bytes (the lock files aside: each command rewrites its
    own): what a refused command must leave as it was."""
    return {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != ".dialmat.lock"}


def runs(path) -> list:
    return json.loads(path.read_text())["runs"]


@pytest.mark.slow
@pytest.mark.parametrize("how", DAMAGE)
def test_a_damaged_ablate_json_is_named_with_the_fix(finished, tmp_path, how):
    """ablate.json with no results.json beside it, the folder's only record of its ablation:
    refused, naming it, before anything is written."""
    _, argv, env = finished
    out = copy(finished, tmp_path)
    (out / "results.json").unlink()
    damage(out / "ablate.json", how)
    before = files(out)
    proc = dialmat(*argv, "--out", out, env=env)
    refused(proc, "ablate", f"{out / 'ablate.json'} is damaged {DAMAGE[how][1]}", "--restart")
    assert files(out) == before


@pytest.mark.slow
def test_a_damaged_ablate_json_is_written_again_from_results_json(finished, tmp_path):
    """results.json records the same config as ablate.json, and is checked against the command
    as ablate.json is: the ablation goes on, with ablate.json written again."""
    results, argv, env = finished
    out = copy(finished, tmp_path)
    whole = damage(out / "ablate.json", "truncated")
    proc = dialmat(*argv, "--out", out, env=env, check=True)
    assert f"warning: {out / 'ablate.json'} is damaged (not valid JSON: " in proc.stderr
    assert (out / "ablate.json").read_bytes() == whole
    assert runs(out / "results.json") == runs(results / "results.json")


@pytest.mark.slow
@pytest.mark.parametrize("how", DAMAGE)
def test_a_damaged_results_json_is_refused_when_runs_lacks_a_run(finished, tmp_path, how):
    """A run that only results.json held (runs/ carried along without it) cannot be restored
    from a damaged one: refused, naming it and the fix, before anything is written."""
    _, argv, env = finished
    out = copy(finished, tmp_path)
    (out / EVAL).unlink()
    damage(out / "results.json", how)
    before = files(out)
    proc = dialmat(*argv, "--out", out, env=env)
    words = f"{out / 'results.json'} is damaged {DAMAGE[how][1]}"
    refused(proc, "ablate", words, "put back a good copy, or remove it")
    assert files(out) == before


@pytest.mark.slow
def test_a_damaged_results_json_is_rebuilt_from_the_runs(finished, tmp_path):
    """Every run's evaluation file is in runs/: results.json is rebuilt from them, the damaged
    one kept aside, and holds what it held before, run by run."""
    results, argv, env = finished
    out = copy(finished, tmp_path)
    damage(out / "results.json", "an array")
    proc = dialmat(*argv, "--out", out, env=env, check=True)
    line = f"warning: {out / 'results.json'} is damaged (holds a JSON array, not a JSON object); "
    assert line + "set aside as results.json.damaged, and rebuilt from runs/" in proc.stderr
    assert (out / "results.json.damaged").read_bytes() == b"[1, 2]\n"
    assert runs(out / "results.json") == runs(results / "results.json")


@pytest.mark.slow
@pytest.mark.parametrize("how", DAMAGE)
def test_a_damaged_evaluation_file_is_named_with_the_fix(finished, tmp_path, how):
    _, argv, env = finished
    out = copy(finished, tmp_path)
    damage(out / EVAL, how)
    before = files(out)
    proc = dialmat(*argv, "--out", out, env=env)
    refused(proc, "ablate", f"{out / EVAL} is damaged {DAMAGE[how][1]}", "remove it")
    assert files(out) == before
    run = out / "runs" / "baseline-s0"
    proc = dialmat("eval", "--run", run, "--no-progress", env=env)
    refused(proc, "eval", f"{out / EVAL} is damaged {DAMAGE[how][1]}", "--restart")
    assert files(out) == before


@pytest.mark.slow
def test_the_fix_of_a_damaged_evaluation_file_evaluates_the_run_again(finished, tmp_path):
    """What the refusal says to do (remove it, run the same command) gives the evaluation back
    as it was, episode by episode."""
    results, argv, env = finished
    out = copy(finished, tmp_path)
    (out / EVAL).unlink()  # what a damaged one is refused with: remove it
    dialmat(*argv, "--out", out, env=env, check=True)
    assert runs(out / "results.json") == runs(results / "results.json")


@pytest.mark.slow
@pytest.mark.parametrize("how", DAMAGE)
def test_report_names_a_damaged_results_json_and_how_to_rebuild_it(finished, tmp_path, how):
    _, _, env = finished
    out = copy(finished, tmp_path)
    damage(out / "results.json", how)
    before = files(out)
    proc = dialmat("report", out, env=env)
    words = f"{out / 'results.json'} is not an ablation's results {DAMAGE[how][1]}"
    refused(proc, "report", words, "if this is one, damaged, the dialmat ablate command that made "
            "it rebuilds it from the runs in runs/")  # fmt: skip
    assert files(out) == before


@pytest.mark.slow
@pytest.mark.parametrize("option", ["--compact", "--page"])
def test_report_refuses_an_output_that_is_a_folder_before_any_work(finished, tmp_path, option):
    _, _, env = finished
    out = copy(finished, tmp_path)
    folder = tmp_path / "folder"
    folder.mkdir()
    before = files(tmp_path)
    proc = dialmat("report", out, option, folder, env=env)
    refused(proc, "report", f"{option} {folder}: is a folder; give the path of a file to write")
    assert files(tmp_path) == before and not list(folder.iterdir())
    proc = dialmat("report", out, "--notes", folder, "--page", tmp_path / "page.md", env=env)
    refused(proc, "report", f"--notes {folder}: is a folder; give the markdown file the page holds")
    assert files(tmp_path) == before


def file_size_limit(size: int):
    """For preexec_fn: no file the child writes may grow past `size` bytes (a write past it
    fails with EFBIG; Python ignores the SIGXFSZ that would otherwise kill it)."""
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))


def train_argv(finished, out):
    _, argv, _ = finished
    data = argv[argv.index("--data") + 1]
    return ["train", "--preset", "tiny", "--variant", "baseline", "--data", data, "--out", out,
            *SMALL]  # fmt: skip


def check_failed_write(proc, out, cause: str) -> None:
    """One line naming the checkpoint whose write failed, with `cause`; nothing half-written
    is left in the run folder (no temporary file, no checkpoint)."""
    refused(proc, "train", cause)
    named = re.match(r"dialmat train: (\S+): ", proc.stderr)
    path = out / "performer" / os.path.basename(named[1])
    assert named[1] == str(path) and path.suffix == ".pt", proc.stderr
    assert not list(out.rglob("*.tmp")) and not list(out.rglob("*.pt")), sorted(out.rglob("*"))


@pytest.mark.slow
def test_a_write_that_fails_names_the_file_and_the_cause(finished, tmp_path):
    """A checkpoint's write fails, for real (the file-size limit, which needs no root: the
    kernel refuses the write with EFBIG, as a full disk refuses it with ENOSPC): one line,
    not torch's "unexpected pos"; the same command without the limit then trains the run."""
    _, _, env = finished
    out = tmp_path / "run"
    argv = command(*train_argv(finished, out))
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=HANG_S,
                          preexec_fn=file_size_limit(100_000))  # fmt: skip
    check_failed_write(proc, out, "File too large (EFBIG); a file outgrew the limit on file size")
    dialmat(*train_argv(finished, out), env=env, check=True)
    assert (out / "performer" / "done").exists() and (out / "questioner.pt").exists()


@pytest.mark.slow
def test_a_full_disk_names_the_file_and_the_cause(finished, tmp_path):
    """A real full disk: a 64 KiB tmpfs, where the run folder's first checkpoint does not fit.
    Mounting needs root (CAP_SYS_ADMIN): skipped where it is not allowed."""
    _, _, env = finished
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)]
    if shutil.which("mount") is None or subprocess.run(mount, capture_output=True).returncode:
        pytest.skip("mounting a tmpfs is not allowed here")
    try:
        out = disk / "run"
        proc = dialmat(*train_argv(finished, out), env=env)
        check_failed_write(proc, out, "No space left on device (ENOSPC); free some space")
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=True)
