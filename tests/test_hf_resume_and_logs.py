"""AdversarialHFTrainer through the real Trainer: exact resume, adv_loss on loss's scale under
gradient accumulation, a documented example that learns, and the errors a new user meets."""

import copy
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from test_integration_transformers import BUILTINS, CONFIGS, ContainsSeven, make_args, tiny_bert
from transformers import Trainer

from mat.integrations.transformers import STATE_FILE, AdversarialHFTrainer


def weights(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


@pytest.mark.parametrize("method", BUILTINS)
def test_a_resumed_run_is_the_uninterrupted_one_bit_for_bit(method, tmp_path):
    data = ContainsSeven(48, seed=2)
    start = tiny_bert()  # dropout on: the Trainer's own RNG state must come back too
    options = dict(max_steps=6, per_device_train_batch_size=8, save_strategy="steps", save_steps=3)

    def trainer(folder):
        args = make_args(tmp_path / folder, **options)
        return AdversarialHFTrainer(
            model=copy.deepcopy(start),
            args=args,
            train_dataset=data,
            method=method,
            options=CONFIGS[method],
        )

    whole = trainer("whole")
    whole.train()
    checkpoint = tmp_path / "whole" / "checkpoint-3"
    assert (checkpoint / STATE_FILE).is_file()
    resumed = trainer("whole")  # a new trainer, a new model: only the checkpoint carries over
    resumed.train(resume_from_checkpoint=str(checkpoint))
    assert torch.equal(weights(resumed.model), weights(whole.model)), method


def test_a_checkpoint_without_the_sites_state_is_resumed_with_a_warning(tmp_path):
    data = ContainsSeven(16, seed=2)
    args = make_args(
        tmp_path, max_steps=2, per_device_train_batch_size=8, save_strategy="steps", save_steps=1
    )
    AdversarialHFTrainer(model=tiny_bert(), args=args, train_dataset=data, method="smart").train()
    (tmp_path / "checkpoint-1" / STATE_FILE).unlink()
    again = AdversarialHFTrainer(model=tiny_bert(), args=args, train_dataset=data, method="smart")
    with pytest.warns(UserWarning, match="mat_state.pt is missing"):
        again.train(resume_from_checkpoint=str(tmp_path / "checkpoint-1"))


def summed_loss(outputs, labels, num_items_in_batch=None):
    """A loss normalised over the whole accumulation window, as causal LMs' is."""
    return F.cross_entropy(outputs.logits, labels, reduction="sum") / num_items_in_batch


@pytest.mark.parametrize("accumulate", [1, 2, 4])
@pytest.mark.parametrize("normalised", [False, True])
def test_adv_loss_is_on_the_scale_of_loss_in_every_accumulation_mode(
    accumulate, normalised, tmp_path
):
    data = ContainsSeven(64, seed=4)
    args = make_args(
        tmp_path,
        max_steps=4,
        per_device_train_batch_size=16 // accumulate,
        gradient_accumulation_steps=accumulate,
        logging_strategy="steps",
        logging_steps=2,
    )
    extra = {"compute_loss_func": summed_loss} if normalised else {}
    # A perturbation far below the signal: the adversarial loss is the clean loss, give or take.
    trainer = AdversarialHFTrainer(
        model=tiny_bert(dropout=0.0),
        args=args,
        train_dataset=data,
        method="moment",
        options={"budget": 1e-6, "radius": "relative"},
        **extra,
    )
    trainer.train()
    logged = [e for e in trainer.state.log_history if "loss" in e]
    assert len(logged) == 2
    for entry in logged:
        assert entry["adv_loss"] == pytest.approx(entry["loss"], rel=1e-3), entry


GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guides" / "huggingface.md"
EXAMPLE = 'method="freelb",\n    options={"budget": 0.05, "radius": "relative"},'


def test_the_guides_example_learns_as_the_plain_trainer_does(tmp_path):
    # The guide's configuration, on a model built from a config (embedding norms ~0.16).
    assert EXAMPLE in GUIDE.read_text()  # the example this test trains is the guide's
    train, test = ContainsSeven(512, seed=0), ContainsSeven(128, seed=1)

    def accuracy(cls, **extra):
        args = make_args(tmp_path / cls.__name__, max_steps=96, per_device_train_batch_size=16)
        model = tiny_bert(dropout=0.0)
        cls(model=model, args=args, train_dataset=train, **extra).train()
        batch = test.batch()
        with torch.no_grad():
            logits = model.eval()(
                input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]
            ).logits
        return float((logits.argmax(-1) == batch["labels"]).float().mean())

    plain = accuracy(Trainer)
    ours = accuracy(
        AdversarialHFTrainer,
        method="freelb",
        options={"budget": 0.05, "radius": "relative"},
    )
    assert plain > 0.9  # the task is learnable in these steps
    assert ours >= plain - 0.05, (ours, plain)


def test_a_perturbation_as_large_as_the_signal_is_warned_about(tmp_path):
    args = make_args(tmp_path, max_steps=1, per_device_train_batch_size=8)
    trainer = AdversarialHFTrainer(
        model=tiny_bert(),
        args=args,
        train_dataset=ContainsSeven(8),
        method="freelb",
        options={"adv_lr": 0.1},  # absolute: about the embeddings' own norm here
    )
    with pytest.warns(UserWarning, match=r"adds a perturbation of \d+\.\d+ r"):
        trainer.train()


def test_trainer_options_in_options_are_pointed_to_trainer_options(tmp_path):
    with pytest.raises(TypeError, match="steps in options are AdversarialTrainer's"):
        AdversarialHFTrainer(
            model=tiny_bert(),
            args=make_args(tmp_path),
            train_dataset=ContainsSeven(8),
            method="freelb",
            options={"steps": 2},
        )
