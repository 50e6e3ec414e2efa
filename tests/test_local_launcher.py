"""The local launcher's failures, in real processes: a run whose code raises and a run whose
process is killed are each named by arm and seed; with keep_going the others finish; the same
command then resumes to the results of an ablation that never failed. (Ctrl-C and kill -9 of
the ablation itself are in test_hardening.)"""

from __future__ import annotations

import json
import os
import threading
import traceback

import pytest
from clirun import kill_a_run
from tiny_ablation import RUNS, outcomes, tiny_config

from benchmarks.runner import ablate
from benchmarks.runner.launchers.local import LocalLauncher


def _finished(out) -> list:
    return [key for key in RUNS if list((ablate.run_dir(out, *key) / "eval").glob("*.json"))]


@pytest.fixture(autouse=True)
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("DIALMAT_HOME", str(tmp_path / "home"))


@pytest.mark.slow
def test_a_run_whose_code_raises_is_named_with_its_traceback_and_the_others_finish(
    tiny_dataset, tmp_path
):
    """A run folder that holds another run: the worker refuses it (a ValueError in the run's
    code). The error names the arm and seed, carries the worker's traceback as its cause, and
    with keep_going the other three runs finish."""
    out = tmp_path / "results"
    theirs = ablate.run_dir(out, "baseline", 0)
    theirs.mkdir(parents=True)
    (theirs / "run.json").write_text(json.dumps({"format": 0, "config": {}}) + "\n")
    launcher = LocalLauncher(jobs=2, keep_going=True)
    with pytest.raises(ablate.RunFailedError, match=r"^run baseline seed 0 failed \(") as caught:
        ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    assert isinstance(caught.value.__cause__, ValueError)
    where = "".join(traceback.format_exception(caught.value.__cause__))
    assert "in train_run" in where  # the worker's own frames, not only the parent's
    assert _finished(out) == RUNS[1:]


@pytest.mark.slow
def test_a_killed_run_is_named_the_others_finish_and_the_rerun_gives_the_same_results(
    tiny_dataset, tmp_path, tiny_ablation_results
):
    """SIGKILL of one run's process while it trains (as the kernel's out-of-memory killer
    would): that run is reported killed, the other three finish, and the rerun resumes to the
    results of an ablation that never failed."""
    out = tmp_path / "results"
    killed: dict = {}

    def skip(key, pid) -> bool:  # the ablation itself, or a finished run
        return pid == os.getpid() or key in _finished(out)

    stop = threading.Event()  # the ablation ended: the killer gives up at once, not at HANG_S
    killer = threading.Thread(
        target=kill_a_run, args=(out, RUNS, skip, killed), kwargs={"stop": stop}
    )
    killer.start()
    launcher = LocalLauncher(jobs=2, keep_going=True)
    try:
        with pytest.raises(ablate.RunFailedError) as caught:
            ablate.ablate(tiny_config(tiny_dataset), out, progress=False, launcher=launcher)
    finally:
        stop.set()
        killer.join()
    assert killed, "no run was seen in flight to kill"
    ((key, _),) = killed.items()
    variant, seed = key
    assert str(caught.value).startswith(
        f"run {variant} seed {seed} ended without a result (killed by signal 9"
    )
    assert _finished(out) == [k for k in RUNS if k != key]
    again = ablate.ablate(tiny_config(tiny_dataset), out, jobs=2, progress=False)
    assert outcomes(again) == outcomes(tiny_ablation_results)
