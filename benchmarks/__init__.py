"""Tasks, metrics, the ablation runner, the performance suite, reports and the `dialmat` CLI.

The top of the import chain (benchmarks -> policies -> encoders -> mat); nothing imports it.
"""

from benchmarks.hookspecs import hookimpl

__all__ = ["hookimpl"]
