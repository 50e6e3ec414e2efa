"""Demos -> one padded batch of `Inputs` and targets.

>>> import numpy as np
>>> from policies.config import TINY_ENCODERS, PolicyConfig
>>> from policies.data import Demo, Vocab
>>> from policies.features import Featurizer
>>> config = PolicyConfig(text=("words",), image=("resnet",), **TINY_ENCODERS)
>>> fz = Featurizer(config, Vocab.build(["go"]))
>>> demos = [Demo("a", "go", (), np.zeros((2, 56, 56, 3), np.uint8), (0, 1), (-1, 0))]
>>> inputs, actions, objects = collate(demos, [()], fz.text, [fz.frames(d.frames) for d in demos],
...                                    num_actions=3, num_objects=2)
>>> inputs.prev_actions.tolist(), actions.tolist(), objects.tolist()
([[3, 0]], [[0, 1]], [[-100, 0]])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from policies.data import Demo
from policies.features import TextFeatures
from policies.maper import Inputs

IGNORE = -100  # F.cross_entropy's ignore_index


def choose_answers(
    demos: Sequence[Demo], rate: float, generator: torch.Generator
) -> list[tuple[str, ...]]:
    """Each stored answer kept with probability `rate` (one draw per answer, in order)."""
    out = []
    for demo in demos:
        keep = torch.rand(len(demo.answers), generator=generator) < rate
        out.append(tuple(a for a, k in zip(demo.answers, keep.tolist()) if k))
    return out


def collate(
    demos: Sequence[Demo],
    answers: Sequence[tuple[str, ...]],
    text: Callable[[Sequence[str]], dict[str, TextFeatures]],
    frames: Sequence[dict[str, np.ndarray]],
    num_actions: int,
    num_objects: int,
) -> tuple[Inputs, torch.Tensor, torch.Tensor]:
    """`text` featurises strings, `frames[i]` are demo i's frame features (role -> (T_i, F))."""
    b = len(demos)
    t = max(len(d.actions) for d in demos)
    slots = max(1, max(len(a) for a in answers))  # at least one slot, all padding if unused
    flat = [a[j] if j < len(a) else "" for a in answers for j in range(slots)]
    answer_mask = torch.tensor([[j < len(a) for j in range(slots)] for a in answers])
    frame_mask = torch.zeros(b, t, dtype=torch.bool)
    actions = torch.full((b, t), IGNORE, dtype=torch.long)
    objects = torch.full((b, t), IGNORE, dtype=torch.long)
    prev_actions = torch.full((b, t), num_actions, dtype=torch.long)  # the start token
    prev_objects = torch.full((b, t), num_objects, dtype=torch.long)  # "no object"
    frame_feats = {role: torch.zeros(b, t, feats.shape[1]) for role, feats in frames[0].items()}
    for i, demo in enumerate(demos):
        n = len(demo.actions)
        frame_mask[i, :n] = True
        acts = torch.tensor(demo.actions)
        objs = torch.tensor(demo.objects)
        actions[i, :n] = acts
        objects[i, :n] = torch.where(objs >= 0, objs, IGNORE)
        prev_actions[i, 1:n] = acts[:-1]  # step t sees the action before it, never its own
        prev_objects[i, 1:n] = torch.where(objs[:-1] >= 0, objs[:-1], num_objects)
        for role, feats in frames[i].items():
            frame_feats[role][i, :n] = torch.from_numpy(np.asarray(feats[:n]))
    inputs = Inputs(
        text=text([d.instruction for d in demos]),
        answers=text(flat),
        answer_mask=answer_mask,
        frames=frame_feats,
        frame_mask=frame_mask,
        prev_actions=prev_actions,
        prev_objects=prev_objects,
    )
    return inputs, actions, objects
