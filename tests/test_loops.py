"""AdversarialTrainer inside loops that own the backward, on the CPU: a Lightning
`LightningModule` with manual optimisation (`self.manual_backward`, the precision plugin's loss
scaler) and a plain accelerate loop (`accelerator.backward`, `accelerator.accumulate`).

Expected numbers come from an independent route: the same method run by hand with
AdversarialTrainer in a plain PyTorch loop (`.backward()`, SGD) on the same batches and seeds;
a window of two micro-batches of b against one batch of 2b by hand; and a delta's gradient
against `torch.autograd.grad` on the bare model.
"""

import contextlib
import dataclasses

import lightning.pytorch as pl
import pytest
import torch
import torch.nn.functional as F
from accelerate import Accelerator
from accelerate.state import AcceleratorState, GradientState
from lightning.pytorch.plugins.precision import MixedPrecision
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

import mat

pytestmark = pytest.mark.filterwarnings(
    "ignore:.*does not have many workers",  # Lightning's hint for real data loaders
    "ignore:.*LeafSpec",  # Lightning's own call into torch's pytree
)

VOCAB, LENGTH, DIM, CLASSES = 20, 5, 8, 3
LR = 0.5  # large, so a wrong gradient moves the parameters visibly in a few steps
SITES = {  # deterministic methods: no random draw to line up between the routes
    "pgd": lambda emb: mat.PGD(emb, eps=0.3, step_size=0.2),
    "moment": lambda emb: mat.MomentPerturbation(emb, eps=0.3, step_size=0.2),
}


class Tiny(nn.Module):
    """Embedding, a tanh layer, mean over positions, a linear head."""

    def __init__(self) -> None:
        super().__init__()
        self.emb = nn.Embedding(VOCAB, DIM)
        self.hidden = nn.Linear(DIM, DIM)
        self.head = nn.Linear(DIM, CLASSES)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        return self.after_embedding(self.emb(ids))

    def after_embedding(self, y: torch.Tensor) -> torch.Tensor:
        return self.head(torch.tanh(self.hidden(y)).mean(dim=1))


@dataclasses.dataclass(frozen=True)
class NoOptions:
    pass


class GradientSum(mat.Perturbation):
    """A method of our own: delta is the sum of the gradients it was given. Every built-in
    normalises its step, so a loss scale left in the gradient would not show in their deltas;
    here it would, 65536 times over."""

    method = "gradient-sum"
    config_class = NoOptions

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        self.delta.add_(grad)


def tiny() -> Tiny:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return Tiny()


def data(n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(0, VOCAB, (n, LENGTH), generator=g)
    return ids, torch.randint(0, CLASSES, (n,), generator=g)


def batches(size: int, n: int = 8) -> list[tuple[torch.Tensor, torch.Tensor]]:
    ids, labels = data(n)
    return [(ids[i : i + size], labels[i : i + size]) for i in range(0, n, size)]


def loader(size: int, n: int = 8) -> DataLoader:
    return DataLoader(TensorDataset(*data(n)), batch_size=size, shuffle=False)


def by_hand(site, size, *, steps, kl_weight=0.0, dtype=None, scaler=None):
    """The reference route: a plain PyTorch loop, `.backward()` inside AdversarialTrainer."""
    model = tiny()
    trainer = mat.AdversarialTrainer(
        {"tok": site(model.emb)}, steps=steps, kl_weight=kl_weight, model=model, scaler=scaler
    )
    opt = torch.optim.SGD(model.parameters(), lr=LR)
    for ids, labels in batches(size):

        def closure(ids=ids, labels=labels):
            with torch.autocast("cpu", dtype=dtype) if dtype else contextlib.nullcontext():
                logits = model(ids)
                loss = F.cross_entropy(logits, labels)
            return (loss, logits) if kl_weight else loss

        trainer.step(closure)
        if scaler is not None:
            scaler.step(opt)
            scaler.update()
        else:
            opt.step()
        opt.zero_grad()
    return model


def assert_same_parameters(got: nn.Module, want: nn.Module, **tolerance) -> None:
    moved = [not torch.equal(p, q) for p, q in zip(want.parameters(), tiny().parameters())]
    assert all(moved)  # the reference trained: equal parameters are not the untouched start
    for (name, p), q in zip(got.named_parameters(), want.parameters()):
        torch.testing.assert_close(p, q, **tolerance, msg=lambda m, name=name: f"{name}: {m}")


# -- Lightning: manual optimisation ----------------------------------------------------------


class AdversarialModule(pl.LightningModule):
    """Manual optimisation with AdversarialTrainer; the optimizer steps every `every` batches,
    each batch's loss divided by `every` and `share=1/every`."""

    def __init__(self, site, *, steps, kl_weight=0.0, every=1):
        super().__init__()
        self.automatic_optimization = False
        self.net = tiny()
        self.site = site(self.net.emb)
        self.steps, self.kl_weight, self.every = steps, kl_weight, every
        self.backwards, self.deltas, self.scales = 0, [], []

    def manual_backward(self, loss, *args, **kwargs):
        self.backwards += 1
        super().manual_backward(loss, *args, **kwargs)

    def on_fit_start(self):
        # The precision plugin exists once a Trainer holds the module; under "16-mixed" its
        # GradScaler scales every loss manual_backward is given.
        self.adv = mat.AdversarialTrainer(
            {"tok": self.site},
            steps=self.steps,
            kl_weight=self.kl_weight,
            model=self.net,
            backward=self.manual_backward,
            scaler=getattr(self.trainer.precision_plugin, "scaler", None),
        )

    def training_step(self, batch, batch_idx):
        ids, labels = batch
        opt = self.optimizers()

        def closure():
            logits = self.net(ids)
            loss = F.cross_entropy(logits, labels) / self.every
            return (loss, logits) if self.kl_weight else loss

        self.scales.append(self.adv.scaler.get_scale() if self.adv.scaler else 1.0)
        stats = self.adv.step(closure, share=1.0 / self.every)
        assert stats.skipped == {"tok": 0}
        self.deltas.append(self.site.delta.clone())
        if (batch_idx + 1) % self.every == 0:
            opt.step()
            opt.zero_grad()

    def configure_optimizers(self):
        return torch.optim.SGD(self.net.parameters(), lr=LR)


def fit(module, size, **options):
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=1,
        enable_checkpointing=False,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        **options,
    )
    trainer.fit(module, loader(size))
    return trainer


@pytest.mark.parametrize("method", sorted(SITES))
def test_lightning_manual_optimisation_matches_a_plain_loop(method):
    module = AdversarialModule(SITES[method], steps=3)
    fit(module, size=2)
    assert module.backwards == 4 * 3  # every pass's backward went through manual_backward
    assert_same_parameters(module.net, by_hand(SITES[method], 2, steps=3))


def test_lightning_bf16_mixed_has_no_scaler_and_matches_autocast_by_hand():
    module = AdversarialModule(SITES["moment"], steps=3)
    trainer = fit(module, size=2, precision="bf16-mixed")
    assert trainer.precision_plugin.scaler is None and module.adv.scaler is None
    assert module.backwards == 12
    want = by_hand(SITES["moment"], 2, steps=3, dtype=torch.bfloat16)
    assert_same_parameters(module.net, want, rtol=1e-4, atol=1e-5)


@pytest.mark.filterwarnings("ignore:.*16-mixed")
def test_lightning_16_mixed_on_cpu_needs_the_plugin_and_its_scale_is_divided_out():
    # precision="16-mixed" on the CPU silently becomes bf16-mixed: no scaler at all
    flag = pl.Trainer(accelerator="cpu", devices=1, precision="16-mixed", logger=False)
    assert flag.precision_plugin.precision == "bf16-mixed"
    assert flag.precision_plugin.scaler is None
    # The plugin itself keeps fp16 autocast and a real GradScaler on the CPU.
    module = AdversarialModule(GradientSum, steps=2)
    trainer = fit(module, size=2, plugins=[MixedPrecision("16-mixed", "cpu")])
    assert isinstance(trainer.precision_plugin.scaler, torch.amp.GradScaler)
    assert module.adv.scaler is trainer.precision_plugin.scaler
    assert module.scales[0] == 2.0**16 and module.backwards == 4 * 2
    # Pass 0's update saw d(loss)/d(embedding output), the scale and the pass weight 1/2 gone:
    # the fp32 gradient on the bare model, to fp16's precision.
    ids, labels = batches(2)[0]
    y = tiny().emb(ids).detach().requires_grad_(True)
    (want,) = torch.autograd.grad(F.cross_entropy(tiny().after_embedding(y), labels), y)
    torch.testing.assert_close(module.deltas[0], want, rtol=1e-2, atol=1e-4)
    # And the parameters match the library's own scaler route (scaler.scale(loss).backward()).
    scaler = torch.amp.GradScaler("cpu")
    by_scaler = by_hand(GradientSum, 2, steps=2, dtype=torch.float16, scaler=scaler)
    assert_same_parameters(module.net, by_scaler, rtol=1e-3, atol=1e-4)


def test_lightning_accumulation_with_share_matches_one_double_batch():
    # Two micro-batches of 2 per optimizer step, each loss / 2 and share=0.5 (which halves the
    # kl_weight term the schedule adds), against batches of 4 by hand.
    module = AdversarialModule(SITES["moment"], steps=3, kl_weight=1.0, every=2)
    fit(module, size=2)
    want = by_hand(SITES["moment"], 4, steps=3, kl_weight=1.0)
    assert_same_parameters(module.net, want, rtol=1e-5, atol=1e-6)


# -- accelerate: accelerator.backward and accumulate -----------------------------------------


@pytest.fixture
def accelerator():
    """A fresh Accelerator (its state is process-wide), reset again afterwards."""
    AcceleratorState._reset_state(True)
    GradientState._reset_state()
    yield Accelerator(cpu=True, gradient_accumulation_steps=2)
    AcceleratorState._reset_state(True)
    GradientState._reset_state()


def accelerate_loop(accelerator, site, *, steps, kl_weight=0.0):
    model = tiny()
    opt = torch.optim.SGD(model.parameters(), lr=LR)
    model, opt, data = accelerator.prepare(model, opt, loader(2))
    adv = mat.AdversarialTrainer(
        {"tok": site(accelerator.unwrap_model(model).emb)},
        steps=steps,
        kl_weight=kl_weight,
        model=model,
        backward=accelerator.backward,
        scaler=accelerator.scaler,
    )
    synced = 0
    for ids, labels in data:
        with accelerator.accumulate(model):

            def closure(ids=ids, labels=labels):
                logits = model(ids)
                loss = F.cross_entropy(logits, labels)
                return (loss, logits) if kl_weight else loss

            # accelerator.backward divides every loss it is given (the KL term's too) by
            # gradient_accumulation_steps: the loss stays whole and share stays 1.
            adv.step(closure)
            synced += accelerator.sync_gradients
            opt.step()  # steps, and zero_grad clears, only at the window's end
            opt.zero_grad()
    return accelerator.unwrap_model(model), synced


@pytest.mark.parametrize("method", sorted(SITES))
def test_accelerate_accumulate_two_micro_batches_is_one_double_batch(accelerator, method):
    assert accelerator.scaler is None  # no fp16 loss scaling on the CPU
    model, synced = accelerate_loop(accelerator, SITES[method], steps=3)
    assert synced == 2
    assert_same_parameters(model, by_hand(SITES[method], 4, steps=3), rtol=1e-5, atol=1e-6)


def test_accelerate_accumulate_with_kl_weight_is_one_double_batch(accelerator):
    model, synced = accelerate_loop(accelerator, SITES["moment"], steps=3, kl_weight=1.0)
    assert synced == 2
    want = by_hand(SITES["moment"], 4, steps=3, kl_weight=1.0)
    assert_same_parameters(model, want, rtol=1e-5, atol=1e-6)
