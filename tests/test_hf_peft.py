"""AdversarialHFTrainer on LoRA-wrapped models (PEFT): a tiny Llama (LoRA on q and v) and a
tiny BERT classifier (task_type SEQ_CLS, its head saved with the adapter).

The site is the base model's input embeddings (frozen), only the adapter moves, by the method's
step computed by hand; a resumed run is the uninterrupted one, bit for bit; and the hook that
`enable_input_require_grads()` puts on the same embedding (PEFT's and transformers' companion of
gradient checkpointing) changes nothing, registered before the site or after it. The same
model under checkpointing itself: tests/test_hf_checkpointing.py ("llama-lora").
"""

import copy

import pytest
import torch
from peft import LoraConfig, get_peft_model
from test_hf_checkpointing import (
    QUIET,
    CausalSeven,
    by_hand,
    causal_loss,
    grads,
    lora_llama,
    sgd_args,
)
from test_integration_transformers import (
    BUILTINS,
    CONFIGS,
    ContainsSeven,
    Spy,
    make_args,
    tiny_bert,
)

import mat
from mat.integrations.transformers import STATE_FILE, AdversarialHFTrainer

pytestmark = QUIET


def is_adapter(name: str) -> bool:
    return ".lora_A." in name or ".lora_B." in name


def params(model) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def test_lora_leaves_only_the_adapter_trainable():
    model = lora_llama()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    # 2 layers x (q, v) x (A, B); the embeddings among the frozen
    assert len(trainable) == 8 and all(is_adapter(n) for n in trainable)
    assert not model.get_base_model().get_input_embeddings().weight.requires_grad


@pytest.mark.parametrize("method", BUILTINS)
def test_a_lora_model_trains_only_its_adapter_by_the_methods_step(method, tmp_path):
    """Two SGD steps through the Trainer equal two by hand: the method's AdversarialTrainer
    step on the base model's embeddings, the loss by hand, -lr * gradient on the adapter."""
    data = CausalSeven(16, seed=3)
    start = lora_llama()
    model = copy.deepcopy(start)
    trainer = AdversarialHFTrainer(
        model=model,
        args=sgd_args(tmp_path, max_steps=2),
        train_dataset=data,
        method=method,
        options=CONFIGS[method],
    )
    base = model.get_base_model()
    assert trainer.sites["input_embeddings"].module is base.get_input_embeddings()
    assert trainer.sites["input_embeddings"].module is base.model.embed_tokens
    spy = Spy(base.get_input_embeddings())  # after the site: it sees what the model saw
    trainer.train()

    # By hand: the same site (seed: args.seed), the batches in order, plain SGD on the adapter.
    hand = copy.deepcopy(start)
    pert = mat.create_perturbation(
        method, hand.get_base_model().get_input_embeddings(), seed=0, **CONFIGS[method]
    )
    for rows in (slice(0, 8), slice(8, 16)):
        by_hand(hand, method, data.batch(rows), causal_loss, pert=pert)
        with torch.no_grad():
            for p in hand.parameters():
                if p.grad is not None:
                    p -= 0.5 * p.grad
                    p.grad = None

    before, after, expected = params(start), params(model), params(hand)
    scale = max(float((expected[n] - before[n]).abs().max()) for n in before if is_adapter(n))
    for name in before:
        if not is_adapter(name):  # every frozen base parameter: bit-identical
            assert torch.equal(after[name], before[name]), name
            continue
        assert not torch.equal(after[name], before[name]), name  # A and B both moved
        torch.testing.assert_close(after[name], expected[name], rtol=0, atol=1e-5 * scale)
    assert max(float(diff.abs().max()) for _, diff in spy.seen) > 0  # it saw perturbed inputs
    assert trainer.last_stats.delta_norm["input_embeddings"] > 0


@pytest.mark.parametrize("method", BUILTINS)
def test_a_lora_classifier_trains_its_adapter_and_the_head_peft_saves_with_it(method, tmp_path):
    """task_type SEQ_CLS keeps the new head trainable as a copy PEFT saves with the adapter
    (modules_to_save): what moves is exactly the LoRA matrices and that copy; the original
    head and the rest of BERT, the embeddings the site perturbs among them, do not."""
    config = LoraConfig(r=4, lora_alpha=8, target_modules=["query", "value"], task_type="SEQ_CLS")
    start = get_peft_model(tiny_bert(dropout=0.0), config)
    model = copy.deepcopy(start)
    trainer = AdversarialHFTrainer(
        model=model,
        args=make_args(tmp_path, max_steps=2, per_device_train_batch_size=8),
        train_dataset=ContainsSeven(16, seed=1),
        method=method,
        options=CONFIGS[method],
    )
    embeddings = model.get_base_model().bert.embeddings.word_embeddings
    assert trainer.sites["input_embeddings"].module is embeddings
    trainer.train()

    before, after = params(start), params(model)
    moved = {n for n in before if not torch.equal(after[n], before[n])}
    saved_head = {n for n in before if ".classifier.modules_to_save." in n}
    assert len(saved_head) == 2  # its weight and bias
    assert moved == {n for n in before if is_adapter(n)} | saved_head
    assert trainer.last_stats.delta_norm["input_embeddings"] > 0


@pytest.mark.parametrize("method", BUILTINS)
def test_a_resumed_lora_run_is_the_uninterrupted_one_bit_for_bit(method, tmp_path):
    data = CausalSeven(32, seed=2)
    start = lora_llama(dropout=0.1)  # LoRA's dropout: the Trainer's RNG state must come back

    def trainer():
        args = make_args(
            tmp_path,
            max_steps=4,
            per_device_train_batch_size=8,
            save_strategy="steps",
            save_steps=2,
        )
        return AdversarialHFTrainer(
            model=copy.deepcopy(start),
            args=args,
            train_dataset=data,
            method=method,
            options=CONFIGS[method],
        )

    whole = trainer()
    whole.train()
    checkpoint = tmp_path / "checkpoint-2"
    # The checkpoint holds the adapter, not the base model, beside the sites' state.
    assert (checkpoint / "adapter_model.safetensors").is_file()
    assert not (checkpoint / "model.safetensors").exists()
    assert (checkpoint / STATE_FILE).is_file()
    resumed = trainer()  # a new trainer on a new copy: only the checkpoint carries over
    resumed.train(resume_from_checkpoint=str(checkpoint))

    final, again, first = params(whole.model), params(resumed.model), params(start)
    assert final.keys() == again.keys()
    for name in final:
        assert torch.equal(again[name], final[name]), name
        # and it trained: the adapter moved, the base did not
        assert torch.equal(final[name], first[name]) != is_adapter(name), name


def require_grads_hooks(model) -> int:
    return len(getattr(model.get_base_model(), "_require_grads_hooks", []))


@pytest.mark.parametrize("order", ["before", "after"])
@pytest.mark.parametrize("method", BUILTINS)
def test_enable_input_require_grads_on_the_same_embedding_changes_nothing(method, order):
    """Its hook makes the (frozen) embedding's output require grad; registered before the site
    (it runs first) or after it (it sees the perturbed output), the step's gradients and the
    site's draws are bit-identical to those without it."""
    batch = CausalSeven(8, seed=3).batch()
    start = lora_llama(dropout=0.1)
    plain = copy.deepcopy(start)
    stats, generator = by_hand(plain, method, batch, causal_loss)

    model = copy.deepcopy(start)
    embeddings = model.get_base_model().get_input_embeddings()
    if order == "before":
        model.enable_input_require_grads()
    pert = mat.create_perturbation(method, embeddings, seed=0, **CONFIGS[method])
    if order == "after":
        model.enable_input_require_grads()
    assert require_grads_hooks(model) == 1
    hooks = list(embeddings._forward_hooks.values())
    assert len(hooks) == 2 and (hooks[0] == pert._hook) == (order == "after")
    assert embeddings(batch["input_ids"]).requires_grad  # live: a frozen lookup's output does
    stats_hooked, generator_hooked = by_hand(model, method, batch, causal_loss, pert=pert)

    got, expected = grads(model), grads(plain)
    assert got.keys() == expected.keys() and len(expected) == 8
    for name, grad in expected.items():
        assert torch.equal(got[name], grad), name
    assert stats_hooked.losses == stats.losses
    assert torch.equal(generator_hooked, generator)
