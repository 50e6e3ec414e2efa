"""Built-in plugin: ResNet image features through timm."""

from __future__ import annotations

from typing import Any

import torch

from encoders.base import Features, ImageEncoder
from encoders.hookspecs import hookimpl
from encoders.weights import (
    WeightsNotFoundError,
    cached_hub_file,
    hub_cache_dir,
    load_state_file,
    looks_like_path,
    wants_weights,
)
from mat.shared.registry import Register

MEAN = (0.485, 0.456, 0.406)  # ImageNet statistics, as timm's ResNets expect
STD = (0.229, 0.224, 0.225)
# One BasicBlock per stage, 8..64 channels: a few thousand parameters, builds in milliseconds.
TINY: dict[str, Any] = {"layers": (1, 1, 1, 1), "channels": (8, 16, 32, 64), "stem_width": 8}


class ResNetEncoder(ImageEncoder):
    """Pooled (N, C) features and the last stage's grid as (N, h*w, C) tokens."""

    mean, std = MEAN, STD

    def __init__(
        self,
        name: str,
        arch: str,
        pretrained: bool | str = False,
        image_size: int | None = 224,
        seed: int = 0,
        output_stride: int = 32,
    ):
        import timm
        from timm.models.resnet import BasicBlock, ResNet

        # Find the weights before building: a missing file fails at once.
        weights = _find_weights(arch, pretrained) if wants_weights(pretrained) else "random"
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            # output_stride 8 or 16 dilates the last stages instead of striding them: a finer
            # grid from the same weights (E.T.'s ResNet features are a 7x7 grid).
            if output_stride not in (8, 16, 32):
                raise ValueError(f"ResNet output_stride must be 8, 16 or 32, got {output_stride}")
            # Any: a timm model, whose num_features and forward_features are timm's convention
            model: Any
            if arch == "tiny":
                # timm annotates `block` as an instance; it takes the class, as timm's own calls do
                model = ResNet(
                    BasicBlock,  # type: ignore[arg-type]
                    num_classes=0,
                    output_stride=output_stride,
                    **TINY,
                )
            else:
                model = timm.create_model(
                    arch, pretrained=False, num_classes=0, output_stride=output_stride
                )
        if weights != "random":
            state = {k: v for k, v in load_state_file(weights).items() if not k.startswith("fc.")}
            model.load_state_dict(state, strict=True)
        super().__init__(
            name,
            {
                "family": "timm",
                "arch": arch,
                "tiny": TINY if arch == "tiny" else None,
                # only when it changes something, so existing fingerprints (and caches) hold
                **({"output_stride": output_stride} if output_stride != 32 else {}),
            },
            weights,
        )
        self.model = model
        self.embed_dim = self.grid_dim = model.num_features
        self.image_size = image_size
        self.freeze()

    @torch.no_grad()
    def encode(self, batch: torch.Tensor) -> Features:
        grid = self.model.forward_features(self.prepare(batch))  # (N, C, h, w)
        tokens = grid.flatten(2).transpose(1, 2)
        return Features(pooled=tokens.mean(dim=1), tokens=tokens)


def _find_weights(arch: str, pretrained: bool | str) -> str:
    if isinstance(pretrained, str) and looks_like_path(pretrained):
        return pretrained
    import timm

    tag = "" if pretrained is True else f".{pretrained}"
    try:
        cfg = timm.models.get_pretrained_cfg(arch + tag)
    except Exception:
        cfg = None
    repo = getattr(cfg, "hf_hub_id", None) if cfg is not None else None
    tried: list[str] = []
    if repo:
        found, tried = cached_hub_file(repo, ("model.safetensors", "pytorch_model.bin"))
        if found:
            return found
    raise WeightsNotFoundError(
        f"ResNet {arch}{tag} weights are not on this machine: looked for "
        f"{', '.join(tried) or f'a timm pretrained config {arch}{tag}'} in the Hugging Face cache "
        f"({hub_cache_dir()}). Download them where you have a network "
        f"(huggingface-cli download {repo or 'timm/' + arch}) or pass pretrained='/path/to/weights'"
    )


@hookimpl
def register_encoders(register: Register) -> None:
    register(
        "resnet",
        lambda pretrained=False, arch="resnet18", image_size=224, seed=0, output_stride=32: (
            ResNetEncoder("resnet", arch, pretrained, image_size, seed, output_stride)
        ),
        modality="image",
        description="timm ResNet (arch=resnet18, resnet50, ...; output_stride=8 for a finer "
        "grid): pooled and grid features",
    )
    register(
        "tiny-resnet",
        lambda pretrained=False, image_size=None, seed=0, output_stride=32: ResNetEncoder(
            "tiny-resnet", "tiny", pretrained, image_size, seed, output_stride
        ),
        modality="image",
        description="a 4-stage, 8-64 channel ResNet at the frames' own size, for tests",
    )
