"""What a user meets when a command is given a wrong name, an empty list, a bad count or a
broken plugin: one line naming the thing, before any work or write; through the CLI in a real
process, as a user runs it."""

import json
import os
import shutil
import signal
import subprocess

import pytest
import torch
from clirun import HANG_S, as_in_a_terminal, command, dialmat, refused, wait_for

SMALL = ["--set", "train.epochs=1", "--set", "questioner.rl_episodes=4", "--no-progress"]


@pytest.fixture(scope="module")
def finished(tiny_dataset, tmp_path_factory):
    """A finished tiny ablation (baseline and dialmat, seed 0) and its DIALMAT_HOME."""
    root = tmp_path_factory.mktemp("finished")
    env = dict(os.environ, DIALMAT_HOME=str(root / "home"))
    out = root / "results"
    dialmat("ablate", "--preset", "tiny", "--variants", "baseline,dialmat", "--seeds", "0",
            "--data", tiny_dataset, "--out", out, *SMALL, env=env, check=True)  # fmt: skip
    return out, env


@pytest.mark.slow
def test_a_reference_that_is_not_an_arm_is_refused_before_any_work(finished, tmp_path):
    results, env = finished
    out = tmp_path / "a"
    ablate = ["ablate", "--preset", "tiny", "--variants", "baseline,dialmat", "--seeds", "0",
              "--out", out, *SMALL]  # fmt: skip
    proc = dialmat(*ablate, "--compare-to", "baselin", env=env)
    refused(proc, "ablate", "--compare-to: Unknown arm 'baselin'", "Did you mean: baseline")
    proc = dialmat(*ablate, "--compare-to", "dialmat-no-mat", env=env)  # a variant, not run here
    refused(proc, "ablate", "Unknown arm 'dialmat-no-mat'", "Available: baseline, dialmat")
    assert not out.exists()
    # report: refused before it rewrites a file (the paired table, comparisons.csv)
    before = {p.name: p.read_bytes() for p in results.iterdir() if p.is_file()}
    refused(dialmat("report", results, "--compare-to", "nope", env=env), "report", "'nope'")
    assert {p.name: p.read_bytes() for p in results.iterdir() if p.is_file()} == before
    assert dialmat("report", results, "--compare-to", "baseline", env=env).returncode == 0


@pytest.mark.slow
def test_an_empty_list_is_refused_not_read_as_the_default(tmp_path, env):
    out = tmp_path / "a"
    for option, what in (("--seeds", "seed"), ("--variants", "variant"), ("--compare-to", "arm")):
        proc = dialmat("ablate", "--preset", "tiny", "--out", out, option, "", env=env)
        refused(proc, "ablate", f"{option} names no {what} (got '')", f"leave {option} out")
        proc = dialmat("ablate", "--preset", "tiny", "--out", out, option, " , ", env=env)
        refused(proc, "ablate", f"{option} names no {what}")
    assert not out.exists()


@pytest.mark.slow
def test_eval_refuses_zero_envs_as_it_refuses_zero_episodes(finished):
    results, env = finished
    run = results / "runs" / "baseline-s0"
    refused(dialmat("eval", "--run", run, "--envs", "0", env=env), "eval", "--envs", ">= 1, got 0")
    refused(dialmat("eval", "--run", run, "--episodes", "0", env=env), "eval", "--episodes")


def fake_distribution(site, name, module, source, groups):
    """A distribution as pip leaves it on a path: the module and a dist-info whose
    entry_points.txt `importlib.metadata` discovers (the same discovery as an installed one)."""
    (site / f"{module}.py").write_text(source)
    info = site / f"{name.replace('-', '_')}-0.1.dist-info"  # as pip names it: name-version
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    points = "".join(f"[{group}]\n{module} = {module}\n" for group in groups)
    (info / "entry_points.txt").write_text(points)


SQUATTER = """
import encoders
import mat


class NoStep(mat.Perturbation):  # forgot _step
    pass


@encoders.hookimpl
def register_perturbations(register):
    register("freelb", NoStep, description="takes a built-in's name")
    register("no-step", NoStep, description="cannot be built")


@encoders.hookimpl
def register_encoders(register):
    raise RuntimeError("no GPU here")
"""


@pytest.mark.slow
def test_a_plugin_that_registers_wrongly_is_skipped_and_the_rest_work(tiny_dataset, tmp_path, env):
    """A plugin taking a built-in's name, registering a class that cannot be built, and raising
    in another hook: each reported once, in one plain line, and every command still works; the
    same plugin named in DIALMAT_LOAD_PLUGINS is an error."""
    site = tmp_path / "site"
    site.mkdir()
    groups = ("dialmat.perturbations", "dialmat.encoders")
    fake_distribution(site, "dialmat-squatter", "dialmat_squatter", SQUATTER, groups)
    env = {k: v for k, v in env.items() if k != "DIALMAT_DISABLE_PLUGIN_AUTOLOAD"}  # as a user's
    env = dict(env, PYTHONPATH=str(site))
    proc = dialmat("perturbations", env=env)
    assert proc.returncode == 0, proc.stderr
    warnings = proc.stderr.splitlines()
    assert all(w.startswith("warning: ") for w in warnings), warnings  # no file:line, no source
    assert sum("'freelb' is a built-in method of mat" in w for w in warnings) == 1, warnings
    assert sum("NoStep does not implement _step" in w for w in warnings) == 1, warnings
    assert any(line.split()[:3] == ["freelb", "ascent", "mat"] for line in proc.stdout.splitlines())
    assert "no-step" not in proc.stdout
    proc = dialmat("encoders", env=env)
    assert proc.returncode == 0 and "tiny-resnet" in proc.stdout
    assert proc.stderr.count("failed in register_encoders: RuntimeError: no GPU here") == 1
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "dialmat-freelb", "--data", tiny_dataset,
             "--out", out, *SMALL]  # fmt: skip
    proc = dialmat(*train, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "run.json").read_text())["config"]["policy"]["mat"]["method"] == (
        "freelb"
    )
    proc = dialmat(*train[:-len(SMALL)], "--set", "policy.mat.method=no-step", "--restart",
                   *SMALL, env=env)  # fmt: skip
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    warning, error = proc.stderr.splitlines()[-2:]  # why it is unknown, then that it is
    assert "'no-step' wrongly" in warning and "Unknown perturbation 'no-step'" in error
    asked = dict(env, DIALMAT_LOAD_PLUGINS="dialmat_squatter")
    proc = dialmat("perturbations", env=asked)
    refused(proc, "perturbations", "'dialmat_squatter'", "'freelb' is a built-in method of mat")


EXPLODING = """
import encoders
import mat


class Exploding(mat.MomentPerturbation):
    def __init__(self, module, **config):
        raise RuntimeError("needs a GPU")


@encoders.hookimpl
def register_perturbations(register):
    register("exploding", Exploding, description="fails to build")
"""


@pytest.mark.slow
def test_a_start_that_fails_any_check_writes_nothing_and_the_fix_runs(tiny_dataset, tmp_path, env):
    """Each of these fails after the checks of the arguments, on reading the data or building
    the model: train and ablate must still write nothing (no run.json, ablate.json or folder),
    so that the corrected command is not refused as a folder of another run."""
    empty = tmp_path / "empty"
    empty.mkdir()
    damaged = tmp_path / "damaged"
    shutil.copytree(tiny_dataset, damaged)
    frames = sorted((damaged / "train").glob("*/frames.npz"))[0]
    frames.write_bytes(frames.read_bytes()[:100])  # truncated
    site = tmp_path / "site"
    site.mkdir()
    fake_distribution(site, "dialmat-exploding", "dialmat_exploding", EXPLODING,
                      ("dialmat.perturbations",))  # fmt: skip
    env = {k: v for k, v in env.items() if k != "DIALMAT_DISABLE_PLUGIN_AUTOLOAD"}
    env = dict(env, PYTHONPATH=str(site))
    good = ["--data", tiny_dataset]
    cases = {
        "an unknown encoder": (good + ["--set", "policy.encoders.resnet=nope-enc"],
                               "Unknown encoder 'nope-enc'"),
        "a bad encoder option": (good + ["--set", "policy.encoder_options.resnet.foo=1"],
                                 "has no option 'foo'"),
        "an empty --data folder": (["--data", empty], str(empty)),
        "damaged data": (["--data", damaged], str(frames)),
        "a task without an environment": (good + ["--task", "dialfred"], "dialfred"),
        "a method that fails to build": (good + ["--set", "policy.mat.method=exploding"],
                                         "'exploding' (from dialmat_exploding) could not be built"),
    }  # fmt: skip
    for case, (args, words) in cases.items():
        for name, variant in (("train", "--variant"), ("ablate", "--variants")):
            out = tmp_path / name / case.replace(" ", "-")
            argv = [name, "--preset", "tiny", variant, "dialmat", "--out", out, *SMALL]
            refused(dialmat(*argv, *args, env=env), name, words)
            assert not out.exists(), (case, name, sorted(out.rglob("*")))
    # the corrected command then runs in the folder the failed one was given
    out = tmp_path / "train" / "damaged-data"
    argv = ["train", "--preset", "tiny", "--variant", "dialmat", "--out", out, *good, *SMALL]
    assert dialmat(*argv, env=env).returncode == 0


def state(path):
    return torch.load(path, map_location="cpu", weights_only=False)


def same_weights(a, b, key):
    assert a[key].keys() == b[key].keys()
    assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key


@pytest.mark.slow
def test_a_damaged_checkpoint_is_set_aside_and_its_stage_trains_again(tiny_dataset, tmp_path, env):
    """A checkpoint truncated on disk: a plain rerun of train sets it aside (PATH.damaged, with
    a warning) and trains that stage again, to the same weights as a run never damaged (the
    same seeds); eval names the file and the fix; --restart always starts over."""
    argv = ["train", "--preset", "tiny", "--variant", "dialmat", "--data", tiny_dataset, *SMALL]
    whole, run = tmp_path / "whole", tmp_path / "run"
    for out in (whole, run):
        dialmat(*argv, "--out", out, env=env, check=True)
    want_performer = state(whole / "performer" / "best.pt")
    want_questioner = state(whole / "questioner.pt")

    def cut(path):
        path.write_bytes(path.read_bytes()[:200])

    # last.pt of a run killed mid-training (no done marker yet), damaged
    (run / "performer" / "done").unlink()
    cut(run / "performer" / "last.pt")
    proc = dialmat(*argv, "--out", run, env=env, check=True)
    assert "last.pt: unreadable checkpoint" in proc.stderr and "set aside" in proc.stderr
    assert (run / "performer" / "last.pt.damaged").exists()
    same_weights(state(run / "performer" / "best.pt"), want_performer, "model")

    # best.pt of a finished performer: eval says what to do; train trains it again
    cut(run / "performer" / "best.pt")
    proc = dialmat("eval", "--run", run, "--questioner", "never", env=env)
    refused(proc, "eval", "best.pt: unreadable checkpoint", "run this run's dialmat train")
    proc = dialmat(*argv, "--out", run, env=env, check=True)
    assert "best.pt: unreadable checkpoint" in proc.stderr
    same_weights(state(run / "performer" / "best.pt"), want_performer, "model")

    # questioner.pt: not "already trained"; trained again
    cut(run / "questioner.pt")
    refused(dialmat("eval", "--run", run, env=env), "eval", "questioner.pt: unreadable")
    proc = dialmat(*argv, "--out", run, env=env, check=True)
    assert "questioner.pt: unreadable checkpoint" in proc.stderr
    same_weights(state(run / "questioner.pt"), want_questioner, "net")
    assert dialmat("eval", "--run", run, "--no-progress", env=env).returncode == 0

    # --restart on the same config starts over: the old files go, the weights come back
    cut(run / "performer" / "last.pt")
    (run / "performer" / "history.json").write_text("{}")  # a mark the restart must remove
    dialmat(*argv, "--out", run, "--restart", env=env, check=True)
    assert json.loads((run / "performer" / "history.json").read_text()) != {}
    assert not list(run.rglob("*.damaged")) and not (run / "eval").exists()
    same_weights(state(run / "performer" / "best.pt"), want_performer, "model")


@pytest.mark.slow
def test_a_scene_field_of_the_wrong_kind_is_named_when_the_split_loads(tiny_dataset, tmp_path, env):
    """dialgrid's scene.seed set to "one": train and eval name the file and the field and skip
    that trajectory, as the loader skips any malformed one, rather than an evaluation failing
    on `int("one")` naming neither."""
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    manifest = json.loads((data / "dataset.json").read_text())
    bad = {  # one trajectory that train reads, one that pseudo_test (half of valid_unseen) does
        "train": data / "train" / manifest["splits"]["train"][-1] / "traj_data.json",
        "pseudo_test": data
        / "valid_unseen"
        / manifest["splits"]["pseudo_test"][0]
        / "traj_data.json",
    }
    for path in bad.values():
        record = json.loads(path.read_text())
        record["scene"]["seed"] = "one"
        path.write_text(json.dumps(record))
    out = tmp_path / "run"
    train = ["train", "--preset", "tiny", "--variant", "baseline", "--data", data, "--out", out]
    proc = dialmat(*train, *SMALL, env=env, check=True)
    assert f"{bad['train']}: field 'scene.seed': must be int, got str" in proc.stderr
    proc = dialmat("eval", "--run", out, "--questioner", "never", "--no-progress", env=env)
    assert proc.returncode == 0, proc.stderr
    assert f"{bad['pseudo_test']}: field 'scene.seed': must be int, got str" in proc.stderr
    assert "invalid literal" not in proc.stderr and "Traceback" not in proc.stderr


def gone(proc) -> bool:
    """Whether every process of `proc`'s group has exited (`proc` reaped here, the others by
    whoever adopts them)."""
    proc.poll()  # else the parent lingers as a zombie, still a member of its group
    try:
        os.killpg(proc.pid, 0)
    except ProcessLookupError:
        return True
    return False


# Runs long enough (60 epochs: about 30 s each here) that a worker left alive would go on to
# finish its run, which the test sees, however long the others take to end.
LONG = [
    *("--preset", "tiny", "--variants", "dialmat", "--seeds", "0,1", "--jobs", "2"),
    *("--no-progress", "--set", "train.epochs=60", "--set", "questioner.rl_episodes=4"),
]


@pytest.fixture(scope="module")
def uninterrupted(tiny_dataset, tmp_path_factory):
    """The long ablation run to its end: its printed table, results.json and environment."""
    root = tmp_path_factory.mktemp("uninterrupted")
    env = dict(os.environ, DIALMAT_HOME=str(root / "home"))
    out = root / "whole"
    proc = dialmat("ablate", *LONG, "--data", tiny_dataset, "--out", out, env=env, check=True)
    return proc.stdout, json.loads((out / "results.json").read_text()), env


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ctrl-c", "kill -9"])
def test_a_stopped_ablation_leaves_no_process_and_the_same_command_resumes(
    how, tiny_dataset, tmp_path, uninterrupted
):
    """Ctrl-C (SIGINT to the whole group, as a terminal sends it) or SIGKILL of the parent
    alone, while runs are in flight: every process it started (forkserver, workers, manager,
    resource tracker) ends, and none goes on to finish a run; Ctrl-C exits 130 with one
    line and no traceback; the same command, run at once, resumes to the results of an
    ablation never stopped."""
    printed, whole, env = uninterrupted
    out = tmp_path / "stopped"
    argv = command("ablate", *LONG, "--data", tiny_dataset, "--out", out)
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=as_in_a_terminal)  # fmt: skip
    wait_for(lambda: list(out.glob("runs/*/run.json")), f"a run in flight in {out}", proc)
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, signal.SIGKILL)

    def ended() -> bool:  # every process gone, and none went on to finish a run meanwhile
        assert not list(out.glob("runs/*/eval/*.json")), "a run finished after the stop"
        return gone(proc)

    wait_for(ended, "every process of the stopped ablation gone", poll=0.1)
    _, stderr = proc.communicate(timeout=HANG_S)
    if how == "ctrl-c":
        assert proc.returncode == 130, stderr
        assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
        assert stderr.splitlines() == [
            f"dialmat ablate: interrupted; what finished is kept in {out}: the same command resumes"
        ]
    else:
        assert proc.returncode == -signal.SIGKILL
    again = dialmat("ablate", *LONG, "--data", tiny_dataset, "--out", out, env=env, check=True)
    assert again.stdout == printed  # at once: no lock left held by an orphan
    assert json.loads((out / "results.json").read_text())["runs"] == whole["runs"]


@pytest.mark.slow
def test_an_output_of_the_wrong_kind_is_named_before_any_work(finished, tmp_path):
    results, env = finished
    file = tmp_path / "file"
    file.write_text("mine")
    proc = dialmat("data", "--preset", "tiny", "--out", file, "--no-progress", env=env)
    refused(proc, "data", f"--out {file}: {file} is a file, not a folder")
    assert file.read_text() == "mine"
    folder = tmp_path / "folder"
    folder.mkdir()
    run = results / "runs" / "baseline-s0"
    proc = dialmat("eval", "--run", run, "--split", "valid_seen", "--json", folder, env=env)
    refused(proc, "eval", f"--json {folder}: is a folder; give the path of a file")
    assert not (run / "eval" / "valid_seen-learned.json").exists()  # refused before evaluating


@pytest.mark.slow
def test_ctrl_c_during_train_is_one_line_and_the_same_command_resumes(tiny_dataset, tmp_path, env):
    out = tmp_path / "run"
    argv = command("train", "--preset", "tiny", "--variant", "dialmat", "--data", tiny_dataset,
                   "--out", out, "--set", "train.epochs=20", "--no-progress")  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=as_in_a_terminal)  # fmt: skip
    checkpoint = out / "performer" / "last.pt"  # training, a checkpoint written
    wait_for(checkpoint.exists, f"a checkpoint, {checkpoint}", proc)
    assert proc.poll() is None, "training ended before the test could interrupt it"
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 130 and stderr.splitlines() == [
        f"dialmat train: interrupted; what finished is kept in {out}: the same command resumes"
    ], stderr
    assert not (out / "performer" / "done").exists()
    resumed = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=HANG_S)
    assert resumed.returncode == 0, resumed.stderr
    assert (out / "performer" / "done").exists() and (out / "questioner.pt").exists()
