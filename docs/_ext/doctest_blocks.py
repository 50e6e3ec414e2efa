"""A griffe extension for the API reference: a docstring's doctest becomes a `pycon` block.

Our docstrings are prose with runnable `>>>` examples (the test suite runs them). Markdown
would read `>>>` as three nested block quotes, so each run of doctest lines (the prompts, their
continuations and the expected output, up to a blank line, as doctest reads them) is fenced
before rendering. `tests/test_docs.py` tests `fence_doctests`.
"""

from __future__ import annotations

import re

import griffe

PROMPT = re.compile(r"^(\s*)>>>( |$)")


def fence_doctests(text: str) -> str:
    """Fence every doctest of a docstring's text as a `pycon` block; other lines stay."""
    out: list[str] = []
    doctest = authored = False  # inside a doctest we fence; inside a block the author fenced
    indent = ""
    for line in text.split("\n"):
        if doctest and not line.strip():
            out.append(f"{indent}```")
            doctest = False
        elif not doctest and line.lstrip().startswith(("```", "~~~")):
            authored = not authored
        elif not doctest and not authored and (match := PROMPT.match(line)):
            indent = match.group(1)
            if out and out[-1].strip():
                out.append("")
            out.append(f"{indent}```pycon")
            doctest = True
        out.append(line)
    if doctest:
        out.append(f"{indent}```")
    return "\n".join(out)


class DoctestBlocks(griffe.Extension):
    """Runs once the object tree is built: every docstring, aliases' targets included."""

    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = fence_doctests(obj.docstring.value)

    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        self.on_object(obj=pkg)  # a package's own docstring (on_object skips the root)
