"""Kinds of run: what `dialmat ablate` trains and evaluates per arm x seed, behind one runner.

>>> from benchmarks.kinds import get_kind
>>> get_kind("text").default_split
'heldout_test'
"""

from benchmarks.kinds.base import RunKind
from benchmarks.kinds.hookspecs import hookimpl
from benchmarks.kinds.registry import DEFAULT, KINDS, UnknownKindError, get_kind, kind_of

__all__ = ["DEFAULT", "KINDS", "RunKind", "UnknownKindError", "get_kind", "hookimpl", "kind_of"]
