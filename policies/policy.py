"""A performer as a whole: its spec (variant, config, vocabularies), encoders and MAPer.

The spec is everything needed to rebuild the model from a checkpoint; it is stored in every
checkpoint as plain data.

>>> from policies.config import TINY_ENCODERS
>>> config = PolicyConfig(**TINY_ENCODERS, d_model=16, heads=2, ff=32)
>>> spec = PolicySpec("dialmat", config, ("left", "right", "stop"), ("ball",),
...                   Vocab.build(["go to the ball"]), (56, 56, 3))
>>> PolicySpec.from_dict(spec.to_dict()) == spec
True
>>> performer = Performer(spec)
>>> sorted(performer.model.sites())
['act', 'ans', 'img', 'txt']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from policies.config import PolicyConfig
from policies.data import Vocab
from policies.features import Featurizer
from policies.maper import MAPer
from policies.overrides import from_data, to_data


@dataclass(frozen=True)
class PolicySpec:
    variant: str
    config: PolicyConfig
    actions: tuple[str, ...]  # the task's action vocabulary, in its order
    objects: tuple[str, ...]  # object classes of interactions; () for none
    vocab: Vocab  # the words of the training texts (for the `words` role and the Questioner)
    frame_shape: tuple[int, int, int]
    object_actions: tuple[str, ...] = ()  # the actions that take an object (interactions)

    def to_dict(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "config": to_data(self.config),
            "actions": list(self.actions),
            "objects": list(self.objects),
            "vocab": list(self.vocab.words),
            "frame_shape": list(self.frame_shape),
            "object_actions": list(self.object_actions),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySpec:
        return cls(
            data["variant"],
            from_data(PolicyConfig, data["config"], "policy"),
            tuple(data["actions"]),
            tuple(data["objects"]),
            Vocab(tuple(data["vocab"])),
            tuple(data["frame_shape"]),
            tuple(data.get("object_actions", ())),
        )


class Performer:
    """The spec's frozen encoders and a MAPer on top (weights from `torch.manual_seed` now).

    Args:
        spec: the policy's config, vocabulary, actions, objects and frame shape.
        device: where the encoders and the model live, e.g. "cpu" or "cuda".
    """

    def __init__(self, spec: PolicySpec, device: str = "cpu") -> None:
        self.spec, self.device = spec, device
        self.featurizer = Featurizer(spec.config, spec.vocab, device)
        self.model = MAPer(
            spec.config,
            self.featurizer.text_dims(),
            self.featurizer.frame_dims(spec.frame_shape),
            num_actions=len(spec.actions),
            num_objects=len(spec.objects),
            vocab_size=len(spec.vocab),
            frame_grids=self.featurizer.frame_grids(spec.frame_shape),
        ).to(device)
