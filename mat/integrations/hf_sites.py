"""Where a method goes on a Hugging Face model: its input embeddings, through any wrapper.

`attach(model, method, **options)` puts a registered method on `get_input_embeddings()` of the
model inside DDP, DataParallel, FSDP, DeepSpeed, `torch.compile` and PEFT wrappers, as
transformers' own NEFTune does; the trainer in `mat.integrations.transformers` uses it.
"""

from __future__ import annotations

from typing import Any, cast

from torch import nn

from mat.methods import create_perturbation, get_method
from mat.perturbation import Perturbation

DEFAULT_SITE = "input_embeddings"  # the site name `attach` and the trainer use by default
# What a method named without options gets: 5% of each sample's clean embedding
# norm, whatever the model's scale (a from-config BERT's embeddings have a norm near 0.16, and
# the anchors' absolute sizes would swamp them).
DEFAULT_CONFIG = {"budget": 0.05, "radius": "relative"}


def unwrap(model: nn.Module) -> nn.Module:
    """The model inside its training wrappers, however nested: DDP, DataParallel, FSDP and
    DeepSpeed (`.module`), `torch.compile` (`._orig_mod`) and PEFT (`get_base_model()`).

    >>> inner = nn.Linear(2, 2)
    >>> unwrap(nn.DataParallel(nn.DataParallel(inner))) is inner
    True
    """
    seen = [model]
    while True:
        if isinstance(compiled := getattr(model, "_orig_mod", None), nn.Module):
            model = compiled
        elif callable(get_base := getattr(model, "get_base_model", None)):  # a PEFT model
            model = get_base()
        elif _is_wrapper(model):
            model = cast(nn.Module, model.module)  # _is_wrapper checked that it is one
        else:
            return model
        if any(model is m for m in seen):  # a wrapper that returns itself: nothing more inside
            return model
        seen.append(model)


def _is_wrapper(model: nn.Module) -> bool:
    # A model may hold a submodule called `module`: only a class without input embeddings of
    # its own (DDP, DataParallel, FSDP, a DeepSpeed engine) counts as a wrapper.
    inner = getattr(model, "module", None)
    return isinstance(inner, nn.Module) and not hasattr(type(model), "get_input_embeddings")


def input_embeddings(model: nn.Module) -> nn.Module:
    """`get_input_embeddings()` of the model inside `model`'s wrappers; an error naming the
    model's type when it has none.

    >>> input_embeddings(nn.Linear(2, 2))
    Traceback (most recent call last):
    ...
    TypeError: Linear has no get_input_embeddings(); ...
    """
    inner = unwrap(model)
    what = type(inner).__name__
    if inner is not model:
        what += f" (inside {type(model).__name__})"
    hint = (
        "attach works on a transformers PreTrainedModel (or a wrapper of one); to perturb "
        "another module use mat.create_perturbation(method, module)"
    )
    get = getattr(inner, "get_input_embeddings", None)
    if not callable(get):
        raise TypeError(f"{what} has no get_input_embeddings(); {hint}")
    try:
        embeddings = get()
    except NotImplementedError as err:
        raise TypeError(f"{what} has no input embeddings ({err}); {hint}") from err
    if not isinstance(embeddings, nn.Module):
        raise TypeError(
            f"{what}.get_input_embeddings() returned {type(embeddings).__name__}, not a module; "
            f"{hint}"
        )
    return embeddings


def attach(
    model: nn.Module,
    method: str = "moment",
    *,
    seed: int = 0,
    site: str = DEFAULT_SITE,
    **options: Any,
) -> Perturbation:
    """A `method` perturbation (any registered name) on `model`'s input embeddings with its
    `options`. Wrappers (DDP, accelerate, torch.compile, PEFT) are looked through; the model
    is untouched but for the hook (`.remove()` takes it off).

    >>> from transformers import BertConfig, BertModel
    >>> tiny = BertConfig(vocab_size=20, hidden_size=8, num_hidden_layers=1,
    ...                   num_attention_heads=1, intermediate_size=8)
    >>> model = BertModel(tiny)
    >>> pert = attach(model, "pgd", eps=0.1)
    >>> pert.module is model.embeddings.word_embeddings, pert.name, pert.config.eps
    (True, 'input_embeddings', 0.1)
    >>> pert.remove()
    """
    return create_perturbation(method, input_embeddings(model), seed=seed, site=site, **options)


def default_config(method: str) -> dict[str, Any]:
    """`DEFAULT_CONFIG` for a method that takes a budget; {} (its own defaults) for one that
    does not (a plugin's may not). An unknown name is left for `attach` to report."""
    # Any: None for an unknown name, or a factory without budget_options (AttributeError)
    factory: Any = getattr(_method_or_none(method), "factory", None)
    try:
        factory.budget_options(DEFAULT_CONFIG["budget"], {})
    except (AttributeError, TypeError, ValueError):
        return {}
    return dict(DEFAULT_CONFIG)


def _method_or_none(method: str) -> Any:
    try:
        return get_method(method)
    except KeyError:
        return None
