"""budget= means the same for every built-in method: the mean per-group norm of what the hook adds.

Measured independently of the library: a second forward hook, registered after the method's,
records what the site put out in each pass; what was added is that minus the bare module's
output, and its norms are taken here with numpy, per the method's own groups.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import mat

BUILTINS = ("moment", "random", "freelb", "pgd", "fgm", "smart", "r3f", "neftune")
BALLS = {"moment", "random", "freelb", "pgd", "fgm"}  # ascent methods: the budget is their ball
B, L, D, CLASSES = 48, 6, 16, 3


class Classifier(nn.Module):
    def __init__(self, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.emb = nn.Embedding(40, D)
        self.head = nn.Linear(L * D, CLASSES)

    def forward(self, tokens):
        return self.head(self.emb(tokens).flatten(1))


def data(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 40, (B, L), generator=g), torch.randint(0, CLASSES, (B,), generator=g)


def realised(method, budget, radius, mask=None, scale=1.0):
    """(mean group norm, mean group norm / r, the trainer's StepStats) of the last perturbed
    pass of one training step, measured by a spy hook."""
    model, (x, labels) = Classifier(), data()
    with torch.no_grad():
        model.emb.weight.mul_(scale)
    pert = mat.create_perturbation(method, model.emb, budget=budget, radius=radius, seed=3)
    seen = []
    model.emb.register_forward_hook(lambda m, a, out: seen.append(out.detach().clone()))
    trainer = mat.AdversarialTrainer({"emb": pert})

    def closure():
        logits = model(x)
        return F.cross_entropy(logits, labels), logits

    stats = trainer.step(closure, masks=None if mask is None else {"emb": mask})
    last = seen[-1].numpy()  # the last perturbed pass
    with torch.no_grad():
        clean = model.emb(x).numpy()
    added = last - clean
    granularity = getattr(pert.config, "granularity", "sample")
    axes = (2,) if granularity == "token" else (1, 2)
    real = np.ones((B, L, 1)) if mask is None else mask.numpy()[..., None].astype(float)
    norms = np.sqrt((added**2).sum(axis=axes))
    r = np.sqrt(((clean * real) ** 2).sum(axis=axes))
    weight = real[..., 0] if granularity == "token" else np.ones_like(norms)
    mean = float((norms * weight).sum() / weight.sum())
    rel = np.divide(norms, r, out=np.zeros_like(norms), where=r > 0)  # a padded token: no group
    mean_rel = float((rel * weight).sum() / weight.sum())
    return mean, mean_rel, stats


@pytest.mark.parametrize("method", BUILTINS)
@pytest.mark.parametrize("radius", ["absolute", "relative"])
@pytest.mark.parametrize("budget", [0.05, 0.2])
def test_the_realised_norm_is_the_budget(method, radius, budget):
    mean, mean_rel, stats = realised(method, budget, radius)
    got = mean if radius == "absolute" else mean_rel
    if method in BALLS:
        assert 0 < got <= budget * (1 + 1e-5)
    else:
        assert got == pytest.approx(budget, rel=0.05)
    # StepStats reports the same realised size, both ways.
    assert stats.delta_norm["emb"] == pytest.approx(mean, rel=1e-4)
    assert stats.delta_norm_relative["emb"] == pytest.approx(mean_rel, rel=1e-4)


def test_one_step_methods_reach_the_budget_exactly():
    for method in ("fgm", "moment", "smart"):
        for radius in ("absolute", "relative"):
            mean, mean_rel, _ = realised(method, 0.1, radius)
            got = mean if radius == "absolute" else mean_rel
            assert got == pytest.approx(0.1, rel=1e-3), (method, radius)


def test_a_relative_budget_follows_the_embeddings_scale_and_an_absolute_one_does_not():
    for method in ("freelb", "r3f", "neftune", "smart"):
        small, _, _ = realised(method, 0.1, "relative", scale=1.0)
        large, _, _ = realised(method, 0.1, "relative", scale=10.0)
        assert large == pytest.approx(10 * small, rel=0.02), method
        small, _, _ = realised(method, 0.1, "absolute", scale=1.0)
        large, _, _ = realised(method, 0.1, "absolute", scale=10.0)
        assert large == pytest.approx(small, rel=0.05), method


def test_padding_gets_nothing_and_counts_nothing():
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[::2, 3:] = False  # half the samples have 3 real positions of 6
    for method in BUILTINS:
        mean, mean_rel, stats = realised(method, 0.1, "relative", mask=mask)
        if method == "neftune":
            # NEFTune's L counts padding, as Hugging Face's hook does: a sample with half its
            # positions padded gets sqrt(1/2) of the budget.
            assert mean_rel == pytest.approx(0.1 * (1 + 0.5**0.5) / 2, rel=0.05)
        elif method in BALLS:
            assert 0 < mean_rel <= 0.1 * (1 + 1e-5)
        else:
            assert mean_rel == pytest.approx(0.1, rel=0.05), method
        assert stats.delta_norm_relative["emb"] == pytest.approx(mean_rel, rel=1e-4), method


def test_options_given_beside_the_budget_win_and_the_map_is_the_documented_one():
    assert mat.FreeLB.make_config({"budget": 0.1}).init_mag == pytest.approx(0.1 * 3**0.5)
    assert mat.PGD.make_config({"budget": 0.1}).step_size == pytest.approx(0.03)
    assert mat.FGM.make_config({"budget": 0.1}).step_size == 0.1
    assert mat.NEFTune.make_config({"budget": 0.1}).alpha == pytest.approx(0.1 * 3**0.5)
    assert mat.R3F.make_config({"budget": 0.1}).size == "group"
    smart = mat.SMART.make_config({"budget": 0.1, "step_size": 0.5})
    assert (smart.eps, smart.step_size, smart.norm_p) == (0.1, 0.5, "l2")
    moment = mat.MomentPerturbation.make_config({"budget": 0.1, "eps": 0.3})
    assert (moment.eps, moment.step_size) == (0.3, 0.1)


def test_a_budget_without_an_l2_meaning_is_refused_by_name():
    with pytest.raises(ValueError, match="budget= is an L2 norm per group, and norm='linf'"):
        mat.create_perturbation("pgd", nn.Linear(2, 2), budget=0.1, norm="linf")
    with pytest.raises(ValueError, match="norm_p='inf'"):
        mat.create_perturbation("smart", nn.Linear(2, 2), budget=0.1, norm_p="inf")
    with pytest.raises(ValueError, match="budget must be a number > 0"):
        mat.create_perturbation("moment", nn.Linear(2, 2), budget=0)

    class NoBudget(mat.PGD):
        method = "no-budget"

        @classmethod
        def budget_options(cls, budget, options):
            return mat.Perturbation.budget_options.__func__(cls, budget, options)

    with pytest.raises(TypeError, match="NoBudget: takes no budget="):
        NoBudget(nn.Linear(2, 2), budget=0.1)
