"""A griffe extension for the API reference: a dataclass field's comment is its docstring.

Our configs are frozen dataclasses that say what each field means in a comment on its line
(STYLE 10), wrapped onto comment-only lines below it; griffe reads docstrings, not comments.
For a class attribute without a docstring, the comment after the code on its line(s) and the
comment-only lines directly below that continue it (indented as the field, up to the next
statement or a blank line) become its docstring, joined into one line. Such lines right above a
field with no comment of its own may introduce that field instead, so there they count only
where the comment above them stops mid-sentence; a comment block is never given to the field
below it (it may as well head a group of fields). A field with no comment on its line gets
nothing.

A dataclass's fields are its constructor's parameters, so its docstring also gets an `Args:`
section, one row per parameter of griffe's generated `__init__` (inherited fields too), where
mkdocstrings shows each one's type, default and description; it goes before the first
example, and not where the docstring has an `Args:` section of its own. The fields are then
taken out of the class's members, so that each is shown once, in the table. Tested in
`tests/test_docs_field_comments.py`.
"""

from __future__ import annotations

import ast
import functools
import io
import re
import tokenize

import griffe

PRAGMA = re.compile(r"^(noqa|type:|pragma|fmt:)")  # tools' comments, not prose
OWN_SECTION = re.compile(r"^(Args|Arguments|Parameters):\s*$", re.M)
FIRST_EXAMPLE = re.compile(r"^(>>>|```)", re.M)  # a doctest, or one DoctestBlocks has fenced
BLOCK_MARKS = (">", "#", "-", "+", "*")  # Markdown reads a line starting so as a quote, a list...
# words a sentence does not end on: a comment that ends on one goes on below
RUN_ON = {"a", "an", "and", "as", "at", "by", "for", "from", "in", "into", "is", "of", "on", "or"}
RUN_ON |= {"so", "than", "that", "the", "to", "with"}


@functools.lru_cache(maxsize=16)
def comments(code: str) -> dict[int, tuple[int, str, bool]]:
    """Each comment of `code` by line: (column, text without '#', alone on its line)."""
    found = {}
    for token in tokenize.generate_tokens(io.StringIO(code).readline):
        if token.type == tokenize.COMMENT:
            row, col = token.start
            found[row] = (col, token.string[1:].strip(), not token.line[:col].strip())
    return found


def runs_on(text: str) -> bool:
    """Whether a comment stops mid-sentence: on a comma, a colon, "the", "of", ..."""
    words = text.split()
    return text.endswith((",", ":", ";", "(", "+", "-")) or bool(words) and words[-1] in RUN_ON


def field_comment(code: str, lineno: int, endlineno: int, col: int) -> str | None:
    """The comment of the statement on lines `lineno`..`endlineno` (indented `col`), or None.

    >>> code = "a = 1  # one\\n# more\\n\\nb = 2\\n# about c\\nc = 3  # c\\n"
    >>> field_comment(code, 1, 1, 0), field_comment(code, 4, 4, 0), field_comment(code, 6, 6, 0)
    ('one more', None, 'c')
    """
    found, lines = comments(code), code.splitlines()
    parts = [found[r][1] for r in range(lineno, endlineno + 1) if r in found and not found[r][2]]
    if not parts:
        return None
    block, row = [], endlineno + 1
    while row in found and found[row][2] and found[row][0] == col:
        block.append(found[row][1])
        row += 1
    # Comment lines right above a statement with no comment of its own may be about that one
    # instead (what follows is its only description), so they continue this field's comment
    # only where it stops mid-sentence; anywhere else (a blank line or a commented statement
    # next) they are this field's.
    after = lines[row - 1] if row <= len(lines) else ""
    above_next = bool(after.strip()) and not (row in found and not found[row][2])
    if not above_next or runs_on(parts[-1]):
        parts += block
    text = " ".join(part for part in parts if part and not PRAGMA.match(part))
    return text or None


def describe(param: griffe.Parameter) -> str:
    """A parameter's description for its `Args:` row: its field's docstring, indented on."""
    return param.docstring.value.replace("\n", "\n        ") if param.docstring else ""


def with_args(docstring: str, rows: list[str]) -> str:
    """`docstring` with an `Args:` section of `rows` before its first example (or at its end)."""
    section = "Args:\n" + "\n".join(f"    {row}" for row in rows)
    match = FIRST_EXAMPLE.search(docstring)
    if match is None:
        return f"{docstring.rstrip()}\n\n{section}".lstrip()
    head, tail = docstring[: match.start()].rstrip(), docstring[match.start() :]
    return f"{head}\n\n{section}\n\n{tail}".lstrip()


class FieldComments(griffe.Extension):
    """Fields' comments as their docstrings; a dataclass's fields as an `Args:` section."""

    def on_attribute_instance(
        self, *, node: ast.AST | griffe.ObjectNode, attr: griffe.Attribute, agent, **kwargs
    ) -> None:
        # class level only (agent.current is the function for `self.x = ...` in __init__)
        if attr.docstring is not None or not isinstance(node, ast.stmt):
            return
        if not isinstance(agent, griffe.Visitor) or not isinstance(agent.current, griffe.Class):
            return
        end = node.end_lineno or node.lineno
        text = field_comment(agent.code, node.lineno, end, node.col_offset)
        if text is not None:
            attr.docstring = griffe.Docstring(
                "\\" + text if text.startswith(BLOCK_MARKS) else text,
                lineno=node.lineno,
                endlineno=end,
                parent=attr,
                parser=agent.docstring_parser,
                parser_options=agent.docstring_options,
            )

    def on_class(self, *, cls: griffe.Class, **kwargs) -> None:
        # runs once every package's dataclasses are given their generated __init__
        init = cls.members.get("__init__")
        if "dataclass" not in cls.labels or not isinstance(init, griffe.Function):
            return
        if init.lineno != 0 or init.docstring is not None:  # a hand-written __init__
            return
        params = [p for p in init.parameters if p.name != "self"]
        if not params or cls.docstring is None:  # (every public class of ours has one)
            return
        if not OWN_SECTION.search(cls.docstring.value):
            rows = [f"{p.name}: {describe(p)}".rstrip() for p in params]
            cls.docstring.value = with_args(cls.docstring.value, rows)
        # Each field once: its row in the table, not also an attribute entry below it.
        for param in params:
            if isinstance(cls.members.get(param.name), griffe.Attribute):
                cls.del_member(param.name)
