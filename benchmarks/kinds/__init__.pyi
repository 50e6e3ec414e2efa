# benchmarks.kinds' exports, written once: type checkers, IDEs and the API reference read this
# stub, and benchmarks/kinds/__init__.py imports each name from here on first use
# (mat.shared.lazy).
from benchmarks.kinds.base import RunKind as RunKind
from benchmarks.kinds.hookspecs import hookimpl as hookimpl
from benchmarks.kinds.registry import DEFAULT as DEFAULT
from benchmarks.kinds.registry import KINDS as KINDS
from benchmarks.kinds.registry import UnknownKindError as UnknownKindError
from benchmarks.kinds.registry import get_kind as get_kind
from benchmarks.kinds.registry import kind_of as kind_of
