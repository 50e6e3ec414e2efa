"""wording's grammar: one instruction naming a target object, most with a distractor clause.

The vocabulary is dialgrid's (`dialgrid.language`: its colours, object nouns, go-to and pick-up
verbs, politeness and filler wrappers), plus two families of its own: the distractor's clause
("walk past the {0}") and the clause order that joins the two clauses. Every family has a seen
part, which train, valid and test draw from, and a held-out part, split in two halves by
alternating forms (`halves`): heldout_valid draws only from half A, heldout_test only from
half B, so no held-out form of one occurs in the other. The halves were also chosen so that no
word that training never shows is in both ("you" only in B's: "could you", "once you"), which
the tests check by scanning the words.

Both objects appear in every order, and each part (seen, A, B) has orders with the distractor
first and orders with the target first: the position of a clause does not give the label away.

>>> import numpy as np
>>> from benchmarks.tasks.dialgrid.language import Draw
>>> draw = Draw(np.random.default_rng(0), held_out=0.0)
>>> sentence(LABELS.index("red ball"), LABELS.index("blue box"), "seen", draw, wrap_rate=0.0)
'avoid the blue box and grab the red toy ball'
>>> draw = Draw(np.random.default_rng(0), held_out=1.0)
>>> sentence(LABELS.index("red ball"), LABELS.index("blue box"), "A", draw, wrap_rate=0.0)
'take the crimson sphere, but first steer clear of the azure chest'
"""

from __future__ import annotations

from benchmarks.tasks.dialgrid.language import COLOURS, FILLER, NOUNS, POLITE, VERBS, Draw, Forms

TYPES = ("ball", "box", "key")  # the objects one can go to and pick up (a door cannot be)
LABELS = tuple(f"{colour} {kind}" for colour in COLOURS for kind in TYPES)  # 6 x 3 = 18
PARTS = ("seen", "A", "B")  # what train/valid/test, heldout_valid and heldout_test draw from

# The target's clause: dialgrid's go-to and pick-up verbs, one family (either action names it),
# less its object-first form ("the {0}, lift it up"): inside an order or after "kindly" it
# stops being a sentence.
ACTIONS = Forms(
    VERBS["goto"].seen + VERBS["pickup"].seen,
    tuple(
        f for f in VERBS["goto"].held_out + VERBS["pickup"].held_out if not f.startswith("the {0}")
    ),
)
# The distractor's clause: an object to pass by. "walk past" against the target's "walk to",
# and B's "go around" against "go to": a verb's first word alone does not say which clause it is.
AVOID = Forms(
    ("walk past the {0}", "avoid the {0}", "ignore the {0}"),
    ("steer clear of the {0}", "keep away from the {0}", "pay no attention to the {0}",
     "go around the {0}"),
)  # fmt: skip
# How the two clauses are joined ({t}: the target's clause, {d}: the distractor's). Seen, A
# and B each hold one order with the distractor first and one with the target first (or two).
ORDERS = Forms(
    ("{d}, then {t}", "{d} and {t}", "{t}, then {d}", "{t} and {d}"),
    ("{d}, and after that {t}", "once you {d}, {t}", "{t}, but first {d}", "{t} while you {d}"),
)

FAMILIES: dict[str, Forms] = {
    "action": ACTIONS,
    "avoid": AVOID,
    "order": ORDERS,
    "polite": POLITE,
    "filler": FILLER,
    **{f"colour:{c}": COLOURS[c] for c in COLOURS},
    **{f"noun:{t}": NOUNS[t] for t in TYPES},
}


def halves(forms: Forms) -> tuple[Forms, Forms]:
    """The family as half A and half B see it: the seen forms and every other held-out form.

    >>> [f.held_out for f in halves(COLOURS["red"])]
    [('crimson',), ('scarlet',)]
    """
    return Forms(forms.seen, forms.held_out[0::2]), Forms(forms.seen, forms.held_out[1::2])


def part_forms(part: str) -> dict[str, tuple[str, ...]]:
    """The forms a part draws from, per family: the seen ones, or a half's held-out ones.

    >>> part_forms("B")["colour:red"]
    ('scarlet',)
    """
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r}; valid: {', '.join(PARTS)}")
    if part == "seen":
        return {name: forms.seen for name, forms in FAMILIES.items()}
    return {name: halves(forms)[PARTS.index(part) - 1].held_out for name, forms in FAMILIES.items()}


_HALVES = {name: halves(forms) for name, forms in FAMILIES.items()}


def _pick(name: str, part: str, draw: Draw) -> str:
    # A Draw at held_out 1.0 always takes the half's held-out forms, at 0.0 the seen ones.
    forms = FAMILIES[name] if part == "seen" else _HALVES[name][PARTS.index(part) - 1]
    return draw.pick(name, forms)


def _object(label: int, part: str, draw: Draw) -> str:
    colour, kind = LABELS[label].split()
    return f"{_pick(f'colour:{colour}', part, draw)} {_pick(f'noun:{kind}', part, draw)}"


def sentence(target: int, distractor: int | None, part: str, draw: Draw, wrap_rate: float) -> str:
    """One instruction whose target is `LABELS[target]`, with a clause about `distractor` (an
    index into LABELS, or None for a single-object instruction), worded from `part`. `draw`
    must have held_out 0.0 for the seen part and 1.0 for a held-out half."""
    if distractor == target:
        raise ValueError(f"the distractor must differ from the target {LABELS[target]!r}")
    text = _pick("action", part, draw).format(_object(target, part, draw))
    # politeness on the target's clause ("once you ..., could you fetch ..."), filler on all
    if draw.chance(wrap_rate):
        text = _pick("polite", part, draw).format(text)
    if distractor is not None:
        avoid = _pick("avoid", part, draw).format(_object(distractor, part, draw))
        text = _pick("order", part, draw).format(t=text, d=avoid)
    if draw.chance(wrap_rate):
        text = _pick("filler", part, draw).format(text)
    return text
