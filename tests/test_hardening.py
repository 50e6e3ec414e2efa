"""What a user meets when a command is given a wrong name, an empty list, a bad count or a
broken plugin: one line naming the thing, before any work or write; through the CLI in a real
process, as a user runs it."""

import json
import os

import pytest
from clirun import dialmat, refused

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
