"""A package's exports, written once: in its stub (`__init__.pyi`), which type checkers, IDEs
and the API reference read, and imported from there on first use (PEP 562), as Scientific
Python's SPEC 1 does. So `import mat` imports no torch until a name of it is read.

A package's `__init__.py` is then one line:

    __getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)

and its stub holds one redundant-alias import a name (`from mat.freelb import FreeLB as FreeLB`;
`from mat import attack as attack` for a submodule).

>>> import mat
>>> "MomentPerturbation" in mat.__all__ and "attack" in dir(mat)
True
>>> mat.no_such_name
Traceback (most recent call last):
...
AttributeError: module 'mat' has no attribute 'no_such_name'
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

Exports = tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]


def exports(package: str, init: str) -> Exports:
    """`__getattr__`, `__dir__` and `__all__` of `package`, from the stub beside `init` (its
    `__init__.py`): each `from module import name as name` there is one export."""
    stub = Path(init).with_suffix(".pyi")
    where: dict[str, tuple[str, str]] = {}  # exported name -> (module, name there)
    for node in ast.parse(stub.read_text(), str(stub)).body:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                where[alias.asname or alias.name] = (node.module, alias.name)

    def __getattr__(name: str) -> Any:
        if name in where:
            module, attr = where[name]
            if module == package:  # a submodule (`from mat import attack as attack`)
                value = importlib.import_module(f"{package}.{attr}")
            else:
                value = getattr(importlib.import_module(module), attr)
        elif importlib.util.find_spec(f"{package}.{name}") is not None:
            # any submodule, as when the package imported them all: `mat.schedule`
            value = importlib.import_module(f"{package}.{name}")
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        vars(sys.modules[package])[name] = value  # once: the next read is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *where})

    return __getattr__, __dir__, sorted(where)
