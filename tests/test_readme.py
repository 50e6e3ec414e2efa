"""The README's usage example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    text = README.read_text()
    section = text.split("## MAT on your own model", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)
    stats = scope["stats"]
    assert stats.passes == 3
    assert set(stats.delta_norm) == {"txt", "act"}
    assert len(stats.losses) == 3 and stats.clean_loss == stats.losses[0]
    assert stats.delta_norm["act"] <= 0.5 + 1e-6  # its own eps
    seen = scope["seen"]  # the closure's view of the delta, pass by pass
    assert len(seen) == 3 and seen[0] == 0.0 and all(0 < n <= 1.0 + 1e-6 for n in seen[1:])


def test_the_layout_section_matches_the_tree():
    """Every path the README's Layout names exists, and every package folder is named there."""
    root = README.parent
    block = re.search(r"## Layout\n\n```\n(.*?)```", README.read_text(), re.S).group(1)
    named = set(re.findall(r"^([a-z_/]+/)", block, re.M))
    files = set(re.findall(r"\b([a-z_]+\.py)\b", block))
    for folder in named:
        assert (root / folder).is_dir(), folder
    packages = {
        str(p.parent.relative_to(root)) + "/"
        for p in root.glob("*/**/__init__.py")
        if ".venv" not in p.parts and "dialgrid" not in p.parts
    }
    assert packages <= named, packages - named
    for name in files:
        assert list(root.glob(f"*/**/{name}")) or (root / name).exists(), name


def test_the_other_methods_examples_run(capsys):
    text = README.read_text()
    section = text.split("## The other methods", 1)[1].split("\n### In a Hugging Face", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    scope: dict = {}
    for code in blocks:  # in order, in one scope: the attack example uses the first's model
        exec(compile(code, str(README), "exec"), scope)
    lines = capsys.readouterr().out.splitlines()
    assert "'freelb'" in lines[0] and "'neftune'" in lines[0]
    rows = {line.split()[0]: line.split()[1:] for line in lines[1:5]}
    passes = {name: int(row[0]) for name, row in rows.items()}
    assert passes == {"freelb": 3, "smart": 3, "r3f": 2, "neftune": 1}  # the table's forwards
    for name, row in rows.items():  # the budget, realised (FreeLB's ball: at most)
        assert 0 < float(row[1]) <= 0.05 * 1.05 and (name == "freelb" or float(row[1]) > 0.047)
    result = scope["result"]
    with __import__("torch").no_grad():
        clean = float(
            (scope["model"](scope["tokens"]).argmax(-1) == scope["labels"]).float().mean()
        )
    assert result.accuracy[0] == clean and list(result.accuracy) == sorted(result.accuracy)[::-1]
