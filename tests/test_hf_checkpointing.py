"""Every built-in method under activation (gradient) checkpointing, on a tiny BERT, a tiny Llama
and a LoRA-wrapped Llama: a step's parameter gradients with it on equal those with it off.

The input embeddings run outside the checkpointed layers (HF checkpoints each layer's forward),
so the recomputation in backward never reruns the site's hook: no draw is made twice. What does
not work is pinned where it is found: SMART's delta-only probe gradients (`torch.autograd.grad`)
under reentrant checkpointing, and a site *inside* a checkpointed layer for the methods whose
hook is not the same on the rerun (NEFTune and R3F draw new noise, SMART's clean pass reruns
armed).
"""

import copy

import pytest
import torch
import torch.nn.functional as F
from peft import LoraConfig, get_peft_model
from test_integration_transformers import (
    BUILTINS,
    CONFIGS,
    ContainsSeven,
    make_args,
    tiny_bert,
    tiny_llama,
)
from test_integration_transformers import sgd_args as plain_sgd_args
from torch.utils.data import Dataset

import mat
from mat.integrations.transformers import AdversarialHFTrainer

# NEFTune's test alpha (0.5 over 8 positions of 32 features) adds about r, which the trainer
# rightly warns about; these tests compare gradients and need no learning.
QUIET = pytest.mark.filterwarnings("ignore:AdversarialHFTrainer. site .* adds a perturbation")
pytestmark = QUIET

IGNORE = -100  # the label HF's losses skip: padded positions
REENTRANT = {"reentrant": True, "non-reentrant": False}  # checkpoint(use_reentrant=...)
# A delta-only gradient (SMART's probes) cannot pass a reentrant checkpoint: torch refuses it.
PROBES_NEED_NON_REENTRANT = {"smart"}


class CausalSeven(Dataset):
    """ContainsSeven's sequences as language modelling: the labels are the ids, IGNORE at pad."""

    def __init__(self, n: int, seed: int = 0):
        self.rows = ContainsSeven(n, seed=seed)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        row = self.rows[i]
        labels = row["input_ids"].masked_fill(row["attention_mask"] == 0, IGNORE)
        return {**row, "labels": labels}

    def batch(self, rows: slice = slice(None)) -> dict:
        items = [self[i] for i in range(len(self))[rows]]
        return {k: torch.stack([item[k] for item in items]) for k in items[0]}


def lora_llama(seed: int = 0, dropout: float = 0.0):
    """tiny_llama with LoRA on its attention's q and v projections, the rest frozen."""
    config = LoraConfig(
        r=4,
        lora_alpha=8,
        target_modules=["q_proj", "v_proj"],
        lora_dropout=dropout,
        task_type="CAUSAL_LM",
    )
    model = tiny_llama(seed)
    torch.manual_seed(seed + 1)  # LoRA's A matrices are drawn from the global RNG
    return get_peft_model(model, config)


def causal_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Next-token cross-entropy by hand: position i predicts label i + 1, pads skipped."""
    return F.cross_entropy(
        logits[:, :-1].reshape(-1, logits.shape[-1]),
        labels[:, 1:].reshape(-1),
        ignore_index=IGNORE,
    )


def classifier_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    return F.cross_entropy(logits, labels)


# name -> (the model, with dropout where it has any; its dataset; its loss by hand)
MODELS = {
    "bert": (lambda: tiny_bert(dropout=0.1), ContainsSeven, classifier_loss),
    "llama": (tiny_llama, CausalSeven, causal_loss),
    "llama-lora": (lambda: lora_llama(dropout=0.1), CausalSeven, causal_loss),
}


def by_hand(model, method, batch, loss_of, *, site=None, pert=None, seed=0):
    """One AdversarialTrainer step on `batch`, the loss computed by hand from the logits (the
    site on the input embeddings, or on `site(model)`, unless `pert` is given); the step's
    stats and the site's generator state after it."""
    model.train()
    if pert is None:
        module = model.get_input_embeddings() if site is None else site(model)
        pert = mat.create_perturbation(method, module, seed=seed, **CONFIGS[method])
    trainer = mat.AdversarialTrainer({"s": pert}, model=model)

    def closure():
        inputs = {"input_ids": batch["input_ids"], "attention_mask": batch["attention_mask"]}
        logits = model(**inputs).logits
        loss = loss_of(logits, batch["labels"])
        return (loss, logits) if trainer.needs_logits else loss

    torch.manual_seed(1)  # dropout's draws: the same in both runs (checkpoint replays them)
    stats = trainer.step(closure, masks={"s": batch["attention_mask"]})
    return stats, pert.generator.get_state()


def grads(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def checkpointed(model: torch.nn.Module, reentrant: bool) -> torch.nn.Module:
    model.activation_checkpointing_enable(
        activation_checkpointing_kwargs={"use_reentrant": reentrant}
    )
    assert model.is_activation_checkpointing
    return model


def assert_same_grads(got: dict, expected: dict) -> None:
    assert got.keys() == expected.keys() and expected
    for name, grad in expected.items():
        # float tolerance, though on the CPU the rerun is the same arithmetic: bit-identical
        torch.testing.assert_close(got[name], grad, rtol=1e-5, atol=1e-8, msg=name)


def sgd_args(path, **extra):
    # Plain SGD, no clipping, batches in order: the update is -lr * the step's gradient.
    options = dict(per_device_train_batch_size=8, train_sampling_strategy="sequential")
    return plain_sgd_args(path, **{**options, **extra})


def without_dropout(model: torch.nn.Module) -> torch.nn.Module:
    # The Trainer seeds and draws dropout on its own schedule, which a route by hand can't follow.
    for module in model.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    return model


@pytest.mark.parametrize("reentrant", REENTRANT.values(), ids=REENTRANT.keys())
@pytest.mark.parametrize("model_name", MODELS)
@pytest.mark.parametrize("method", BUILTINS)
def test_checkpointing_leaves_each_methods_gradients_as_they_were(method, model_name, reentrant):
    make, dataset, loss_of = MODELS[model_name]
    batch = dataset(8, seed=3).batch()
    start = make()  # dropout on: checkpoint must replay its masks, not draw new ones

    plain = copy.deepcopy(start)
    stats, generator = by_hand(plain, method, batch, loss_of)
    model = checkpointed(copy.deepcopy(start), reentrant)
    if reentrant and method in PROBES_NEED_NON_REENTRANT:
        with pytest.raises(RuntimeError, match="use_reentrant=False"):
            by_hand(model, method, batch, loss_of)
        return
    stats_gc, generator_gc = by_hand(model, method, batch, loss_of)

    assert_same_grads(grads(model), grads(plain))
    assert stats_gc.losses == pytest.approx(stats.losses, rel=1e-6)
    assert stats.delta_norm["s"] > 0
    assert stats_gc.delta_norm["s"] == pytest.approx(stats.delta_norm["s"], rel=1e-6)
    # The site drew from its generator as often as without checkpointing: nothing was redrawn.
    assert torch.equal(generator_gc, generator)


@pytest.mark.parametrize("model_name", MODELS)
@pytest.mark.parametrize("method", BUILTINS)
def test_the_trainers_checkpointed_step_is_the_step_by_hand(method, model_name, tmp_path):
    """Through AdversarialHFTrainer with `activation_checkpointing=True`, in both reentrant
    modes: the SGD update is -lr times the gradient of the method's step by hand without
    checkpointing, and a frozen parameter (LoRA's base) does not move."""
    make, dataset, loss_of = MODELS[model_name]
    data = dataset(8, seed=3)
    start = without_dropout(make())

    reference = copy.deepcopy(start)
    by_hand(reference, method, data.batch(), loss_of)
    expected = {n: -0.5 * g for n, g in grads(reference).items()}
    scale = max(float(u.abs().max()) for u in expected.values())

    for mode, reentrant in REENTRANT.items():
        model = copy.deepcopy(start)
        args = sgd_args(
            tmp_path / mode,
            activation_checkpointing=True,
            activation_checkpointing_kwargs={"use_reentrant": reentrant},
        )
        options = dict(
            model=model,
            args=args,
            train_dataset=data,
            method=method,
            options=CONFIGS[method],
        )
        if reentrant and method in PROBES_NEED_NON_REENTRANT:
            # refused in one line when the trainer is made, before the Trainer turns it on
            with pytest.raises(ValueError, match="use_reentrant") as err:
                AdversarialHFTrainer(**options)
            assert "\n" not in str(err.value)
            continue
        trainer = AdversarialHFTrainer(**options)
        trainer.model_accepts_loss_kwargs = False  # BERT's head ignores the count: divide here
        trainer.train()
        assert model.is_activation_checkpointing  # the Trainer turned it on
        after = dict(model.named_parameters())
        for name, p in start.named_parameters():
            moved = after[name].detach() - p.detach()
            if name not in expected:  # frozen
                assert torch.equal(after[name], p), f"{mode}: {name}"
                continue
            torch.testing.assert_close(
                moved, expected[name], rtol=0, atol=1e-5 * scale, msg=f"{mode}: {name}"
            )


@pytest.mark.parametrize("route", ["arguments", "model"])
def test_smart_with_reentrant_checkpointing_is_refused_before_a_forward(route, tmp_path):
    """Asked for in the Trainer's arguments: refused when the trainer is made; turned on on
    the model itself: refused at the first step, before its first forward."""
    reentrant = {"use_reentrant": True}
    model = tiny_llama()
    if route == "arguments":
        extra = dict(activation_checkpointing=True, activation_checkpointing_kwargs=reentrant)
    else:
        extra = {}
        model.activation_checkpointing_enable(reentrant)
    args = make_args(tmp_path, max_steps=1, **extra)
    forwards = []
    model.register_forward_hook(lambda *_: forwards.append(1))
    with pytest.raises(ValueError, match=r"smart with reentrant.*use_reentrant") as err:
        AdversarialHFTrainer(
            model=model, args=args, train_dataset=CausalSeven(8), method="smart"
        ).train()
    assert not forwards and "\n" not in str(err.value)


def inner_module(model: torch.nn.Module) -> torch.nn.Module:
    """A module inside the first checkpointed layer: its feed-forward's up projection, whose
    output the layer saves for backward, so the rerun reaches it (torch stops rerunning once
    every saved tensor is back: a site at a layer's very end may never be rerun)."""
    return model.model.layers[0].mlp.up_proj


# Whose hook gives the same output when the layer is rerun in backward: the ascent methods (the
# pass's delta is one leaf, reused); not NEFTune and R3F (a new draw on every forward) nor
# SMART (its clean forward is rerun armed, after the probes).
REPLAY_SAFE = sorted(m for m in BUILTINS if m not in {"neftune", "r3f", "smart"})


@pytest.mark.parametrize("reentrant", REENTRANT.values(), ids=REENTRANT.keys())
@pytest.mark.parametrize("method", REPLAY_SAFE)
def test_an_ascent_site_inside_a_checkpointed_layer_gets_the_same_gradients(method, reentrant):
    batch = CausalSeven(8, seed=3).batch()
    start = tiny_llama()
    plain = copy.deepcopy(start)
    by_hand(plain, method, batch, causal_loss, site=inner_module)
    model = checkpointed(copy.deepcopy(start), reentrant)
    by_hand(model, method, batch, causal_loss, site=inner_module)
    assert_same_grads(grads(model), grads(plain))


@pytest.mark.parametrize("method", ["neftune", "r3f", "smart"])
def test_a_site_the_rerun_would_change_is_refused_inside_a_checkpointed_layer(method, tmp_path):
    model = tiny_llama()
    pert = mat.create_perturbation(method, inner_module(model), **CONFIGS[method])
    with pytest.raises(ValueError, match=r"inside the checkpointed layer model\.layers\.0"):
        AdversarialHFTrainer(
            model=model,
            args=make_args(tmp_path, max_steps=1, activation_checkpointing=True),
            train_dataset=CausalSeven(8),
            perturbation=pert,
        ).train()
