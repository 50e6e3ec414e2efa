"""dialgrid's language: a grammar of instructions and oracle answers with held-out phrasings.

Every choice of wording is a *form family* (`Forms`): a seen part, which train and valid_seen
draw from, and a held-out part, which only a split with `held_out > 0` (valid_unseen) draws
from, at that rate per draw. So an unseen episode carries words and phrasings training never
showed: other verbs ("approach", "fetch"), object and colour words ("orb", "crimson"), clause
orders ("the {0}, lift it up"), politeness and filler ("kindly", "um,"), connectives, and the
oracle's own phrasings ("Look ahead on the left: ...").

The first seen form of every family is the single template the data had before this grammar
(`language="template"` keeps exactly that text, with no random draws).

>>> import numpy as np
>>> draw = Draw(np.random.default_rng(0), held_out=0.0)
>>> instruction("pickup", [("ball", "red", None)], 0, draw, noise=0.0, typos=0.0)
'grab the red toy ball'
>>> draw.held_out_families
[]
>>> TEMPLATE.location_answer("ball", "red", 7, 3, None)  # bearing 7: front left
'The red ball is to your front left, 3 steps away.'
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Forms:
    """One form family: what training may show, and what only an unseen split may."""

    seen: tuple[Any, ...]
    held_out: tuple[Any, ...]

    def __post_init__(self) -> None:
        if not self.seen or not self.held_out:
            raise ValueError("a form family needs at least one seen and one held-out form")
        if set(self.seen) & set(self.held_out):
            raise ValueError(
                f"a form is both seen and held out: {set(self.seen) & set(self.held_out)}"
            )


# -- instructions ------------------------------------------------------------------------------

VERBS = {  # {0}: the (moved) object's words, {1}: the fixed object's
    "goto": Forms(
        ("go to the {0}", "walk to the {0}", "head to the {0}"),
        ("approach the {0}", "make your way over to the {0}"),
    ),
    "pickup": Forms(
        ("pick up the {0}", "grab the {0}"),
        ("take the {0}", "fetch the {0}", "the {0}, lift it up"),
    ),
    "open": Forms(
        ("open the {0}", "pull the {0} open"),
        ("swing the {0} open", "the {0}, get it open"),
    ),
    "putnext": Forms(
        ("put the {0} next to the {1}", "place the {0} beside the {1}"),
        ("set the {0} down by the {1}", "drop the {0} alongside the {1}"),
    ),
}
NOUNS = {
    "ball": Forms(("ball", "toy ball"), ("sphere", "orb")),
    "box": Forms(("box", "crate"), ("chest", "carton")),
    "key": Forms(("key", "metal key"), ("latchkey", "keycard")),
    "door": Forms(("door", "doorway"), ("gate", "portal")),
}
COLOURS = {
    "red": Forms(("red",), ("crimson", "scarlet")),
    "green": Forms(("green",), ("emerald", "olive")),
    "blue": Forms(("blue",), ("azure", "navy")),
    "purple": Forms(("purple",), ("violet", "lilac")),
    "yellow": Forms(("yellow",), ("golden", "amber")),
    "grey": Forms(("grey", "gray"), ("silver", "ashen")),
}
LOCATIONS = {  # BabyAI's location words, in multi-room levels
    "left": Forms(("on your left",), ("off to your left",)),
    "right": Forms(("on your right",), ("off to your right",)),
    "front": Forms(("in front of you",), ("straight ahead of you",)),
    "behind": Forms(("behind you",), ("at your back",)),
}
# Wrappers, each applied at the rate `noise`; a connective only from the second subgoal on.
POLITE = Forms(("please {0}", "{0}, please"), ("kindly {0}", "could you {0}"))
FILLER = Forms(("now {0}", "ok, {0}"), ("alright, {0}", "um, {0}"))
CONNECTIVES = Forms(("then {0}", "next, {0}"), ("after that, {0}", "and now {0}"))


@dataclass
class Draw:
    """The random choices of one trajectory: `held_out` is the chance that a draw comes from a
    family's held-out part. Each draw is recorded, so the data can say how much was held out."""

    rng: np.random.Generator
    held_out: float
    drawn: int = 0
    held_out_families: list[str] = field(default_factory=list)

    def pick(self, name: str, forms: Forms) -> Any:
        self.drawn += 1
        unseen = self.held_out > 0 and self.rng.random() < self.held_out
        part = forms.held_out if unseen else forms.seen
        if unseen:
            self.held_out_families.append(name)
        return part[int(self.rng.integers(len(part)))]

    def chance(self, rate: float) -> bool:
        return rate > 0 and self.rng.random() < rate

    def take(self) -> dict[str, Any]:
        """The draws since the last take (drawn, held-out families), and restart the count."""
        out = {"drawn": self.drawn, "held_out": self.held_out_families}
        self.drawn, self.held_out_families = 0, []
        return out


def instruction(
    verb: str,
    objects: Sequence[tuple[str, str | None, str | None]],
    k: int,
    draw: Draw,
    noise: float,
    typos: float,
) -> str:
    """One subgoal's instruction: objects are (type, colour or None when left vague, location
    word or None); k is the subgoal's index (a connective needs something before it)."""
    parts = []
    for kind, colour, loc in objects:
        words = draw.pick(f"noun:{kind}", NOUNS[kind])
        if colour is not None:
            words = f"{draw.pick(f'colour:{colour}', COLOURS[colour])} {words}"
        if loc is not None:
            words += " " + draw.pick(f"location:{loc}", LOCATIONS[loc])
        parts.append(words)
    text = draw.pick(f"verb:{verb}", VERBS[verb]).format(*parts)
    for name, wrapper in (("polite", POLITE), ("filler", FILLER)):
        if draw.chance(noise):
            text = draw.pick(name, wrapper).format(text)
    if k > 0 and draw.chance(noise):
        text = draw.pick("connective", CONNECTIVES).format(text)
    return " ".join(_typo(w, draw.rng) if draw.chance(typos) else w for w in text.split())


def _typo(word: str, rng: np.random.Generator) -> str:
    """Two neighbouring inner letters swapped (a typing slip); short words are left alone."""
    if len(word) < 4 or not word.isalpha():
        return word
    i = int(rng.integers(1, len(word) - 2))
    return word[:i] + word[i + 1] + word[i] + word[i + 2 :]


def template_instruction(verb: str, objects: Sequence[tuple[str, str | None, str | None]]) -> str:
    """The single-template instruction (the first seen form of every family, no wrappers)."""
    parts = []
    for kind, colour, loc in objects:
        words = kind if colour is None else f"{colour} {kind}"
        parts.append(words + (f" {LOCATIONS[loc].seen[0]}" if loc else ""))
    return VERBS[verb].seen[0].format(*parts)


def _alternatives(words) -> str:
    return "|".join(sorted(map(re.escape, words), key=len, reverse=True))  # longest first


_COLOUR_WORD = {w: c for c, forms in COLOURS.items() for w in forms.seen + forms.held_out}
_NOUN_WORD = {w: n for n, forms in NOUNS.items() for w in forms.seen + forms.held_out}
_COLOUR = re.compile(rf"\b({_alternatives(_COLOUR_WORD)})\b")
_MENTION = re.compile(rf"\b(?:({_alternatives(_COLOUR_WORD)}) )?({_alternatives(_NOUN_WORD)})\b")


def mentions(text: str) -> list[tuple[str | None, str]]:
    """(colour or None, object type) of each object a text names, in order, reading every
    seen and held-out word (what a reader who knows the whole grammar understands).

    >>> mentions("drop the crimson orb alongside the gray crate")
    [('red', 'ball'), ('grey', 'box')]
    """
    return [(_COLOUR_WORD.get(c), _NOUN_WORD[n]) for c, n in _MENTION.findall(text.lower())]


def colour_named(text: str) -> str | None:
    """The colour of the first colour word in a text, e.g. an appearance answer's.

    >>> colour_named("That orb looks scarlet.")
    'red'
    """
    found = _COLOUR.search(text.lower())
    return None if found is None else _COLOUR_WORD[found.group(1)]


# -- the oracle's answers ------------------------------------------------------------------------

ANSWERS = {  # {thing}: colour and noun; {where}: a bearing; {steps}: "3 steps"; {room}: ", in ..."
    "location": Forms(
        (
            "the {thing} is {where}, {steps} away{room}.",
            "{where}, {steps} away{room}, is the {thing}.",
        ),
        (
            "you will find the {thing} {where}, {steps} off{room}.",
            "look {where}: the {thing} is {steps} away{room}.",
        ),
    ),
    "holding": Forms(("you are holding the {thing}.",), ("the {thing} is in your hands.",)),
    "appearance": Forms(
        ("the {noun} is {colour}.", "it is a {colour} {noun}."),
        ("that {noun} looks {colour}.", "the colour of the {noun} is {colour}."),
    ),
    "door": Forms(
        ("the {noun} is {colour} and {state}.", "it is a {colour} {noun}, {state}."),
        ("that {noun} looks {colour} and is {state}.", "the {noun}: {colour}, {state}."),
    ),
    "direction": Forms(
        ("you should {turn}.", "{turn}."), ("try to {turn}.", "your best bet is to {turn}.")
    ),
    "stay": Forms(("you don't need to move.",), ("stay right where you are.",)),
    # DialFRED's eight bearings (clockwise from ahead) and four turns, as one form each
    "bearings": Forms(
        (
            (
                "in front of you",
                "to your front right",
                "to your right",
                "to your rear right",
                "behind you",
                "to your rear left",
                "to your left",
                "to your front left",
            ),
        ),
        (
            (
                "straight ahead",
                "ahead on the right",
                "on your right side",
                "behind you on the right",
                "right behind you",
                "behind you on the left",
                "on your left side",
                "ahead on the left",
            ),
        ),
    ),
    "turns": Forms(
        (("go straight ahead", "turn right", "turn around", "turn left"),),
        (("keep going forward", "veer right", "double back", "veer left"),),
    ),
}


@dataclass(frozen=True)
class Speaker:
    """The oracle's phrasing for one trajectory: one form per answer family and a word per
    colour and object type. Stored with the trajectory, so the online oracle says what the
    recorded one said."""

    location: str
    holding: str
    appearance: str
    door: str
    direction: str
    stay: str
    bearings: tuple[str, ...]
    turns: tuple[str, ...]
    colours: tuple[tuple[str, str], ...]  # (colour, word)
    nouns: tuple[tuple[str, str], ...]  # (object type, word)

    def thing(self, kind: str, colour: str) -> str:
        return f"{dict(self.colours)[colour]} {dict(self.nouns)[kind]}"

    def location_answer(
        self, kind: str, colour: str, bearing: int | None, steps: int, room: str | None
    ) -> str:
        """`bearing` indexes the eight bearings; None means the agent holds the object."""
        if bearing is None:
            return _sentence(self.holding.format(thing=self.thing(kind, colour)))
        steps = int(steps)
        return _sentence(
            self.location.format(
                thing=self.thing(kind, colour),
                where=self.bearings[bearing],
                steps=f"{steps} step{'s' * (steps != 1)}",
                room=f", in {room}" if room else "",
            )
        )

    def appearance_answer(self, kind: str, colour: str, state: str | None = None) -> str:
        noun, word = dict(self.nouns)[kind], dict(self.colours)[colour]
        if state is not None:
            return _sentence(self.door.format(noun=noun, colour=word, state=state))
        return _sentence(self.appearance.format(noun=noun, colour=word))

    def direction_answer(self, turn: int | None) -> str:
        """`turn` indexes the four turns; None: at the goal and facing its way."""
        if turn is None:
            return _sentence(self.stay)
        return _sentence(self.direction.format(turn=self.turns[turn]))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Speaker:
        rows = ("bearings", "turns", "colours", "nouns")  # JSON gives lists back
        tuples = {k: tuple(tuple(v) if isinstance(v, list) else v for v in data[k]) for k in rows}
        return cls(**{**data, **tuples})


def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:]


def speaker(draw: Draw | None) -> Speaker:
    """A trajectory's speaker drawn by `draw`; None gives DialFRED's templates (`TEMPLATE`)."""

    def pick(name: str, forms: Forms) -> Any:
        return forms.seen[0] if draw is None else draw.pick(name, forms)

    answers = {name: pick(name, forms) for name, forms in ANSWERS.items()}
    colours = tuple((c, pick(f"colour:{c}", forms)) for c, forms in COLOURS.items())
    nouns = tuple((n, pick(f"noun:{n}", forms)) for n, forms in NOUNS.items())
    return Speaker(**answers, colours=colours, nouns=nouns)


TEMPLATE = speaker(None)
