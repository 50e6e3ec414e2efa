"""Built-in plugin: CLIP text and image towers through open_clip."""

from __future__ import annotations

import copy
from typing import Any

import torch

from encoders.base import Encoder, Features, ImageEncoder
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

# A CLIP small enough for tests and the quick preset: builds in a few milliseconds.
TINY = {
    "embed_dim": 32,
    "vision_cfg": {"layers": 2, "width": 32, "head_width": 16, "patch_size": 8, "image_size": 32},
    "text_cfg": {"context_length": 32, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 2},
}
MEAN = (0.48145466, 0.4578275, 0.40821073)  # OpenAI CLIP's image statistics
STD = (0.26862954, 0.26130258, 0.27577711)


def _config(arch: str) -> dict[str, Any]:
    if arch == "tiny":
        return copy.deepcopy(TINY)
    import open_clip

    cfg = open_clip.get_model_config(arch)
    if cfg is None:
        raise KeyError(
            f"Unknown open_clip architecture {arch!r}; "
            f"available: {', '.join(open_clip.list_models())}"
        )
    return cfg


def build_clip(
    arch: str, pretrained: bool | str, seed: int
) -> tuple[torch.nn.Module, dict[str, Any], str]:
    """An open_clip CLIP (random, seeded, or with local weights), its config, and where its
    weights came from."""
    from open_clip.model import CLIP

    cfg = _config(arch)
    path = _find_weights(arch, pretrained) if wants_weights(pretrained) else None
    if "custom_text" in cfg or "hf_model_name" in cfg.get("text_cfg", {}):
        raise ValueError(
            f"open_clip architecture {arch!r} has a Hugging Face text tower; use a plain CLIP"
        )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CLIP(**cfg)
    if path is None:
        return model, cfg, "random"
    model.load_state_dict(load_state_file(path), strict=True)
    return model, cfg, str(path)


def _find_weights(arch: str, pretrained: bool | str) -> str:
    if isinstance(pretrained, str) and looks_like_path(pretrained):
        return pretrained
    import open_clip

    tags = open_clip.list_pretrained_tags_by_model(arch)
    if pretrained is True or pretrained not in tags:
        raise WeightsNotFoundError(
            f"CLIP {arch}: pretrained={pretrained!r} is neither a checkpoint path nor an open_clip "
            f"tag of {arch}; tags: {', '.join(tags) or 'none'}"
        )
    cfg = open_clip.get_pretrained_cfg(arch, pretrained)
    repo = (cfg.get("hf_hub") or "").strip("/")
    tried: list[str] = []
    if repo:
        found, tried = cached_hub_file(
            repo, ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
        )
        if found:
            return found
    raise WeightsNotFoundError(
        f"CLIP {arch} weights {pretrained!r} are not on this machine: looked for "
        f"{', '.join(tried) or cfg.get('url', '?')} in the Hugging Face cache ({hub_cache_dir()}). "
        f"Download them where you have a network (huggingface-cli download {repo}) or pass "
        f"pretrained='/path/to/checkpoint.safetensors'"
    )


class ClipText(Encoder):
    modality = "text"
    model: Any  # an open_clip CLIP (untyped): the text tower's attributes are read below

    def __init__(self, name: str, arch: str, pretrained: bool | str = False, seed: int = 0):
        model, cfg, weights = build_clip(arch, pretrained, seed)
        super().__init__(name, {"family": "open_clip", "arch": arch, **cfg}, weights)
        self.model = model
        self.model.visual = None  # the text encoder carries no image tower
        self.embed_dim = cfg["embed_dim"]
        self.context_length = model.context_length
        import open_clip

        if arch == "tiny":
            self.tokenizer = open_clip.tokenizer.SimpleTokenizer(context_length=self.context_length)
        else:
            self.tokenizer = open_clip.get_tokenizer(arch)
        self.freeze()

    def preprocessing(self) -> dict[str, Any]:
        return {"tokenizer": type(self.tokenizer).__name__, "context_length": self.context_length}

    @torch.no_grad()
    def encode(self, batch: list[str]) -> Features:
        from open_clip.transformer import text_global_pool

        m = self.model
        ids = self.tokenizer(list(batch)).to(m.token_embedding.weight.device)
        x = m.token_embedding(ids) + m.positional_embedding
        x = m.ln_final(m.transformer(x, attn_mask=m.attn_mask))
        pooled = text_global_pool(x, ids, m.text_pool_type, eos_token_id=m.text_eos_id)
        proj = m.text_projection
        project = proj if isinstance(proj, torch.nn.Module) else (lambda t: t @ proj)
        mask = ids != 0
        length = int(mask.sum(dim=1).max())
        return Features(
            pooled=project(pooled), tokens=project(x[:, :length]), mask=mask[:, :length]
        )


class ClipImage(ImageEncoder):
    mean, std = MEAN, STD
    visual: Any  # open_clip's image tower (untyped)

    def __init__(self, name: str, arch: str, pretrained: bool | str = False, seed: int = 0):
        model, cfg, weights = build_clip(arch, pretrained, seed)
        super().__init__(name, {"family": "open_clip", "arch": arch, **cfg}, weights)
        self.visual = model.visual
        if hasattr(self.visual, "output_tokens"):
            self.visual.output_tokens = True  # patch tokens as well as the pooled vector
        self.embed_dim = cfg["embed_dim"]
        self.grid_dim = (
            cfg["vision_cfg"].get("width") if hasattr(self.visual, "output_tokens") else None
        )
        size = cfg["vision_cfg"].get("image_size", 224)
        self.image_size = size if isinstance(size, int) else size[0]
        self.freeze()

    @torch.no_grad()
    def encode(self, batch: torch.Tensor) -> Features:
        out = self.visual(self.prepare(batch))
        if isinstance(out, tuple):
            return Features(pooled=out[0], tokens=out[1])
        return Features(pooled=out)


@hookimpl
def register_encoders(register: Register) -> None:
    register(
        "clip-text",
        lambda pretrained=False, arch="ViT-B-32", seed=0: ClipText(
            "clip-text", arch, pretrained, seed
        ),
        modality="text",
        description="open_clip text tower (arch=ViT-B-32, ViT-L-14, ...): token + pooled features",
    )
    register(
        "clip-image",
        lambda pretrained=False, arch="ViT-B-32", seed=0: ClipImage(
            "clip-image", arch, pretrained, seed
        ),
        modality="image",
        description="open_clip image tower (arch=ViT-B-32, ViT-L-14, ...): pooled + patch features",
    )
    register(
        "tiny-clip-text",
        lambda pretrained=False, seed=0: ClipText("tiny-clip-text", "tiny", pretrained, seed),
        modality="text",
        description="a 2-layer, 32-wide CLIP text tower for tests and the quick preset",
    )
    register(
        "tiny-clip-image",
        lambda pretrained=False, seed=0: ClipImage("tiny-clip-image", "tiny", pretrained, seed),
        modality="image",
        description="a 2-layer, 32-wide CLIP ViT (32x32 input, 8x8 patches) for tests",
    )
