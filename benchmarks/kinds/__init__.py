"""Kinds of run: what `dialmat ablate` trains and evaluates per arm x seed, behind one runner.

>>> from benchmarks.kinds import get_kind
>>> get_kind("text").default_split
'heldout_test'
"""

from mat.shared import lazy

__getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)
