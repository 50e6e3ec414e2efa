"""Gradient accumulation in the Hugging Face trainer: every term of the objective divided alike.

A window of two micro-batches of 4 must move the parameters as one batch of 8 does, for the
methods whose schedules add a KL term to the task loss (SMART, R3F, an ascent method with
`kl_weight`), in each of the Trainer's accumulation modes: the loss divided by the window
(`model_accepts_loss_kwargs=False`), the model normalising by `num_items_in_batch` (a causal
LM), and the user's `compute_loss_func`. The expected update comes from a second route:
`mat.AdversarialTrainer` by hand on the eight samples at once, then plain SGD by hand. The
sites' draws agree between the routes because a CPU draw of 8 rows is the concatenation of two
draws of 4 when each draw's size is a multiple of 16 (checked below).
"""

import copy

import pytest
import torch
import torch.nn.functional as F
from test_integration_transformers import ContainsSeven, _sgd_args, flat, tiny_bert, tiny_llama
from torch.utils.data import Dataset

import mat
from mat.integrations.transformers import AdversarialHFTrainer

LR = 0.5  # _sgd_args' learning rate
# Each method with a KL term large enough to move the update well past the tolerance.
KL_METHODS = {
    "smart": ({"eps": 0.02, "weight": 10.0}, {}),
    "r3f": ({"eps": 0.01, "weight": 10.0}, {}),
    "moment+kl": ({"eps": 0.1}, {"kl_weight": 10.0}),
}


def method_of(name: str) -> str:
    return name.split("+")[0]


class Tokens(Dataset):
    """n unpadded sequences of 8 tokens for a causal LM (labels = input ids)."""

    def __init__(self, n: int, seed: int = 0):
        self.ids = torch.randint(1, 100, (n, 8), generator=torch.Generator().manual_seed(seed))

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> dict:
        ids = self.ids[i]
        return {"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": ids}


class Order:
    """The rows the Trainer fed, in order: the input ids of each micro-batch's first forward."""

    def __init__(self, model):
        self.rows: list[torch.Tensor] = []
        self._last = None
        self.handle = model.get_input_embeddings().register_forward_pre_hook(self.hook)

    def hook(self, module, args):
        ids = args[0]
        if module.training and (self._last is None or not torch.equal(ids, self._last)):
            self.rows.append(ids.clone())  # a new micro-batch (its passes repeat the same ids)
        self._last = ids

    def indices(self, ids: torch.Tensor) -> list[int]:
        seen = torch.cat(self.rows)
        return [int((ids == row).all(1).nonzero()[0]) for row in seen]


def sum_over_count(outputs, labels, num_items_in_batch):
    """A user's compute_loss_func: cross-entropy summed, over the window's label count."""
    return F.cross_entropy(outputs.logits, labels, reduction="sum") / num_items_in_batch


MODES = {
    # (model, data, trainer options, the attribute set after construction)
    "divided": (lambda: tiny_bert(dropout=0.0), lambda: ContainsSeven(8, seed=3), {}, False),
    "num_items": (tiny_llama, lambda: Tokens(8, seed=3), {}, None),
    "compute_loss_func": (
        lambda: tiny_bert(dropout=0.0),
        lambda: ContainsSeven(8, seed=3),
        {"compute_loss_func": sum_over_count},
        None,
    ),
}


def by_hand(start, data, order: list[int], name: str) -> torch.Tensor:
    """The eight samples at once, in the Trainer's order, through AdversarialTrainer; then an
    SGD step. The loss is the batch mean (what each mode's window amounts to)."""
    options, adversarial = KL_METHODS[name]
    model = copy.deepcopy(start).train()
    pert = mat.create_perturbation(method_of(name), model.get_input_embeddings(), **options)
    rows = [data[i] for i in order]
    batch = {k: torch.stack([r[k] for r in rows]) for k in rows[0]}

    def closure():
        out = model(**batch)  # BERT's and Llama's own mean losses over the eight
        return out.loss, out.logits

    mat.AdversarialTrainer({"e": pert}, **adversarial).step(
        closure, masks={"e": batch["attention_mask"]}
    )
    return torch.cat([-LR * p.grad.flatten() for p in model.parameters()])


@pytest.mark.parametrize("draw", [torch.randn, torch.rand])
def test_a_cpu_draw_of_8_rows_is_two_draws_of_4_at_this_size(draw):
    # (4, 8, 32): 1024 entries, a multiple of 16 (the embeddings' shape in these tests)
    one = draw((8, 8, 32), generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    assert torch.equal(one, torch.cat([draw((4, 8, 32), generator=g) for _ in range(2)]))


@pytest.mark.parametrize("mode", sorted(MODES))
@pytest.mark.parametrize("name", sorted(KL_METHODS))
def test_a_window_of_two_batches_of_4_moves_parameters_as_one_batch_of_8(mode, name, tmp_path):
    make, make_data, extra, accepts = MODES[mode]
    start, data = make(), make_data()  # no dropout: a step is a function of its batch
    options, adversarial = KL_METHODS[name]

    def update(batch: int, accumulate: int) -> tuple[torch.Tensor, list[int]]:
        model = copy.deepcopy(start)
        trainer = AdversarialHFTrainer(
            model=model,
            args=_sgd_args(tmp_path / f"{batch}x{accumulate}", batch, accumulate),
            train_dataset=data,
            method=method_of(name),
            options=options,
            trainer_options=adversarial,
            **extra,
        )
        if accepts is not None:
            trainer.model_accepts_loss_kwargs = accepts
        elif mode == "num_items":  # the mode under test: the model divides by the count
            assert trainer.model_accepts_loss_kwargs
        order = Order(model)
        trainer.train()
        order.handle.remove()
        assert trainer.last_stats.kl is not None and trainer.last_stats.kl > 0
        return flat(model) - flat(start), order.indices(data.ids)

    whole, order = update(8, 1)
    window, window_order = update(4, 2)
    assert window_order == order  # the same sampler: the window is the batch, split in two
    expected = by_hand(start, data, order, name)
    scale = float(expected.abs().max())
    assert scale > 0
    torch.testing.assert_close(whole, expected, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(window, expected, rtol=0, atol=1e-5 * scale)
