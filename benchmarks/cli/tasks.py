"""`dialmat tasks`: the registered tasks and the data presets they generate (builds no task)."""

from __future__ import annotations

import argparse

from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    tasks = add_command(
        sub,
        "tasks",
        "list the registered tasks and their data presets (builds no task)",
        """\
examples:
  dialmat tasks                     name, presets, plugin and description of every task
""",
    )
    tasks.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.tasks import task_infos
    from benchmarks.tasks.registry import task_presets

    print(f"{'name':<10}  {'presets':<22}  {'plugin':<28}  description")
    for info in task_infos():
        presets = ", ".join(task_presets(info)) or "-"
        plugin = info.plugin + (f" ({info.distribution})" if info.distribution else "")
        print(f"{info.name:<10}  {presets:<22}  {plugin:<28}  {info.description}")
    return 0
