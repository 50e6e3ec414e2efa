"""How the adversarial step meets each training stack: what is refused, in one line, and why,
and the per-call records of TRL's trainers, kept from one pass.

The table of the stacks tested and refused is in docs/guides/huggingface.md. Each refusal
names the trainer class (`who`), the stack and the reason, and comes before training: when the
trainer is made where its arguments say enough, else at the first step before any forward.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from typing import Any

from torch import nn

from mat.integrations.hf_sites import unwrap
from mat.perturbation import Perturbation
from mat.schedule import Ascent, Free, Schedule

ENGINES = {  # accelerate's DistributedType values that own backward, or are not tested yet
    "FSDP": "not tested with the adversarial step yet (the passes' backward calls on sharded "
    "parameters, the delta beside them)",
    "DEEPSPEED": "its engine runs backward, and the adversarial step calls backward once per "
    "pass itself",
    "MEGATRON_LM": "its engine runs backward, and the adversarial step calls backward once "
    "per pass itself",
}


def refuse_engine(who: str, stack: str) -> None:
    raise ValueError(f"{who}: {stack} is refused: {ENGINES[stack]}; use DDP (torchrun)")


def refuse_unsupported(who: str, trainer: Any) -> None:
    """The stacks a made `transformers.Trainer` is set up with that the step cannot run."""
    backend = getattr(trainer.accelerator, "distributed_type", None)
    backend = getattr(backend, "value", backend)  # DistributedType is a str enum
    if backend in ENGINES:
        refuse_engine(who, backend)
    if getattr(trainer, "is_fsdp_enabled", False):  # FSDP set up through accelerate's config
        refuse_engine(who, "FSDP")
    args = trainer.args
    if args.n_gpu > 1:
        raise ValueError(
            f"{who}: {args.n_gpu} GPUs in one process means DataParallel, whose replicas "
            f"would share one delta across threads; launch with torchrun (DDP), or make one "
            f"GPU visible"
        )
    if args.optim in ("lomo", "adalomo"):
        raise ValueError(
            f"{who}: optim={args.optim!r} fuses backward and the update; pick an optimizer "
            f"that steps after backward (e.g. adamw_torch)"
        )
    if getattr(args, "neftune_noise_alpha", None) is not None:
        raise ValueError(
            f"{who}: TrainingArguments.neftune_noise_alpha adds the Trainer's own NEFTune "
            f"hook on top; use method='neftune', options={{'alpha': ...}} "
            f"instead"
        )


def refuse_schedule(who: str, trainer_class: type, args: Any, schedule: Schedule) -> None:
    """What the trainer class and its arguments cannot run of this schedule: SMART's probes
    under reentrant checkpointing, a logit comparison through TRL's fused LM head."""
    if reentrant_checkpointing(args):  # refused now, before the Trainer turns it on
        refuse_probes_under_reentrant(who, schedule)
    owner = fused_head_owner(trainer_class)
    if schedule.needs_logits and owner is not None:
        raise ValueError(
            f"{who}: the {schedule.name!r} schedule compares perturbed with clean logits "
            f"(SMART, R3F, kl_weight > 0), and TRL's {owner}.compute_loss builds none with a "
            f"gradient (its fused LM head); use an ascent method or NEFTune, or override "
            f"compute_loss to return the model's own logits"
        )


def refuse_checkpointing_conflicts(
    who: str, model: nn.Module, sites: Mapping[str, Perturbation], schedule: Schedule
) -> None:
    """Refuse what activation checkpointing would break: SMART's probes under a reentrant
    checkpoint (torch refuses them mid-step), and a site inside a checkpointed layer whose
    hook would not add the same when backward reruns the layer (silently wrong)."""
    layers = checkpointed_layers(unwrap(model))
    if not layers:
        return
    if any(reentrant for _, reentrant in layers.values()):
        refuse_probes_under_reentrant(who, schedule)
    if isinstance(schedule, (Ascent, Free)):
        return  # one delta leaf per pass, armed through its backward: the rerun adds the same
    for site, pert in sites.items():
        for name, (layer, _) in layers.items():
            if pert.module is not layer and any(m is pert.module for m in layer.modules()):
                raise ValueError(
                    f"{who}: site {site!r} ({pert.method}) is inside the checkpointed layer "
                    f"{name} ({type(layer).__name__}), which backward reruns, and its hook "
                    f"would not add the same on the rerun (new noise, or the clean pass "
                    f"perturbed); attach it outside the checkpointed layers (the input "
                    f"embeddings, or the layer itself) or turn activation_checkpointing off"
                )


def refuse_probes_under_reentrant(who: str, schedule: Schedule) -> None:
    if getattr(schedule, "probes", 0):
        raise ValueError(
            f"{who}: {schedule.name} with reentrant activation checkpointing is refused: its "
            f"probes take delta-only gradients (torch.autograd.grad), which a reentrant "
            f"checkpoint cannot pass; set activation_checkpointing_kwargs="
            f"{{'use_reentrant': False}} (transformers' default)"
        )


def checkpointed_layers(model: nn.Module) -> dict[str, tuple[nn.Module, bool]]:
    """The layers transformers checkpoints in `model`, by name, each with whether it does so
    reentrantly (torch's checkpoint reads an unset `use_reentrant` as True).

    >>> checkpointed_layers(nn.Linear(2, 2))
    {}
    """
    try:
        from transformers.modeling_layers import GradientCheckpointingLayer
    except ImportError:  # older transformers checkpoint inside each model's own layer loop
        return {}
    layers: dict[str, tuple[nn.Module, bool]] = {}
    for name, module in model.named_modules():
        if isinstance(module, GradientCheckpointingLayer) and module.gradient_checkpointing:
            func = getattr(module, "_gradient_checkpointing_func", None)
            keywords = getattr(func, "keywords", {})
            layers[name] = (module, bool(keywords.get("use_reentrant", True)))
    return layers


def reentrant_checkpointing(args: Any) -> bool:
    """Whether the Trainer's arguments ask for reentrant activation checkpointing (transformers
    5 names it activation_checkpointing, gradient_checkpointing before)."""
    on = getattr(args, "activation_checkpointing", False) or getattr(
        args, "gradient_checkpointing", False
    )
    options = getattr(args, "activation_checkpointing_kwargs", None) or getattr(
        args, "gradient_checkpointing_kwargs", None
    )
    return bool(on) and bool((options or {}).get("use_reentrant", False))


def fused_head_owner(cls: type) -> str | None:
    """The TRL class whose `compute_loss` `cls` runs (it returns no logits with a gradient), or
    None when the loss is computed elsewhere.

    >>> from transformers import Trainer
    >>> fused_head_owner(Trainer) is None
    True
    """
    for base in cls.__mro__:
        if "compute_loss" in vars(base):
            return base.__name__ if base.__module__.split(".")[0] == "trl" else None
    return None


@contextlib.contextmanager
def first_pass_records(trainer: Any) -> Iterator[None]:
    """What `trainer.compute_loss` records per call, kept from the step's first pass alone.

    TRL's trainers append each call's entropy and token accuracy to `trainer._metrics` and add
    its tokens to `trainer._total_train_tokens`: a method's K passes would count a batch K
    times (and average perturbed passes into the logged metrics). The records are put back as
    they stood after the first pass, the one a plain step would have run. A trainer without
    such records is left alone."""
    metrics = getattr(trainer, "_metrics", None)
    if not isinstance(metrics, Mapping):
        yield
        return
    original = trainer.compute_loss
    first: dict[str, Any] = {}

    def recorded(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        if not first:
            first["metrics"] = _copy_records(metrics)
            first["tokens"] = getattr(trainer, "_total_train_tokens", None)
        return out

    trainer.compute_loss = recorded  # an instance attribute, for this step's passes only
    try:
        yield
    finally:
        del trainer.compute_loss
        if first:
            _restore_records(metrics, first["metrics"])
            if first["tokens"] is not None:
                trainer._total_train_tokens = first["tokens"]


def _copy_records(metrics: Mapping[str, Any]) -> dict[str, dict[str, list]]:
    return {mode: {k: list(v) for k, v in table.items()} for mode, table in metrics.items()}


def _restore_records(metrics: Any, saved: Mapping[str, Mapping[str, list]]) -> None:
    # In place: the trainer's tables are defaultdicts its compute_loss appends to.
    for mode, table in metrics.items():
        kept = saved.get(mode, {})
        for key in list(table):
            if key in kept:
                table[key][:] = kept[key]
            else:
                del table[key]
