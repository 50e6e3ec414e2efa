"""The adversarial step on Trainer subclasses: TRL's real SFTTrainer on a tiny causal LM built
from a config (a word-level tokenizer made in memory), and transformers' Seq2SeqTrainer.

Expected numbers come from a second route: the plain SFTTrainer's own logs on the same data
and seed (the clean pass of a step is the batch a plain step sees), the uninterrupted run for
a resumed one, and AdversarialHFTrainer for the same step through Seq2SeqTrainer.
"""

import copy
import math

import pytest
import torch
from test_integration_transformers import CONFIGS, ContainsSeven, make_args, tiny_bert
from test_integration_transformers import tiny_llama as llama
from transformers import (
    LlamaForCausalLM,
    PreTrainedTokenizerFast,
    Seq2SeqTrainer,
    Seq2SeqTrainingArguments,
    Trainer,
)

from mat.integrations.transformers import (
    STATE_FILE,
    AdversarialHFTrainer,
    AdversarialTrainingMixin,
    adversarial,
)

datasets = pytest.importorskip("datasets")
trl = pytest.importorskip("trl")
tokenizers = pytest.importorskip("tokenizers")

VOCAB = 100
# Perturbations small next to the tiny Llama's embeddings (entries ~0.02, a token's norm ~0.11).
SFT_CONFIGS = {
    **{m: {"budget": 0.05, "radius": "relative"} for m in ("moment", "pgd", "fgm", "random")},
    "freelb": {"adv_lr": 0.003, "init_mag": 0.005},
    "neftune": {"alpha": 0.1},
}


def tiny_llama() -> "LlamaForCausalLM":
    return llama(pad_token_id=0, eos_token_id=1)  # the tokenizer's pad and end


def tokenizer() -> PreTrainedTokenizerFast:
    """A word-level tokenizer over w0..w96, built in memory (nothing to download)."""
    vocab = {"<pad>": 0, "<eos>": 1, "<unk>": 2, **{f"w{i}": i + 3 for i in range(VOCAB - 3)}}
    tok = tokenizers.Tokenizer(tokenizers.models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", unk_token="<unk>"
    )


def sequences(n: int = 32, seed: int = 0):
    """n tokenized sequences of 4 to 8 tokens: a dataset SFTTrainer takes as it is."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(4, 9, (n,), generator=g)
    rows = [torch.randint(3, VOCAB, (int(k),), generator=g).tolist() for k in lengths]
    return datasets.Dataset.from_dict({"input_ids": rows})


def sft_args(path, **overrides) -> "trl.SFTConfig":
    options = dict(
        output_dir=str(path),
        report_to=[],
        use_cpu=True,
        save_strategy="no",
        logging_steps=1,
        disable_tqdm=True,
        seed=0,
        max_steps=3,
        per_device_train_batch_size=4,
        learning_rate=1e-3,
    )
    options.update(overrides)
    return trl.SFTConfig(**options)


def run_sft(cls, path, model, method=None, **args):
    extra = {} if method is None else {"method": method}
    if method is not None:
        extra["options"] = SFT_CONFIGS[method]
    trainer = cls(
        model=model,
        args=sft_args(path, **args),
        train_dataset=sequences(),
        processing_class=tokenizer(),
        **extra,
    )
    trainer.train()
    return trainer


def train_logs(trainer) -> list[dict]:
    return [e for e in trainer.state.log_history if "loss" in e]


def weights(model) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()])


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """The plain SFTTrainer's run: its logs are what a batch's records should read."""
    return run_sft(trl.SFTTrainer, tmp_path_factory.mktemp("plain"), tiny_llama())


@pytest.mark.parametrize("method", sorted(SFT_CONFIGS))
def test_sft_trainer_takes_the_adversarial_step_and_logs_each_batch_once(method, plain, tmp_path):
    model = tiny_llama()
    embedding = model.get_input_embeddings()
    moved: list[float] = []

    def spy(module, args, output):  # registered after the site: it sees what the model saw
        if module.training:
            clean = torch.nn.functional.embedding(args[0], module.weight)
            moved.append(float((output - clean).detach().abs().max()))

    Adversarial = adversarial(trl.SFTTrainer)
    trainer = Adversarial(
        model=model,
        args=sft_args(tmp_path),
        train_dataset=sequences(),
        processing_class=tokenizer(),
        method=method,
        options=SFT_CONFIGS[method],
    )
    assert isinstance(trainer, trl.SFTTrainer) and isinstance(trainer, AdversarialTrainingMixin)
    assert trainer.perturbation.module is embedding  # the site: the model's input embeddings
    handle = embedding.register_forward_hook(spy)
    trainer.train()
    handle.remove()

    passes = trainer.last_stats.passes
    assert len(moved) == 3 * passes  # every pass of every step ran the embeddings once
    assert max(moved) > 0
    ours, theirs = train_logs(trainer), train_logs(plain)
    assert len(ours) == len(theirs) == 3
    # Each batch's tokens counted once, as the plain trainer counts them, whatever K is.
    assert [e["num_tokens"] for e in ours] == [e["num_tokens"] for e in theirs]
    for entry in ours:
        assert math.isfinite(entry["adv_loss"]) and entry["delta_norm/input_embeddings"] > 0
    if trainer.perturbation.clean_start and passes > 1:
        # Step 1's records come from its clean pass: the plain step's batch, the same weights.
        for key in ("loss", "entropy", "mean_token_accuracy"):
            assert ours[0][key] == pytest.approx(theirs[0][key], rel=1e-6), key


@pytest.mark.parametrize("method", ["smart", "r3f"])
def test_sft_trainers_fused_head_cannot_serve_a_kl_term_and_says_so_in_one_line(method, tmp_path):
    with pytest.raises(ValueError, match="TRL's SFTTrainer.compute_loss") as err:
        adversarial(trl.SFTTrainer)(  # refused when made, before any training
            model=tiny_llama(),
            args=sft_args(tmp_path, max_steps=1),
            train_dataset=sequences(8),
            processing_class=tokenizer(),
            method=method,
        )
    assert "\n" not in str(err.value) and "fused LM head" in str(err.value)


@pytest.mark.filterwarnings("ignore:`return_outputs=True`:FutureWarning")  # TRL's, on purpose
def test_a_kl_term_through_a_compute_loss_that_drops_the_logits_graph_is_refused(tmp_path):
    """The same refusal for a loss not TRL's, at the first step: logits without a gradient."""

    class NoGradLogits(trl.SFTTrainer):
        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            return super().compute_loss(model, inputs, return_outputs, num_items_in_batch)

    trainer = adversarial(NoGradLogits)(
        model=tiny_llama(),
        args=sft_args(tmp_path, max_steps=1),
        train_dataset=sequences(8),
        processing_class=tokenizer(),
        method="moment",
        trainer_options={"kl_weight": 1.0},
    )
    with pytest.raises(ValueError, match="logits without a gradient") as err:
        trainer.train()
    assert "\n" not in str(err.value)


def test_sft_trainer_refuses_its_own_neftune_alongside(tmp_path):
    with pytest.raises(ValueError, match="method='neftune'"):
        adversarial(trl.SFTTrainer)(
            model=tiny_llama(),
            args=sft_args(tmp_path, neftune_noise_alpha=5.0),
            train_dataset=sequences(8),
            processing_class=tokenizer(),
            method="freelb",
        )


@pytest.mark.parametrize("method", ["freelb", "neftune"])
def test_a_resumed_sft_run_is_the_uninterrupted_one_bit_for_bit(method, tmp_path):
    start = tiny_llama()
    options = dict(max_steps=4, save_strategy="steps", save_steps=2)
    Adversarial = adversarial(trl.SFTTrainer)
    whole = run_sft(Adversarial, tmp_path / "run", copy.deepcopy(start), method, **options)
    checkpoint = tmp_path / "run" / "checkpoint-2"
    assert (checkpoint / STATE_FILE).is_file()
    resumed = Adversarial(
        model=copy.deepcopy(start),
        args=sft_args(tmp_path / "run", **options),
        train_dataset=sequences(),
        processing_class=tokenizer(),
        method=method,
        options=SFT_CONFIGS[method],
    )
    resumed.train(resume_from_checkpoint=str(checkpoint))
    assert torch.equal(weights(resumed.model), weights(whole.model))
    # The logs of the steps after the checkpoint read the same, TRL's records included.
    keys = ("loss", "adv_loss", "entropy", "mean_token_accuracy")
    # (the resumed history starts with the checkpoint's: steps 1 and 2)
    before, after = train_logs(whole), train_logs(resumed)
    assert len(before) == len(after) == 4
    assert [{k: e[k] for k in keys} for e in after] == [{k: e[k] for k in keys} for e in before]
    # TRL does not checkpoint its running token count (a plain SFTTrainer restarts it at 0 on
    # resume too): each step's tokens agree.
    counts = [e["num_tokens"] for e in before]
    assert [e["num_tokens"] for e in after[2:]] == [c - counts[1] for c in counts[2:]]


def test_seq2seq_trainer_takes_the_same_step_as_the_plain_one(tmp_path):
    data = ContainsSeven(16, seed=1)
    start = tiny_bert()

    def run(cls, args_cls, folder):
        model = copy.deepcopy(start)
        options = make_args(tmp_path / folder).to_dict()
        options = {k: v for k, v in options.items() if k in args_cls.__dataclass_fields__}
        args = args_cls(**{**options, "output_dir": str(tmp_path / folder)})
        cls(
            model=model,
            args=args,
            train_dataset=data,
            method="pgd",
            options=CONFIGS["pgd"],
        ).train()
        return weights(model)

    seq2seq = run(adversarial(Seq2SeqTrainer), Seq2SeqTrainingArguments, "s2s")
    assert not torch.equal(seq2seq, weights(start))
    # Seq2SeqTrainer's training step is the Trainer's: the same updates, bit for bit.
    assert torch.equal(seq2seq, run(AdversarialHFTrainer, Seq2SeqTrainingArguments, "plain"))


def test_adversarial_makes_one_class_per_trainer_and_refuses_what_is_not_one():
    assert adversarial(trl.SFTTrainer) is adversarial(trl.SFTTrainer)
    assert adversarial(Trainer) is AdversarialHFTrainer
    assert adversarial(AdversarialHFTrainer) is AdversarialHFTrainer
    with pytest.raises(TypeError, match="transformers.Trainer subclass"):
        adversarial(torch.nn.Linear)


def test_the_mixin_behind_a_trainer_is_refused_when_the_class_is_made():
    with pytest.raises(TypeError, match="must come before SFTTrainer") as err:

        class Behind(trl.SFTTrainer, AdversarialTrainingMixin):
            pass

    assert "training_step is never run" in str(err.value)


def test_padding_free_rows_give_each_sequence_its_own_neftune_scale(tmp_path):
    """TRL's padding-free collator packs a batch into one row (position ids restarting at 0,
    no attention mask): NEFTune's noise is alpha / sqrt(L d) with L each sequence's length, as
    on unpacked rows, not the row's (transformers' own hook uses the row's)."""
    alpha, model = 0.1, tiny_llama()  # small: a from-config model's embeddings are small
    embedding = model.get_input_embeddings()
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    positions: list[torch.Tensor] = []
    model.register_forward_pre_hook(
        lambda m, a, kw: positions.append(kw["position_ids"]), with_kwargs=True
    )

    def spy(module, args, output):
        clean = torch.nn.functional.embedding(args[0], module.weight)
        seen.append((args[0], (output - clean).detach()))

    trainer = adversarial(trl.SFTTrainer)(
        model=model,
        args=sft_args(tmp_path, max_steps=2, padding_free=True),
        train_dataset=sequences(),
        processing_class=tokenizer(),
        method="neftune",
        options={"alpha": alpha},
    )
    embedding.register_forward_hook(spy)
    trainer.train()

    assert len(seen) == len(positions) == 2
    d = embedding.embedding_dim
    longer_than_the_rows = 0
    for (ids, noise), pos in zip(seen, positions):
        assert ids.shape[0] == 1  # one packed row
        starts = [i for i in range(pos.shape[1]) if pos[0, i] == 0] + [pos.shape[1]]
        assert len(starts) - 1 == 4  # the batch's four sequences
        row_bound = alpha / math.sqrt(pos.shape[1] * d)
        for a, b in zip(starts, starts[1:]):
            bound = alpha / math.sqrt((b - a) * d)
            peak = float(noise[0, a:b].abs().max())
            assert 0.9 * bound < peak <= bound * (1 + 1e-6)
            longer_than_the_rows += peak > row_bound
    assert longer_than_the_rows == 8  # every sequence's noise exceeds the row's scale
