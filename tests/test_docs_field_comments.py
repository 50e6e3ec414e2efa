"""The API reference's griffe extension that reads dataclass fields' comments as docstrings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

griffe = pytest.importorskip("griffe")

ROOT = Path(__file__).resolve().parents[1]
EXTENSION = f"{ROOT / 'docs' / '_ext' / 'field_comments.py'}:FieldComments"  # as mkdocs.yml

SOURCE = '''\
"""A module."""

from dataclasses import dataclass


@dataclass(frozen=True)
class Config:
    """Options.

    >>> Config().size
    2
    """

    size: int = 2  # items a batch holds,
    # the last one too
    rate: float = 0.5
    steps: int = 3  # passes per batch
    # the noise's seed: a block above a field is neither field's
    seed: int = 0
    mode: str = "sum"  # "sum": the total
    # "mean": over the count
    eps: float = 1e-8  # >0: keeps the division finite

    scale: float = (
        1.0  # inside the brackets
    )


class Plain:
    """A class."""

    limit = 3  # a plain class attribute's comment counts too

    def __init__(self) -> None:
        self.count = 0  # an instance attribute set in __init__ is not a field
'''


def docstring(obj) -> str | None:
    return obj.docstring.value if obj.docstring is not None else None


def test_field_comments_become_docstrings_and_a_dataclass_gets_args(tmp_path):
    (tmp_path / "fieldmod.py").write_text(SOURCE)
    extensions = griffe.load_extensions(EXTENSION)
    module = griffe.load("fieldmod", search_paths=[tmp_path], extensions=extensions)
    config, plain = module["Config"], module["Plain"]
    # Each field once: a row of the table, no longer an attribute entry of the class.
    assert [name for name in config.members if name != "__init__"] == []
    fields = {p.name: docstring(p) for p in config["__init__"].parameters if p.name != "self"}
    assert fields == {
        "size": "items a batch holds, the last one too",  # the comma: it goes on below
        "rate": None,
        "steps": "passes per batch",
        "seed": None,
        "mode": '"sum": the total "mean": over the count',
        "eps": "\\>0: keeps the division finite",  # not a Markdown quote
        "scale": "inside the brackets",
    }
    assert docstring(config) == (
        "Options.\n\n"
        "Args:\n"
        "    size: items a batch holds, the last one too\n"
        "    rate:\n"
        "    steps: passes per batch\n"
        "    seed:\n"
        '    mode: "sum": the total "mean": over the count\n'
        "    eps: \\>0: keeps the division finite\n"
        "    scale: inside the brackets\n\n"
        ">>> Config().size\n"
        "2"
    )
    assert docstring(plain["limit"]) == "a plain class attribute's comment counts too"
    assert docstring(plain["count"]) is None
    assert docstring(plain) == "A class."


def test_mat_configs_fields_read_their_comments():
    from mat.config import MomentConfig

    extensions = griffe.load_extensions(EXTENSION)
    cfg = griffe.load("mat.config", search_paths=[ROOT], extensions=extensions)["MomentConfig"]
    source = (ROOT / "mat" / "config.py").read_text().splitlines()
    eps_line = next(line for line in source if line.startswith("    eps: float = "))
    args = docstring(cfg).split("Args:\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert f"    eps: {eps_line.split('# ', 1)[1]}" in args
    assert [row.split(":", 1)[0].strip() for row in args] == [
        field.name for field in dataclasses.fields(MomentConfig)
    ]
