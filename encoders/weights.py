"""Finding weights on local disk only: a path, or a file already in the Hugging Face cache."""

from __future__ import annotations

import os
from pathlib import Path

import torch


class WeightsNotFoundError(FileNotFoundError):
    """Pretrained weights were asked for and are not on this machine."""


def wants_weights(pretrained: bool | str | None) -> bool:
    """True when pretrained names weights to load (a path, a tag, or True for the default)."""
    return pretrained is not False and pretrained is not None


def looks_like_path(value: str) -> bool:
    return (
        os.sep in value
        or value.startswith(".")
        or Path(value).suffix in {".pt", ".pth", ".bin", ".safetensors", ".ckpt"}
    )


def load_state_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """A state dict from a .safetensors or torch file (weights only, never pickled code)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsNotFoundError(f"weights file {str(path)!r} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    return state


def cached_hub_file(repo_id: str, filenames: tuple[str, ...]) -> tuple[str | None, list[str]]:
    """The first of `filenames` in the local Hugging Face cache for repo_id, and what was tried."""
    from huggingface_hub import try_to_load_from_cache

    tried = []
    for filename in filenames:
        found = try_to_load_from_cache(repo_id, filename)
        tried.append(f"{repo_id}/{filename}")
        if isinstance(found, str):
            return found, tried
    return None, tried


def hub_cache_dir() -> str:
    from huggingface_hub.constants import HF_HUB_CACHE

    return HF_HUB_CACHE
