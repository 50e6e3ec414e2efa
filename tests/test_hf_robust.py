"""classifier_robust_accuracy: flags worked out by hand on a mean-pooled linear model, and on
tiny BERT classifiers (plain and LoRA) the clean column, batching, padding, the model left as
it was, and the errors."""

import math

import pytest
import torch
from peft import LoraConfig, get_peft_model
from torch import nn
from torch.utils.data import DataLoader
from transformers import BertConfig, BertForSequenceClassification

from mat.integrations.transformers import ClassifierRobustness, classifier_robust_accuracy

# -- by hand: logits = the mean of the real tokens' embeddings ---------------------------------

PAD = 10.0  # the pad token's embedding (10, 10): counted in r, it would widen every ball
EMBEDDINGS = [[PAD, PAD], [1.0, 0.0], [0.0, 1.0]]  # tokens 0 (pad), 1 (class 0), 2 (class 1)


class MeanPooled(nn.Module):
    """logits = (1/L) sum over the L real tokens of their embeddings (the head is the identity),
    so the margin of class 0 over class 1 moves by (1/L) sum_t (delta_t0 - delta_t1)."""

    def __init__(self):
        super().__init__()
        self.embed = nn.Embedding(3, 2)
        with torch.no_grad():
            self.embed.weight.copy_(torch.tensor(EMBEDDINGS))

    def get_input_embeddings(self):
        return self.embed

    def forward(self, input_ids, attention_mask):
        real = attention_mask.unsqueeze(-1).float()
        return (self.embed(input_ids) * real).sum(1) / real.sum(1)  # a tensor: the logits


# Per example: tokens, label, L real tokens, clean margin m (right class minus wrong), and r,
# the norm of its real tokens' embeddings (every token has norm 1 but the pad).
IDS = [[1, 1, 1, 1], [1, 0, 0, 0], [2, 2, 0, 0], [1, 2, 1, 0], [2, 0, 0, 0]]
LABELS = [0, 0, 1, 0, 0]
LENGTHS = [4, 1, 2, 3, 1]
MARGINS = [1.0, 1.0, 1.0, 1 / 3, -1.0]  # (2/3 - 1/3) for [1, 2, 1]; the last one is wrong
NORMS = [math.sqrt(L) for L in LENGTHS]


def by_hand(eps: float, relative: bool) -> list[bool]:
    """Robust iff m > the largest margin shift in the ball. A delta of L2 norm <= rho over the
    real tokens shifts the margin by (1/L) <delta, v>, v = (1, -1) (or (-1, 1)) at each real
    token, ||v|| = sqrt(2L): at most rho * sqrt(2L) / L = rho * sqrt(2 / L), reached along -v.
    The attack reaches it: the cross-entropy's gradient for each delta_t is (1/L)(p - onehot),
    along -v at every iterate, so its steps (2.5 rho / 3 each) run along -v to the surface."""
    flags = []
    for m, L, r in zip(MARGINS, LENGTHS, NORMS):
        rho = eps * r if relative else eps
        flags.append(m > rho * math.sqrt(2 / L))
    return flags


def hand_batch():
    ids = torch.tensor(IDS)
    return {"input_ids": ids, "attention_mask": (ids != 0).long(), "labels": torch.tensor(LABELS)}


# absolute: thresholds (where m = eps * sqrt(2 / L)) 1.41, 0.71, 1.0, 0.41 for the first four
# relative: rho * sqrt(2 / L) = eps * sqrt(2) for all: thresholds 0.71, 0.71, 0.71, 0.24
ABSOLUTE = [0.0, 0.3, 0.6, 0.9, 1.2, 1.6]
RELATIVE = [0.0, 0.2, 0.3, 0.6, 0.8]


def test_hand_checked_flags_at_absolute_radii():
    result = classifier_robust_accuracy(MeanPooled(), [hand_batch()], ABSOLUTE, radius="absolute")
    expected = [[True, True, True, True, True, False],
                [True, True, True, False, False, False],
                [True, True, True, True, False, False],
                [True, True, False, False, False, False],
                [False] * 6]  # fmt: skip
    assert [by_hand(eps, relative=False) for eps in ABSOLUTE] == [list(c) for c in zip(*expected)]
    assert result.correct.tolist() == expected
    assert result.accuracy == tuple(sum(column) / 5 for column in zip(*expected))
    assert result.examples == 5 and result.radii == tuple(ABSOLUTE)


def test_hand_checked_flags_at_relative_radii_count_real_tokens_only():
    model = MeanPooled()
    result = classifier_robust_accuracy(model, [hand_batch()], RELATIVE, site=model.embed)
    expected = [[True, True, True, True, False]] * 3 + [[True, True, False, False, False]]
    expected += [[False] * 5]
    assert [by_hand(eps, relative=True) for eps in RELATIVE] == [list(c) for c in zip(*expected)]
    # had the pads counted in r, example 1 (three pads of norm 10 sqrt 2) would fall at 0.2
    assert result.correct.tolist() == expected


class MeanOverAll(MeanPooled):
    """The mean over every position, pads (embedding 0) too: a delta on a pad would move it."""

    def __init__(self):
        super().__init__()
        with torch.no_grad():
            self.embed.weight[0] = 0.0

    def forward(self, input_ids, attention_mask):
        return self.embed(input_ids).mean(1)


def test_pads_get_no_delta():
    """Over all 4 positions the margin is m L / 4 and a ball of radius rho over the real tokens
    moves it by at most rho sqrt(2 L) / 4: robust iff m > rho sqrt(2 / L), by_hand's flags. A
    delta on the pads too would move it by rho sqrt(8) / 4, and example 1 would fall at 0.6."""
    result = classifier_robust_accuracy(MeanOverAll(), [hand_batch()], ABSOLUTE, radius="absolute")
    assert result.correct.tolist() == [list(f) for f in zip(*(by_hand(e, False) for e in ABSOLUTE))]
    assert result.correct[1].tolist() == [True, True, True, False, False, False]


def test_the_loss_is_the_mean_cross_entropy_per_radius():
    result = classifier_robust_accuracy(MeanPooled(), [hand_batch()], [0.0], radius="absolute")
    logits = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2 / 3, 1 / 3], [0.0, 1.0]])
    clean = nn.functional.cross_entropy(logits, torch.tensor(LABELS))
    assert result.loss == pytest.approx((float(clean),))


# -- a tiny BERT -------------------------------------------------------------------------------

RADII = [0.0, 0.05, 0.2, 0.5]


def tiny_bert(seed: int = 0) -> BertForSequenceClassification:
    torch.manual_seed(seed)
    config = BertConfig(
        vocab_size=50,
        hidden_size=8,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=16,
        max_position_embeddings=16,
    )
    return BertForSequenceClassification(config)


def sentences(n: int = 10, seed: int = 0) -> list[dict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        ids = torch.randint(2, 50, (3 + i % 5,), generator=g)
        out.append({"input_ids": ids, "labels": torch.tensor(i % 2)})
    return out


def collate(examples: list[dict]) -> dict:
    """Pads to the longest sentence of the batch with token 1, not BERT's pad token 0 (whose
    embedding is zero): had the pads any share of r, its embedding's norm would show."""
    longest = max(len(e["input_ids"]) for e in examples)
    ids = torch.ones(len(examples), longest, dtype=torch.long)
    mask = torch.zeros(len(examples), longest, dtype=torch.long)
    for row, e in enumerate(examples):
        ids[row, : len(e["input_ids"])] = e["input_ids"]
        mask[row, : len(e["input_ids"])] = 1
    labels = torch.stack([e["labels"] for e in examples])
    return {"input_ids": ids, "attention_mask": mask, "labels": labels}


def loader(batch_size: int, data=None) -> DataLoader:
    data = sentences() if data is None else data
    return DataLoader(data, batch_size=batch_size, collate_fn=collate)


def test_the_clean_column_is_the_models_own_predictions():
    model = tiny_bert().eval()
    result = classifier_robust_accuracy(model, loader(5), RADII)
    with torch.no_grad():
        right = torch.cat(
            [
                model(input_ids=b["input_ids"], attention_mask=b["attention_mask"]).logits.argmax(
                    -1
                )
                == b["labels"]
                for b in loader(5)
            ]
        )
    assert isinstance(result, ClassifierRobustness)
    assert result.correct.dtype == torch.bool and result.correct.shape == (10, len(RADII))
    assert torch.equal(result.correct[:, 0], right)
    assert result.accuracy[0] == pytest.approx(float(right.float().mean()))
    assert 0 < result.accuracy[0] and result.accuracy[-1] < result.accuracy[0]  # it bites
    assert all(a >= b for a, b in zip(result.accuracy, result.accuracy[1:]))
    # robust at a radius implies right at the clean point (every attack starts there)
    assert not (result.correct[:, 1:] & ~result.correct[:, :1]).any()
    assert all(a <= b for a, b in zip(result.loss, result.loss[1:]))  # the attack ascends


def test_batch_size_changes_nothing():
    model = tiny_bert()
    by_two = classifier_robust_accuracy(model, loader(2), RADII)
    by_five = classifier_robust_accuracy(model, loader(5), RADII)
    assert torch.equal(by_two.correct, by_five.correct)
    assert by_two.accuracy == by_five.accuracy
    assert by_two.loss == pytest.approx(by_five.loss, rel=1e-5)


def test_padding_changes_nothing():
    """A sentence alone, and padded beside a longer one: its pads get no delta and no share of
    r, and attention gives them weight 0, so only float noise (the shapes differ) could differ:
    every sentence alone has the flags it has in padded batches, and a padded pair's loss
    under attack is the mean of the two sentences' losses alone, at every radius."""
    model = tiny_bert()
    data = sentences()  # 3 to 7 tokens
    alone = classifier_robust_accuracy(model, loader(1, data), RADII)
    padded = classifier_robust_accuracy(model, loader(5, data), RADII)
    assert torch.equal(alone.correct, padded.correct)
    assert padded.correct[:, 1:].any() and not padded.correct[:, 1:].all()  # flags to compare
    short, long = data[0], data[4]
    assert collate([short, long])["attention_mask"][0].tolist() == [1, 1, 1, 0, 0, 0, 0]
    pair = classifier_robust_accuracy(model, loader(2, [short, long]), RADII)
    each = [classifier_robust_accuracy(model, loader(1, [e]), RADII) for e in (short, long)]
    means = [(a + b) / 2 for a, b in zip(each[0].loss, each[1].loss)]
    assert pair.loss == pytest.approx(means, rel=1e-5)
    assert len(set(pair.loss)) == len(RADII)  # the losses grow with the radius: a real check


def test_skipping_the_wrong_examples_changes_no_outcome():
    """`skip_wrong` attacks only what the clean point gets right: every flag and accuracy is
    the full attack's, and its loss under attack is the full attack's on those examples alone
    (a second route: the right examples in a loader of their own)."""
    model = tiny_bert()
    data = sentences()
    full = classifier_robust_accuracy(model, loader(5, data), RADII)
    skipped = classifier_robust_accuracy(model, loader(5, data), RADII, skip_wrong=True)
    assert 0 < full.accuracy[0] < 1  # some examples are wrong: there is something to skip
    assert torch.equal(skipped.correct, full.correct) and skipped.accuracy == full.accuracy
    assert skipped.loss[0] == pytest.approx(full.loss[0], rel=1e-5)  # clean: every example
    right = [e for e, ok in zip(data, full.correct[:, 0]) if ok]
    alone = classifier_robust_accuracy(model, loader(5, right), RADII)
    assert skipped.loss[1:] == pytest.approx(alone.loss[1:], rel=1e-5)
    # the clean point alone attacks nothing, and a data set it gets all wrong has no loss
    # under attack
    clean = classifier_robust_accuracy(model, loader(5, data), [0.0], skip_wrong=True)
    assert torch.equal(clean.correct[:, 0], full.correct[:, 0])
    wrong = [e for e, ok in zip(data, full.correct[:, 0]) if not ok]
    none = classifier_robust_accuracy(model, loader(5, wrong), RADII, skip_wrong=True)
    assert not none.correct.any() and all(math.isnan(x) for x in none.loss[1:])


def test_the_model_is_left_as_it_was():
    model = tiny_bert()
    model.train()
    model.bert.encoder.eval()  # a mixed model: each module gets its own flag back
    flags = {name: m.training for name, m in model.named_modules()}
    params = {n: p.detach().clone() for n, p in model.named_parameters()}
    some = dict(model.named_parameters())
    marked = torch.full_like(some["classifier.weight"], 7.0)
    some["classifier.weight"].grad = marked.clone()
    batches = list(loader(5))  # iterating a DataLoader draws its base seed from the global RNG
    rng = torch.get_rng_state()
    result = classifier_robust_accuracy(model, batches, RADII)
    assert torch.equal(torch.get_rng_state(), rng)
    assert {name: m.training for name, m in model.named_modules()} == flags
    assert all(torch.equal(p, params[n]) for n, p in model.named_parameters())
    assert torch.equal(some["classifier.weight"].grad, marked)
    assert all(p.grad is None for n, p in model.named_parameters() if n != "classifier.weight")
    # measured in eval mode: dropout off, so the same as a model in eval mode already
    assert torch.equal(
        result.correct, classifier_robust_accuracy(model.eval(), loader(5), RADII).correct
    )


def test_a_lora_model_is_attacked_at_the_base_word_embeddings():
    model = get_peft_model(
        tiny_bert(),
        LoraConfig(r=2, lora_alpha=4, target_modules=["query", "value"], task_type="SEQ_CLS"),
    )
    base = model.get_base_model().bert.embeddings.word_embeddings
    calls = []
    handle = base.register_forward_hook(lambda m, a, out: calls.append(out.shape))
    try:
        result = classifier_robust_accuracy(model, loader(5), RADII, steps=2)
    finally:
        handle.remove()
    # per batch: a clean pass, then per radius > 0 steps + 2 passes, each through the site
    assert len(calls) == 2 * (1 + 3 * (2 + 2))
    assert result.correct.shape == (10, len(RADII))
    with torch.no_grad():
        model.eval()
        right = torch.cat(
            [
                model(input_ids=b["input_ids"], attention_mask=b["attention_mask"]).logits.argmax(
                    -1
                )
                == b["labels"]
                for b in loader(5)
            ]
        )
    assert torch.equal(result.correct[:, 0], right)
    named = classifier_robust_accuracy(
        model, loader(5), RADII, steps=2, site="base_model.model.bert.embeddings.word_embeddings"
    )
    assert torch.equal(named.correct, result.correct)


# -- errors ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "radii",
    [[], 0.1, [0.1, -0.1], [True], ["0.1"], None],
    ids=["empty", "a number", "negative", "bool", "str", "none"],
)
def test_radii_must_be_a_non_empty_list_of_numbers_at_least_zero(radii):
    with pytest.raises(ValueError, match=r"radii must be a non-empty list of numbers >= 0"):
        classifier_robust_accuracy(MeanPooled(), [hand_batch()], radii)


def test_no_batches():
    with pytest.raises(ValueError, match=r"batches gave no batch; pass an iterable of dicts"):
        classifier_robust_accuracy(MeanPooled(), [], [0.1])


def test_a_batch_without_labels():
    batch = hand_batch()
    del batch["labels"]
    with pytest.raises(ValueError, match=r"batch 0 has no 'labels' \(keys: input_ids, attention"):
        classifier_robust_accuracy(MeanPooled(), [batch], [0.1])


def test_a_batch_that_is_not_a_dict():
    with pytest.raises(TypeError, match=r"batch 0 is a tuple; each batch must be a dict"):
        classifier_robust_accuracy(MeanPooled(), [(torch.zeros(2), torch.zeros(2))], [0.1])


@pytest.mark.parametrize("bad", [2, -1, -100])
def test_labels_out_of_range_of_the_logits(bad):
    batch = hand_batch()
    batch["labels"][3] = bad
    with pytest.raises(ValueError, match=rf"batch 0: labels must be class indices in \[0, 2\) "
                       rf"for logits of shape \(5, 2\), got {bad}"):  # fmt: skip
        classifier_robust_accuracy(MeanPooled(), [batch], [0.0, 0.1])


def test_float_labels():
    batch = hand_batch()
    batch["labels"] = batch["labels"].float()
    with pytest.raises(ValueError, match=r"labels must be an integer tensor \(B,\) of class"):
        classifier_robust_accuracy(MeanPooled(), [batch], [0.1])


def test_a_site_that_is_not_a_module_of_the_model():
    with pytest.raises(ValueError, match=r"site Embedding is not a module of MeanPooled; pass"):
        classifier_robust_accuracy(MeanPooled(), [hand_batch()], [0.1], site=nn.Embedding(3, 2))
    with pytest.raises(ValueError, match=r"no module named 'embeds'; did you mean: embed\?"):
        classifier_robust_accuracy(MeanPooled(), [hand_batch()], [0.1], site="embeds")


def test_a_relative_radius_needs_l2_and_the_flags_come_back_after_an_error():
    model = MeanPooled().train()
    with pytest.raises(ValueError, match=r"radius 'relative' needs norm 'l2'"):
        classifier_robust_accuracy(model, [hand_batch()], [0.1], norm="linf")
    assert model.training and model.embed.training
