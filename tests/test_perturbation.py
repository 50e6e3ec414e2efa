"""The hook on real modules: no-op when it should be, state kept apart, errors that name things."""

import collections
import copy

import pytest
import torch
from torch import nn

import mat

Pair = collections.namedtuple("Pair", ["features", "extra"])


class TupleOut(nn.Module):
    """Returns (embedding, something else), like many encoders do."""

    def __init__(self, named: bool = False):
        super().__init__()
        self.proj = nn.Linear(3, 4)
        self.named = named

    def forward(self, x):
        y = self.proj(x)
        return Pair(y, y.sum()) if self.named else (y, y.sum())


class LongOut(nn.Module):
    def forward(self, x):
        return x.argmax(dim=-1)


def ascend_once(module, x, pert):
    """One armed forward and backward, and the update; returns the output seen while armed."""
    with pert.armed():
        out = module(x)
        y = out[0] if isinstance(out, tuple) else out
        y.pow(2).sum().backward()
    pert.update()
    return out


@pytest.mark.parametrize(
    "make, x",
    [
        (lambda: nn.Embedding(20, 4), torch.tensor([[1, 2, 3], [4, 5, 6]])),
        (lambda: nn.Linear(3, 4), torch.randn(2, 5, 3)),
        (lambda: TupleOut(), torch.randn(2, 3)),
        (lambda: TupleOut(named=True), torch.randn(2, 3)),
    ],
    ids=["embedding", "linear", "tuple", "namedtuple"],
)
def test_perturbs_in_training_and_is_bit_identical_otherwise(make, x):
    torch.manual_seed(0)
    module = make()
    bare = copy.deepcopy(module)

    def first(out):
        return out[0] if isinstance(out, tuple) else out

    pert = mat.MomentPerturbation(module, eps=0.3)
    ascend_once(module, x, pert)  # now delta != 0
    assert pert.norm() == pytest.approx(0.3, abs=1e-6)
    with pert.armed():
        perturbed = module(x)
        assert type(perturbed) is type(bare(x))  # tuples and namedtuples come back as such
        diff = first(perturbed) - first(bare(x))
        torch.testing.assert_close(diff.detach(), pert.delta)  # exactly the delta is added
        module.eval()  # eval: an exact no-op even while armed
        assert torch.equal(first(module(x)), first(bare.eval()(x)))
        module.train()
    assert torch.equal(first(module(x)), first(bare.train()(x)))  # disarmed: a no-op too


def test_remove_restores_the_module_and_state_stays_outside_it():
    module = nn.Sequential(nn.Embedding(10, 4), nn.LayerNorm(4))
    keys = list(module.state_dict())
    n_params = len(list(module.parameters()))
    n_buffers = len(list(module.buffers()))
    pert = mat.MomentPerturbation(module[0], eps=0.5)
    ascend_once(module, torch.tensor([[1, 2]]), pert)
    assert pert.delta is not None
    assert list(module.state_dict()) == keys
    assert len(list(module.parameters())) == n_params
    assert len(list(module.buffers())) == n_buffers
    assert all(p is not pert.delta for p in module.parameters())
    pert.remove()
    assert len(module[0]._forward_hooks) == 0
    with pert.armed():  # nothing is hooked any more
        torch.testing.assert_close(module[0](torch.tensor([1])), module[0].weight[1:2])


def test_huggingface_input_embeddings_from_a_config():
    transformers = pytest.importorskip("transformers")
    config = transformers.BertConfig(
        vocab_size=50,
        hidden_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=32,
        max_position_embeddings=16,
        hidden_dropout_prob=0.0,
        attention_probs_dropout_prob=0.0,
        num_labels=3,
    )
    torch.manual_seed(0)
    model = transformers.BertForSequenceClassification(config)
    keys = list(model.state_dict())
    emb = model.get_input_embeddings()
    pert = mat.MomentPerturbation(emb, eps=1.0, step_size=0.5)
    trainer = mat.AdversarialTrainer({"tokens": pert}, steps=3)
    ids = torch.randint(0, 50, (4, 7), generator=torch.Generator().manual_seed(1))
    attention = torch.ones(4, 7, dtype=torch.long)
    attention[0, 5:] = 0
    labels = torch.tensor([0, 1, 2, 1])

    def closure():
        return model(input_ids=ids, attention_mask=attention, labels=labels).loss

    stats = trainer.step(closure, masks={"tokens": attention})
    clean, *adv = stats.losses
    assert all(a > clean for a in adv), stats.losses  # the ascent raises the loss
    assert adv[-1] > adv[0]
    assert list(model.state_dict()) == keys
    assert model.get_input_embeddings() is emb
    pert.remove()
    assert len(emb._forward_hooks) == 0


def test_delta_is_float32_for_a_bfloat16_module():
    module = nn.Linear(3, 4).to(torch.bfloat16)
    pert = mat.MomentPerturbation(module, eps=0.5)
    out = ascend_once(module, torch.randn(2, 3, dtype=torch.bfloat16), pert)
    assert out.dtype == torch.bfloat16
    assert pert.delta.dtype == torch.float32 and pert.m.dtype == torch.float32


def test_own_generator_leaves_the_global_stream_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    module = nn.Linear(3, 4)
    torch.manual_seed(123)
    pert = mat.MomentPerturbation(module, eps=1.0, init_std=0.1, seed=7)
    with pert.armed():
        module(torch.ones(2, 3))  # draws the random start
    assert torch.equal(torch.rand(3), expected)
    # The same seed gives the same start; another seed does not.
    again = mat.MomentPerturbation(nn.Linear(3, 4), init_std=0.1, seed=7)
    other = mat.MomentPerturbation(nn.Linear(3, 4), init_std=0.1, seed=8)
    for p in (again, other):
        with p.armed():
            p.module(torch.ones(2, 3))
    assert torch.equal(pert.delta, again.delta)
    assert not torch.equal(pert.delta, other.delta)
    assert pert.delta.norm(dim=1).max() <= 1.0 + 1e-6


def test_random_start_respects_the_padding_mask():
    lin = nn.Linear(3, 4)
    pert = mat.MomentPerturbation(lin, eps=0.5, init_std=1.0)
    assert pert.delta is None  # nothing before the first forward
    pert.set_mask(torch.tensor([[1, 0, 1]]))
    with pert.armed():
        lin(torch.randn(1, 3, 3))
    assert torch.equal(pert.delta[0, 1], torch.zeros(4))
    assert pert.delta.norm().item() == pytest.approx(0.5, abs=1e-6)  # N(0, 1) start, projected


def test_bad_input_gets_clear_errors():
    with pytest.raises(ValueError, match="eps must be a number > 0"):
        mat.MomentPerturbation(nn.Linear(2, 2), eps=0.0)
    with pytest.raises(ValueError, match="unknown granularity 'batch'.*sample, token, universal"):
        mat.MomentPerturbation(nn.Linear(2, 2), granularity="batch")
    with pytest.raises(TypeError, match="wraps an nn.Module"):
        mat.MomentPerturbation(torch.zeros(2))
    pert = mat.MomentPerturbation(LongOut(), name="argmax")
    with pert.armed(), pytest.raises(TypeError, match="'argmax'.*LongOut returned a torch.int64"):
        pert.module(torch.randn(2, 3))
    lin = nn.Linear(3, 4)
    pert = mat.MomentPerturbation(lin, name="txt")
    pert.set_mask(torch.ones(2, 6))
    with pert.armed(), pytest.raises(ValueError, match=r"'txt': padding mask of shape \(2, 6\)"):
        lin(torch.randn(2, 5, 3))


def test_a_new_batch_shape_needs_a_reset():
    lin = nn.Linear(3, 4)
    pert = mat.MomentPerturbation(lin, name="img")
    ascend_once(lin, torch.randn(2, 3), pert)
    with pert.armed(), pytest.raises(ValueError, match="'img'.*call reset"):
        lin(torch.randn(5, 3))
    pert.reset()
    ascend_once(lin, torch.randn(5, 3), pert)
    assert pert.delta.shape == (5, 4) and pert.t == 1


def test_state_dict_round_trip_and_config_check():
    lin = nn.Linear(3, 4)
    pert = mat.MomentPerturbation(lin, granularity="universal", init_std=0.05)
    for _ in range(3):
        ascend_once(lin, torch.randn(2, 3), pert)
    state = pert.state_dict()
    fresh = mat.MomentPerturbation(nn.Linear(3, 4), granularity="universal", init_std=0.05)
    fresh.load_state_dict(state)
    for key in ("delta", "m", "v"):
        assert torch.equal(getattr(fresh, key), getattr(pert, key))
    assert fresh.t == 3
    wrong = mat.MomentPerturbation(nn.Linear(3, 4), granularity="universal", eps=2.0)
    with pytest.raises(ValueError, match="different config.*differs in: eps, init_std"):
        wrong.load_state_dict(state)


def test_a_config_and_keywords_together_are_refused():
    emb = nn.Embedding(5, 3)
    with pytest.raises(TypeError, match="config= or the keyword arguments, not both .*eps"):
        mat.MomentPerturbation(emb, config=mat.MomentConfig(eps=0.3), eps=0.5)
    pert = mat.MomentPerturbation(emb, step_size=0.25)  # unset keywords: the config's defaults
    assert pert.config == mat.MomentConfig(step_size=0.25)
    pert.remove()
