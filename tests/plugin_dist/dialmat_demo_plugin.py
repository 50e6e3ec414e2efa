"""A third-party encoder: a bag of hashed words, as a user would write one."""

import zlib

import torch

import encoders


class BagOfWords(encoders.Encoder):
    modality = "text"

    def __init__(self, dim=8, buckets=64, seed=0):
        super().__init__("demo-bow", {"dim": dim, "buckets": buckets}, "random")
        g = torch.Generator().manual_seed(seed)
        self.table = torch.nn.Embedding(buckets, dim)
        self.table.weight.data = torch.randn(buckets, dim, generator=g)
        self.buckets, self.embed_dim = buckets, dim
        self.freeze()

    def encode(self, batch):
        ids = [[zlib.crc32(w.encode()) % self.buckets for w in s.split()] for s in batch]
        length = max(len(i) for i in ids)
        padded = torch.tensor([i + [0] * (length - len(i)) for i in ids])
        mask = torch.tensor([[1] * len(i) + [0] * (length - len(i)) for i in ids]).bool()
        tokens = self.table(padded)
        pooled = (tokens * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
        return encoders.Features(pooled=pooled, tokens=tokens, mask=mask)


@encoders.hookimpl
def register_encoders(register):
    register(
        "demo-bow",
        lambda pretrained=False, **kw: BagOfWords(**kw),
        modality="text",
        description="hashed bag of words (example plugin)",
    )


# -- a third-party perturbation method ---------------------------------------------------------

import dataclasses  # noqa: E402

import mat  # noqa: E402


@dataclasses.dataclass(frozen=True)
class SignStepConfig:
    step: float = 0.1  # every step adds step * sign(g), unbounded
    granularity: str = "sample"


class SignStep(mat.Perturbation):
    """Signed ascent steps of a fixed size (a toy method, as a user would write one)."""

    method = "demo-sign"
    config_class = SignStepConfig

    def _step(self, grad, scale):
        self.delta.add_(grad.sign() * self.config.step)


@encoders.hookimpl
def register_perturbations(register):
    register("demo-sign", SignStep, description="signed steps of a fixed size (example plugin)")
