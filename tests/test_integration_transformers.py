"""mat.integrations.transformers through the real transformers.Trainer: a tiny BERT on the CPU.

The task: label 1 when token 7 is in the (padded) sequence. Expected numbers come from an
independent route: the embedding lookup by hand, AdversarialTrainer and a plain SGD step by hand,
the plain Trainer, torch's own label-smoothed cross-entropy.
"""

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset
from transformers import (
    BertConfig,
    BertForSequenceClassification,
    LlamaConfig,
    LlamaForCausalLM,
    PretrainedConfig,
    PreTrainedModel,
    Trainer,
    TrainingArguments,
)

import mat
from mat.integrations.transformers import (
    AdversarialHFTrainer,
    attach,
    input_embeddings,
)
from mat.methods import UnknownPerturbation

PAD = 0
# A test config per built-in: perturbations small next to BERT's embeddings (entries ~0.02),
# so the tiny model still fits the task under them.
CONFIGS = {
    "moment": {"eps": 0.1},
    "freelb": {"adv_lr": 0.03, "init_mag": 0.05},
    "pgd": {"eps": 0.1, "step_size": 0.05},
    "fgm": {"eps": 0.1},
    "smart": {"eps": 0.02},
    "r3f": {},
    "neftune": {"alpha": 0.5},
    "random": {"eps": 0.1},
}
BUILTINS = sorted(n for n in mat.list_perturbations() if mat.get_method(n).source == "mat")


class ContainsSeven(Dataset):
    """n sequences of length 8 (5 to 8 real tokens from 8..99, then PAD), label = 7 is in it."""

    def __init__(self, n: int, seed: int = 0, length: int = 8):
        g = torch.Generator().manual_seed(seed)
        self.ids = torch.randint(8, 100, (n, length), generator=g)
        real = torch.randint(5, length + 1, (n,), generator=g)
        self.mask = (torch.arange(length) < real[:, None]).long()
        self.labels = (torch.rand(n, generator=g) < 0.5).long()
        where = (torch.rand(n, generator=g) * real).long()  # a real position
        rows = self.labels == 1
        self.ids[rows, where[rows]] = 7
        self.ids[self.mask == 0] = PAD

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict:
        return {"input_ids": self.ids[i], "attention_mask": self.mask[i], "labels": self.labels[i]}

    def batch(self) -> dict:
        return {"input_ids": self.ids, "attention_mask": self.mask, "labels": self.labels}


def tiny_bert(dropout: float = 0.1, seed: int = 0) -> BertForSequenceClassification:
    torch.manual_seed(seed)
    config = BertConfig(
        vocab_size=100,
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        max_position_embeddings=16,
        hidden_dropout_prob=dropout,
        attention_probs_dropout_prob=dropout,
    )
    return BertForSequenceClassification(config)


def tiny_llama(seed: int = 0, **overrides) -> LlamaForCausalLM:
    """A two-layer causal LM from a config (hidden 32, vocab 100): `overrides` are the
    config's (TRL's tests give the pad and end tokens)."""
    torch.manual_seed(seed)
    options = dict(
        vocab_size=100,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=32,
    )
    return LlamaForCausalLM(LlamaConfig(**{**options, **overrides}))


def make_args(path, **overrides) -> TrainingArguments:
    options = dict(
        output_dir=str(path),
        report_to=[],
        use_cpu=True,
        save_strategy="no",
        logging_strategy="no",
        disable_tqdm=True,
        seed=0,
        per_device_train_batch_size=16,
        per_device_eval_batch_size=64,
        learning_rate=3e-3,
        max_steps=4,
    )
    options.update(overrides)
    return TrainingArguments(**options)


def flat(model: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()])


class Spy:
    """What the model saw: each training forward's embedding output, and the clean lookup
    (registered after the site, so its hook runs after the site's and sees the sum)."""

    def __init__(self, embedding: nn.Embedding):
        self.seen: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.handle = embedding.register_forward_hook(self.hook)

    def hook(self, module, args, output):
        if module.training:
            ids = args[0]
            clean = F.embedding(ids, module.weight)  # the lookup alone, by hand
            self.seen.append((ids, (output - clean).detach()))


def test_every_builtin_has_a_test_config():
    assert set(BUILTINS) == set(CONFIGS)
    assert {"moment", "freelb", "pgd", "fgm", "smart", "r3f", "neftune", "random"} <= set(BUILTINS)


@pytest.mark.parametrize("method", BUILTINS)
def test_each_method_trains_and_perturbs_what_the_model_sees(method, tmp_path):
    data = ContainsSeven(32, seed=1)
    model = tiny_bert()
    steps = 12
    args = make_args(tmp_path, max_steps=steps, logging_strategy="steps", logging_steps=steps)
    trainer = AdversarialHFTrainer(
        model=model,
        args=args,
        train_dataset=data,
        eval_dataset=data,
        method=method,
        options=CONFIGS[method],
    )
    spy = Spy(model.get_input_embeddings())
    before = trainer.evaluate()["eval_loss"]
    out = trainer.train()
    after = trainer.evaluate()["eval_loss"]

    assert math.isfinite(out.training_loss)
    assert after < before  # it fits the training data under the perturbation
    stats = trainer.last_stats
    # Every pass of the method's schedule ran the embeddings once, in every step.
    assert len(spy.seen) == steps * stats.passes
    moved = [float(diff[ids != PAD].abs().max()) for ids, diff in spy.seen]
    assert max(moved) > 0  # the model saw perturbed embeddings
    for ids, diff in spy.seen:  # and never at padding: the attention mask is the site's mask
        assert torch.equal(diff[ids == PAD], torch.zeros_like(diff[ids == PAD]))
    assert stats.delta_norm["input_embeddings"] > 0
    # The training log carries the adversarial numbers beside the Trainer's loss.
    logged = [e for e in trainer.state.log_history if "loss" in e]
    assert len(logged) == 1
    assert math.isfinite(logged[0]["adv_loss"]) and logged[0]["delta_norm/input_embeddings"] > 0
    assert logged[0]["delta_norm_relative/input_embeddings"] > 0


def sgd_args(path, **overrides) -> TrainingArguments:
    # Plain SGD without clipping: the update is -lr * the accumulated gradient, nothing else.
    options = dict(
        max_steps=1,
        optim="sgd",
        learning_rate=0.5,
        lr_scheduler_type="constant",
        weight_decay=0.0,
        max_grad_norm=0.0,
    )
    return make_args(path, **{**options, **overrides})


def _sgd_args(path, batch: int, accumulate: int) -> TrainingArguments:
    return sgd_args(path, per_device_train_batch_size=batch, gradient_accumulation_steps=accumulate)


def test_gradient_accumulation_of_two_batches_of_b_equals_one_batch_of_2b(tmp_path):
    data = ContainsSeven(8, seed=3)
    start = tiny_bert(dropout=0.0)  # no dropout: the step is a function of the batch alone

    def update(batch: int, accumulate: int) -> torch.Tensor:
        model = copy.deepcopy(start)
        trainer = AdversarialHFTrainer(
            model=model,
            args=_sgd_args(tmp_path / f"{batch}x{accumulate}", batch, accumulate),
            train_dataset=data,
            method="moment",
            options={"eps": 0.1},
        )
        # BERT's classification head takes **kwargs but ignores num_items_in_batch, so the
        # Trainer would not divide its loss by the window (transformers issue 47688); this
        # makes the Trainer, and so us, divide.
        trainer.model_accepts_loss_kwargs = False
        trainer.train()
        return flat(model) - flat(start)

    # By hand: MAT's three passes on all 8 samples at once (per-sample deltas, a mean loss),
    # then a plain SGD step.
    model = copy.deepcopy(start).train()
    pert = mat.create_perturbation("moment", model.get_input_embeddings(), eps=0.1)
    batch = data.batch()

    def closure():
        logits = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits
        return F.cross_entropy(logits, batch["labels"])

    mat.AdversarialTrainer({"e": pert}).step(closure, masks={"e": batch["attention_mask"]})
    expected = torch.cat([-0.5 * p.grad.flatten() for p in model.parameters()])

    scale = float(expected.abs().max())
    assert scale > 0
    torch.testing.assert_close(update(8, 1), expected, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(update(4, 2), expected, rtol=0, atol=1e-5 * scale)


def test_gradient_accumulation_divides_as_the_trainers_own_step(tmp_path):
    """With the Trainer's defaults for this head, whatever the installed Trainer does to a
    window's loss (divide, or not: issue 47688) the adversarial step does too."""
    data = ContainsSeven(8, seed=3)
    start = tiny_bert(dropout=0.0)

    def update(cls, accumulate: int, **extra) -> torch.Tensor:
        model = copy.deepcopy(start)
        args = _sgd_args(tmp_path / f"{cls.__name__}{accumulate}", 8 // accumulate, accumulate)
        cls(model=model, args=args, train_dataset=data, **extra).train()
        return torch.linalg.vector_norm(flat(model) - flat(start))

    plain = float(update(Trainer, 2) / update(Trainer, 1))
    ours = update(AdversarialHFTrainer, 2, method="fgm") / update(
        AdversarialHFTrainer, 1, method="fgm"
    )
    assert round(plain, 2) in (1.0, 2.0)  # the window's loss divided by 2, or not
    assert float(ours) == pytest.approx(plain, rel=1e-3)


def test_the_trainers_compute_loss_is_honoured_label_smoothing(tmp_path):
    data = ContainsSeven(8, seed=5)
    model = tiny_bert(dropout=0.0)
    with torch.no_grad():  # confident logits, where smoothing changes the loss markedly
        model.classifier.weight.mul_(100.0)
    start = copy.deepcopy(model).train()
    args = make_args(
        tmp_path, per_device_train_batch_size=8, max_steps=1, label_smoothing_factor=0.2
    )
    # FGM runs two passes: the second would find no labels had the first popped them.
    trainer = AdversarialHFTrainer(
        model=model, args=args, train_dataset=data, method="fgm", options={}
    )
    trainer.train()
    batch = data.batch()
    with torch.no_grad():
        logits = start(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits
    smoothed = F.cross_entropy(logits, batch["labels"], label_smoothing=0.2)
    plain = F.cross_entropy(logits, batch["labels"])
    assert trainer.last_stats.clean_loss == pytest.approx(float(smoothed), rel=1e-5)
    assert abs(float(smoothed) - float(plain)) > 1e-2  # a thousand times the tolerance above
    assert trainer.last_stats.passes == 2


def test_attach_looks_through_wrappers():
    model = tiny_bert(dropout=0.0)
    embeddings = model.get_input_embeddings()
    ids = ContainsSeven(2).batch()["input_ids"]
    for wrapped in (nn.DataParallel(model), nn.DataParallel(nn.DataParallel(model))):
        pert = attach(wrapped, "fgm", eps=0.1)
        assert pert.module is embeddings and pert.name == "input_embeddings"
        pert.remove()
    compiled = torch.compile(model)  # nothing compiles until it is called
    assert input_embeddings(compiled) is embeddings

    # The hook attached through the wrapper fires in the wrapper's forward.
    wrapped = nn.DataParallel(model)
    pert = attach(wrapped, "neftune", alpha=1.0)
    wrapped.train()
    clean = wrapped(input_ids=ids).logits
    with pert.armed():
        noisy = wrapped(input_ids=ids).logits
    pert.remove()
    assert not torch.equal(clean, noisy)
    assert torch.equal(clean, wrapped(input_ids=ids).logits)


def test_under_ddp_a_step_all_reduces_once(tmp_path):
    """The extra passes' backwards run in no_sync(): a K-pass step costs one all-reduce, as a
    clean step does (a real DDP, one process, gloo)."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    if not (dist.is_available() and dist.is_gloo_available()) or dist.is_initialized():
        pytest.skip("needs torch.distributed with gloo, and no process group yet")
    data = ContainsSeven(8, seed=7)
    model = tiny_bert(dropout=0.0)
    trainer = AdversarialHFTrainer(
        model=model,
        args=make_args(tmp_path),
        train_dataset=data,
        method="moment",
        options={"eps": 0.1},
    )
    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1
    )
    try:
        ddp = DistributedDataParallel(model)
        reduced = []

        def count(state, bucket):
            reduced.append(bucket.index())
            done = torch.futures.Future()
            done.set_result(bucket.buffer())
            return done

        ddp.register_comm_hook(None, count)
        ddp.train()
        ddp(**data.batch()).loss.backward()  # a clean step: one backward's buckets
        clean = len(reduced)
        reduced.clear()
        model.zero_grad()
        trainer.training_step(ddp, data.batch())
    finally:
        dist.destroy_process_group()
    assert clean > 0 and trainer.last_stats.passes == 3
    assert len(reduced) == clean


class NoEmbeddings(PreTrainedModel):
    config_class = PretrainedConfig

    def __init__(self, config):
        super().__init__(config)
        self.head = nn.Linear(2, 2)

    def forward(self, x):
        return self.head(x)


def test_attach_names_a_model_without_input_embeddings():
    model = NoEmbeddings(PretrainedConfig())
    with pytest.raises(TypeError, match="NoEmbeddings has no input embeddings"):
        attach(model, "moment")
    with pytest.raises(TypeError, match=r"NoEmbeddings \(inside DataParallel\)"):
        attach(nn.DataParallel(model), "moment")
    with pytest.raises(TypeError, match="Linear has no get_input_embeddings"):
        attach(nn.Linear(2, 2), "moment")
    with pytest.raises(UnknownPerturbation, match="Did you mean: moment"):
        attach(tiny_bert(), "momentum")


def test_the_hook_is_a_no_op_in_eval_and_outside_a_step(tmp_path):
    data = ContainsSeven(16, seed=4)
    model = tiny_bert(dropout=0.0)
    # A universal delta outlives the step, so a perturbation exists while evaluating.
    pert = attach(model, "moment", eps=0.5, granularity="universal")
    trainer = AdversarialHFTrainer(
        model=model,
        args=make_args(tmp_path, max_steps=2),
        train_dataset=data,
        eval_dataset=data,
        perturbation=pert,
    )
    trainer.train()
    assert trainer.perturbation is pert and pert.norm() > 0
    batch = {k: v for k, v in data.batch().items() if k != "labels"}

    predicted, evaluated = trainer.predict(data).predictions, trainer.evaluate()["eval_loss"]
    model.train()
    outside = model(**batch).logits  # training mode, but outside a step: disarmed
    with pert.armed():
        armed = model(**batch).logits
    pert.remove()
    bare_predicted, bare_evaluated = trainer.predict(data).predictions, trainer.evaluate()
    model.train()
    bare = model(**batch).logits

    assert not torch.equal(armed, bare)  # the site does perturb when armed in training
    assert np.array_equal(predicted, bare_predicted)
    assert evaluated == bare_evaluated["eval_loss"]
    assert torch.equal(outside, bare)


def test_model_init_gets_the_site_on_the_model_it_makes(tmp_path):
    data = ContainsSeven(16, seed=6)
    trainer = AdversarialHFTrainer(
        model_init=lambda: tiny_bert(),
        args=make_args(tmp_path, max_steps=1),
        train_dataset=data,
        method="pgd",
        options={"eps": 0.1},
    )
    first = trainer.perturbation.module
    trainer.train()  # model_init makes a new model here
    assert trainer.perturbation.module is trainer.model.get_input_embeddings()
    assert trainer.perturbation.module is not first
    assert trainer.last_stats.delta_norm["input_embeddings"] > 0


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        (dict(method="momentum"), UnknownPerturbation, "Did you mean: moment"),
        (dict(trainer_options={"scaler": None}), TypeError, "scaler: set by the trainer"),
        (dict(trainer_options={"stepz": 3}), TypeError, "valid: steps, mode"),
        (dict(trainer_options={"steps": 1}), ValueError, "steps >= 2"),
        (dict(method="smart", trainer_options={"steps": 3}), ValueError, "not an option"),
        (dict(options={"eps": 2.0}, perturbation=None), TypeError, "not both"),
        (dict(method="moment", perturbation=None), TypeError, "not both"),
        (dict(perturbation_seed=3, perturbation=None), TypeError, "took its seed when made"),
        (dict(perturbation="freelb"), TypeError, "a method's name goes in method="),
        (dict(method=attach), TypeError, "method must be a registered method's name"),
        (dict(args_extra={"neftune_noise_alpha": 5.0}), ValueError, "method='neftune'"),
        (dict(args_extra={"fsdp": True}), ValueError, "FSDP is refused: not tested"),
        (dict(perturbation=None), ValueError, "not part of the BertForSequenceClassification"),
    ],
)
def test_construction_errors_name_the_problem(options, error, match, tmp_path):
    options = dict(options)
    args = make_args(tmp_path, **options.pop("args_extra", {}))
    if "perturbation" in options and options["perturbation"] is None:
        options["perturbation"] = attach(tiny_bert(), "moment")  # on another model
    with pytest.raises(error, match=match):
        AdversarialHFTrainer(
            model=tiny_bert(), args=args, train_dataset=ContainsSeven(4), **options
        )
