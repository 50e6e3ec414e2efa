"""dialgrid's appearance shift: floor tints and colour casts, seen and held out.

BabyAI draws the floor black (lightened where the agent sees it), the walls grey and objects in
six colours. A `Look` lifts the blacks to a floor tint, v -> tint + v * (255 - tint) / 255 per
channel (black becomes the tint, full white stays), then multiplies every channel by a gain (a
colour cast, as another camera or light would give). The layout, the objects and the order of
colours in each channel stay as they were: a robust policy should ignore it. Train and
valid_seen draw from the seen tints and casts, valid_unseen also from the held-out ones, at its
`held_out` rate (the same `Forms` and draws as the language).

>>> import numpy as np
>>> frame = np.zeros((1, 2, 3), np.uint8)
>>> frame[0, 1] = (100, 100, 100)  # a wall pixel next to a floor pixel: by hand,
>>> # (40 + 100 * 215 / 255) * 1.2 = 149.2, 30 + 100 * 225 / 255 = 118.2, 100 * 0.5
>>> Look(floor=(40, 30, 0), gain=(1.2, 1.0, 0.5)).apply(frame).tolist()
[[[48, 30, 0], [149, 118, 50]]]
>>> PLAIN.apply(frame) is frame  # the plain look leaves frames as minigrid rendered them
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmarks.tasks.dialgrid.language import Draw, Forms

FLOORS = Forms(
    ((0, 0, 0), (28, 28, 28), (0, 0, 40)),  # BabyAI's black, dark grey, navy
    ((64, 40, 0), (0, 56, 32)),  # brown, green
)
GAINS = Forms(
    ((1.0, 1.0, 1.0), (0.85, 0.85, 0.85)),  # as rendered, a little darker
    ((1.3, 1.0, 0.7), (0.7, 1.0, 1.3)),  # a warm cast, a cool cast
)


@dataclass(frozen=True)
class Look:
    floor: tuple[int, int, int] = (0, 0, 0)
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """The frame (..., 3) uint8 as this look shows it."""
        if self == PLAIN:
            return frame
        tint = np.asarray(self.floor, np.float32)
        out = (tint + frame.astype(np.float32) * ((255.0 - tint) / 255.0)) * np.asarray(
            self.gain, np.float32
        )
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    def to_dict(self) -> dict:
        return {"floor": list(self.floor), "gain": list(self.gain)}

    @classmethod
    def from_dict(cls, data: dict | None) -> Look:
        """A trajectory's stored look; data without one (older or plain) renders plainly."""
        if not data:
            return PLAIN
        return cls(tuple(int(v) for v in data["floor"]), tuple(float(v) for v in data["gain"]))


PLAIN = Look()


def draw_look(draw: Draw) -> Look:
    """One trajectory's look: a floor tint and a cast, each its own draw."""
    return Look(draw.pick("floor", FLOORS), draw.pick("gain", GAINS))
