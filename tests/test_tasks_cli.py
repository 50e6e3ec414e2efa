"""Tasks as plugins, and the `dialmat tasks` / `data` / `scripted` commands."""

import json

import pytest

from benchmarks.cli import main
from benchmarks.tasks import Task, UnknownTaskError, create_task, hookimpl, task_infos
from benchmarks.tasks.dialgrid.config import preset


class EchoTask(Task):
    name = "echo"
    description = "a third-party task"
    actions = ("a", "b")


class EchoPlugin:
    @hookimpl
    def register_tasks(self, register):
        register("echo", EchoTask, description=EchoTask.description)


def test_a_plugin_adds_a_task(register_plugin, capsys):
    register_plugin(EchoPlugin(), "echo-plugin")
    assert create_task("echo").actions == ("a", "b")
    assert [i.plugin for i in task_infos("echo")] == ["echo-plugin"]
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert (
        "echo" in out
        and "echo-plugin" in out
        and "quick, quick-template, quick-large-unseen, standard, tiny" in out
    )
    with pytest.raises(SystemExit, match="does not generate data"):
        main(["data", "--task", "echo", "--out", "x"])


def test_unknown_task_suggests_names():
    with pytest.raises(UnknownTaskError, match="Did you mean: dialgrid"):
        create_task("dialgrd")
    with pytest.raises(SystemExit, match="Unknown task 'dialgrd'"):
        main(["data", "--task", "dialgrd", "--out", "x"])


def test_data_command_rejects_bad_input(tmp_path):
    with pytest.raises(
        SystemExit,
        match="no preset 'huge'; valid: quick, quick-template, quick-large-unseen, standard, tiny",
    ):
        main(["data", "--preset", "huge", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="'dialgrid.colour'. Valid keys there: ambiguity"):
        main(["data", "--preset", "tiny", "--out", str(tmp_path), "--set", "colour=1"])
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        main(["data", "--preset", "tiny", "--out", str(tmp_path), "--set", "seed"])
    (tmp_path / "stray.txt").write_text("not a dataset")
    with pytest.raises(SystemExit, match="not empty"):
        main(["data", "--preset", "tiny", "--out", str(tmp_path)])


def test_data_then_scripted(tmp_path, capsys):
    out = tmp_path / "d"
    assert (
        main(["data", "--preset", "tiny", "--out", str(out), "--jobs", "1", "--no-progress"]) == 0
    )
    printed = capsys.readouterr().out
    assert "pseudo_test" in printed and "| unseen instruction tokens |" in printed
    manifest = json.loads((out / "dataset.json").read_text())
    # every trajectory the preset asks for: per level configuration, times its levels (3 x 4)
    (train,) = [spec for spec in preset("tiny").splits if spec.name == "train"]
    assert manifest["complete"] and len(manifest["splits"]["train"]) == train.per_level * len(
        train.levels
    )
    assert (
        main(
            [
                "scripted",
                str(out),
                "--splits",
                "train,pseudo_test",
                "--episodes",
                "5",
                "--json",
                str(tmp_path / "s.json"),
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "| train (5, " in table and "nearest+appearance" in table
    results = json.loads((tmp_path / "s.json").read_text())
    assert results["train"]["agents"]["expert"]["all"]["sr"] == 1.0
    with pytest.raises(SystemExit, match="unknown split 'test'"):
        main(["scripted", str(out), "--splits", "test"])
