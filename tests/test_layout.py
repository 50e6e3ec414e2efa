"""The house's rules: imports go one way (benchmarks -> policies -> encoders -> mat), no files of
one package import each other in a circle, and the shared, torch-free infrastructure
(`mat.shared`, the plugin manager, progress bars) imports no torch."""

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("mat", "encoders", "policies", "benchmarks")  # each may import only those before it
STDLIB = set(sys.stdlib_module_names)


def imports_of(path: Path) -> set[str]:
    """The top-level names of every module `path` imports, at any depth (lazy ones too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", LAYERS)
def test_imports_go_one_way(package):
    below = set(LAYERS[: LAYERS.index(package) + 1])
    wrong = {
        f"{path.relative_to(ROOT)} imports {name}"
        for path in modules(package)
        for name in imports_of(path) & set(LAYERS)
        if name not in below
    }
    assert not wrong, sorted(wrong)
    if package != "mat":  # the walk sees the layers below: a package uses the one under it
        assert any(imports_of(path) & (below - {package}) for path in modules(package))


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The modules of `known` that `path` imports by name: `from a.b import c` is a.b.c when
    that is a module, else a.b; the package __init__s Python runs on the way are not counted
    (every module would otherwise import its package's __init__, which imports it)."""
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, up level - 1
                up = package.rsplit(".", node.level - 1)[0]
                base = f"{up}.{base}" if base else up
            found |= {
                f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
                for alias in node.names
            }
    return (found & known) - {here}


def cycles(package: str) -> list[str]:
    """One shortest circle per group of `package`'s modules that import each other (a strongly
    connected component), as "a -> b -> a", from the group's first module by name."""
    paths = {module_name(p): p for p in modules(package)}
    graph = {name: sorted(imported_modules(p, set(paths))) for name, p in paths.items()}

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    reached = {name: reach(name) for name in graph}
    found, placed = [], set()
    for start in sorted(graph):
        if start in placed or start not in reached[start]:
            continue
        group = {n for n in reached[start] if start in reached[n]}
        placed |= group
        # breadth first inside the group, from start, until a module imports start
        way = {start: [start]}
        frontier = [start]
        while not (closing := [n for n in frontier if start in graph[n]]):
            ahead = []
            for name in frontier:
                for n in graph[name]:
                    if n in group and n not in way:
                        way[n] = [*way[name], n]
                        ahead.append(n)
            frontier = ahead
        found.append(" -> ".join([*way[closing[0]], start]))
    return found


@pytest.mark.parametrize("package", LAYERS)
def test_no_modules_of_a_package_import_each_other_in_a_circle(package):
    """Every import counts, at any depth: those under `if TYPE_CHECKING:` (a circle there is a
    circle of dependencies to the reader and to the type checker) and those inside functions
    (a lazy import postpones the circle, it does not remove it)."""
    found = cycles(package)
    assert not found, found


def test_the_circle_finder_names_a_circle(tmp_path, monkeypatch):
    """A made-up package: a imports b, b imports a under TYPE_CHECKING, c imports a (into a
    circle, not in one); d imports a name of the package's __init__ inside a function, and the
    __init__ imports d."""
    files = {
        "__init__.py": "from pkg.d import D\n",
        "a.py": "from pkg import b\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n",
        "c.py": "import pkg.a\n",
        "d.py": "D = 1\ndef f():\n    from pkg import D\n",
    }
    (tmp_path / "pkg").mkdir()
    for name, text in files.items():
        (tmp_path / "pkg" / name).write_text(text)
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    assert cycles("pkg") == ["pkg -> pkg.d -> pkg", "pkg.a -> pkg.b -> pkg.a"]


def test_mat_needs_torch_alone():
    """`mat` imports torch and the standard library; its one optional integration
    (`mat.integrations.transformers`) may import transformers, and nothing else does."""
    allowed = STDLIB | {"mat", "torch", "__future__"}
    wrong = {
        f"{path.relative_to(ROOT)} imports {name}"
        for path in modules("mat")
        for name in imports_of(path) - allowed
        if not (path.parent.name == "integrations" and name == "transformers")
    }
    assert not wrong, sorted(wrong)


def test_the_shared_infrastructure_imports_no_torch():
    """`mat.shared` (the registry, atomic writes, lazy exports), the plugin manager and the
    progress bars: what a CLI that only lists or reports imports, so it starts without torch."""
    shared = sorted(f"mat.shared.{p.stem}" for p in (ROOT / "mat" / "shared").glob("[a-z]*.py"))
    assert {"mat.shared.atomic", "mat.shared.lazy", "mat.shared.registry"} <= set(shared)
    names = [*shared, "encoders.plugins", "encoders.progress"]
    code = (
        f"import sys\nimport {', '.join(names)}\n"
        "print(sorted(m for m in ('torch', 'numpy', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_what_reads_and_reports_results_imports_no_torch():
    """benchmarks' infrastructure, statistics and results (what `dialmat report`, `sweep` and
    a refusal before any work import) start without torch: reading a results.json must not
    cost a torch import (numpy they may use)."""
    names = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for room in ("infra", "stats", "results")
        for p in (ROOT / "benchmarks" / room).glob("[a-z]*.py")
    )
    assert {"benchmarks.infra.lock", "benchmarks.stats.paired", "benchmarks.results.store"} <= set(
        names
    )
    code = (
        f"import sys\nimport {', '.join(names)}\n"
        "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_mat_reads_its_exports_from_its_stub_on_first_use():
    """`import mat` imports no torch; a name, `from mat import` and a submodule do, once; `dir`
    lists every export and an unknown name is an AttributeError naming the module."""
    code = (
        "import sys, mat\n"
        "before = 'torch' in sys.modules\n"
        "from mat import FreeLB\n"
        "import mat.freelb\n"
        "print(before, mat.MomentPerturbation.__module__, FreeLB is mat.freelb.FreeLB,\n"
        "      mat.attack.__name__, mat.schedule.__name__, 'PGD' in dir(mat), len(mat.__all__))\n"
        "try:\n"
        "    mat.Momentperturbation\n"
        "except AttributeError as exc:\n"
        "    print(exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "False mat.moment True mat.attack mat.schedule True 39",
        "module 'mat' has no attribute 'Momentperturbation'",
    ]


# each package's exports, counted by hand from the lists its __init__.py used to write out
EXPORTS = {
    "mat": 39,
    "encoders": 23,
    "policies": 26,
    "benchmarks.tasks": 24,
    "benchmarks.kinds": 7,
}


@pytest.mark.parametrize("package", sorted(EXPORTS))
def test_a_package_lists_its_exports_once_in_its_stub(package):
    """The stub holds one `from module import name as name` per export and nothing else, and
    `from package import *` gives exactly those names, each the object its module defines."""
    stub = ast.parse((ROOT / package.replace(".", "/") / "__init__.pyi").read_text())
    listed = [(node.module, a.name, a.asname) for node in stub.body for a in node.names]
    assert all(isinstance(node, ast.ImportFrom) for node in stub.body)
    assert all(name == alias for _, name, alias in listed)  # a redundant alias: re-exported
    assert len(listed) == len({name for _, name, _ in listed}) == EXPORTS[package]
    code = (
        f"import importlib, json, sys\nfrom {package} import *\nimport {package}\n"
        f"names = sorted(n for n in dir() if not n.startswith('_') and n not in "
        f"('importlib', 'json', 'sys', {package.split('.')[0]!r}))\n"
        f"print(json.dumps([names, sorted({package}.__all__)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    names, exported = json.loads(out.stdout)
    assert names == exported == sorted(name for _, name, _ in listed)
    module = importlib.import_module(package)
    for source, name, _ in listed:
        if source == package:  # a submodule: `from mat import attack as attack`
            expected = importlib.import_module(f"{package}.{name}")
        else:
            expected = getattr(importlib.import_module(source), name)
        assert getattr(module, name) is expected, name
