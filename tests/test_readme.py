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
