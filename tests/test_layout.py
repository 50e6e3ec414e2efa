"""The house's two rules: imports go one way (benchmarks -> policies -> encoders -> mat), and the
shared, torch-free infrastructure (`encoders.shared`) imports no torch."""

import ast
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
    names = sorted(p.stem for p in (ROOT / "encoders" / "shared").glob("[a-z]*.py"))
    assert {"atomic", "plugins", "progress", "registry"} <= set(names)
    code = (
        f"import sys\nimport {', '.join(f'encoders.shared.{n}' for n in names)}\n"
        "print(sorted(m for m in ('torch', 'numpy', 'transformers', 'mat') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
