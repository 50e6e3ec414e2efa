"""AdversarialTrainer: the schedules, what happens to the caller's gradients, AMP, BN, resume."""

import copy
import inspect
import itertools

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import mat


class Tagger(nn.Module):
    """Tokens + previous actions -> per-position logits: two embedding sites, one head."""

    def __init__(self, batchnorm: bool = False):
        super().__init__()
        self.tok = nn.Embedding(30, 8)
        self.act = nn.Embedding(5, 8)
        self.norm = nn.BatchNorm1d(8) if batchnorm else nn.Identity()
        self.head = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 5))

    def forward(self, tokens, actions):
        h = self.tok(tokens) + self.act(actions)
        h = self.norm(h.transpose(1, 2)).transpose(1, 2)
        return self.head(h)


def batch(seed=0, b=4, length=6):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randint(0, 30, (b, length), generator=g),
        torch.randint(0, 5, (b, length), generator=g),
        torch.randint(0, 5, (b, length), generator=g),
    )


def make(seed=0, **kwargs):
    torch.manual_seed(seed)
    return Tagger(**kwargs)


def closure_for(model, data, with_logits=False):
    tokens, actions, target = data

    def closure():
        logits = model(tokens, actions)
        loss = F.cross_entropy(logits.reshape(-1, 5), target.reshape(-1))
        return (loss, logits) if with_logits else loss

    return closure


def grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def sites(model, **kwargs):
    return {
        "txt": mat.MomentPerturbation(model.tok, **kwargs),
        "act": mat.MomentPerturbation(model.act, **kwargs),
    }


def test_ascent_raises_the_loss_of_a_fixed_model():
    model = make()
    trainer = mat.AdversarialTrainer(sites(model, eps=2.0, step_size=0.5), steps=4)
    stats = trainer.step(closure_for(model, batch()))
    assert stats.passes == 4
    losses = stats.losses
    assert all(b > a for a, b in itertools.pairwise(losses)), losses
    # Pass 0 is the clean loss, computed here by a plain forward.
    with torch.no_grad():
        assert stats.clean_loss == pytest.approx(float(closure_for(model, batch())()), rel=1e-6)
    assert stats.adv_loss == pytest.approx(sum(losses[1:]) / 3, rel=1e-6)
    assert stats.loss == stats.clean_loss == losses[0]  # what a training log shows
    # Three updates of length 0.5 in roughly one direction: a little under 1.5, inside eps = 2.
    assert 1.0 < stats.delta_norm["txt"] <= 1.5 + 1e-6
    assert stats.skipped == {"txt": 0, "act": 0}


def test_parameter_gradients_are_the_mean_over_passes_and_the_callers_survive():
    data = batch()
    # With a vanishing eps every pass sees the clean input, so the K passes' mean gradient is the
    # clean gradient: computed independently by one plain backward.
    reference = make()
    closure_for(reference, data)().backward()
    expected = grads(reference)

    model = make()
    existing = {n: torch.full_like(p, 0.25) for n, p in model.named_parameters()}
    for n, p in model.named_parameters():
        p.grad = existing[n].clone()
    trainer = mat.AdversarialTrainer(sites(model, eps=1e-9), steps=3)
    trainer.step(closure_for(model, data))
    for n, p in model.named_parameters():
        torch.testing.assert_close(p.grad - existing[n], expected[n], rtol=1e-5, atol=1e-7)

    # A clean-loss weight c weighs pass 0 by c / K: (c + K - 1) / K times the clean gradient.
    weighted = make()
    mat.AdversarialTrainer(sites(weighted, eps=1e-9), steps=3, clean_weight=2.5).step(
        closure_for(weighted, data)
    )
    for n, g in grads(weighted).items():
        torch.testing.assert_close(g, expected[n] * (2.5 + 2) / 3, rtol=1e-5, atol=1e-7)


def test_each_site_has_its_own_delta_budget_and_moments():
    model = make()
    txt = mat.MomentPerturbation(model.tok, eps=0.2)
    act = mat.MomentPerturbation(model.act, eps=0.05, step_size=0.01)
    trainer = mat.AdversarialTrainer({"txt": txt, "act": act}, steps=3)
    stats = trainer.step(closure_for(model, batch()))
    assert stats.delta_norm["txt"] == pytest.approx(0.2, abs=1e-6)
    assert stats.delta_norm["act"] == pytest.approx(0.02, abs=1e-3)  # two steps of 0.01
    assert txt.m is not act.m and txt.delta is not act.delta


def test_free_mode_is_one_pass_with_a_persistent_universal_delta():
    model = make()
    pert = mat.MomentPerturbation(model.tok, eps=0.5, step_size=0.1, granularity="universal")
    trainer = mat.AdversarialTrainer({"txt": pert}, mode="free")
    first = trainer.step(closure_for(model, batch(0)))
    assert first.passes == 1 and first.clean_loss is None
    assert first.loss == first.adv_loss == first.losses[0]  # no clean pass: the perturbed one
    assert first.delta_norm["txt"] == 0.0  # the first pass used the fresh delta
    assert pert.t == 1 and pert.delta.shape == (8,)
    second = trainer.step(closure_for(model, batch(1, b=3, length=4)))  # another batch shape
    assert second.delta_norm["txt"] == pytest.approx(0.1, abs=1e-6)
    assert pert.t == 2
    # The pass really used the carried-over delta: its loss is not the clean loss.
    with torch.no_grad():
        clean = float(closure_for(model, batch(1, b=3, length=4))())
    assert second.adv_loss != pytest.approx(clean, abs=1e-7)


def test_consistency_term():
    model = make()
    trainer = mat.AdversarialTrainer(sites(model, eps=1.0), steps=3, kl_weight=1.5)
    inner, seen = closure_for(model, batch(), with_logits=True), []

    def recording():
        loss, logits = inner()
        seen.append(logits.detach().clone())
        return loss, logits

    stats = trainer.step(recording)
    # Second route: torch.distributions' KL between each perturbed pass's predictions and the
    # clean pass's, both ways, averaged over the 4 x 6 positions, then over the 2 perturbed passes.
    clean, *perturbed = (torch.distributions.Categorical(logits=x) for x in seen)
    kl = torch.distributions.kl_divergence
    expected = sum(float((kl(p, clean) + kl(clean, p)).mean()) for p in perturbed) / 2
    assert len(seen) == 3 and expected > 1e-4  # the perturbation moved the predictions
    assert stats.kl == pytest.approx(expected, rel=1e-5)
    with pytest.raises(TypeError, match=r"must return \(loss, logits\)"):
        trainer.step(closure_for(model, batch()))


def test_batchnorm_running_stats_move_once_per_batch():
    data = batch()
    reference = make(batchnorm=True)
    closure_for(reference, data)()  # one clean training-mode forward
    model = make(batchnorm=True)
    mat.AdversarialTrainer(sites(model, eps=1.0), steps=3, model=model).step(
        closure_for(model, data)
    )
    torch.testing.assert_close(model.norm.running_mean, reference.norm.running_mean)
    torch.testing.assert_close(model.norm.running_var, reference.norm.running_var)
    assert int(model.norm.num_batches_tracked) == 1
    unfrozen = make(batchnorm=True)
    mat.AdversarialTrainer(sites(unfrozen, eps=1.0), steps=3, model=unfrozen, freeze_bn=False).step(
        closure_for(unfrozen, data)
    )
    assert int(unfrozen.norm.num_batches_tracked) == 3
    # asked to freeze with no model to freeze: an error, not a silent no-op
    with pytest.raises(ValueError, match="freeze_bn=True needs model="):
        mat.AdversarialTrainer(sites(make(batchnorm=True), eps=1.0), steps=3, freeze_bn=True)


def test_grad_scaler_gradients_are_unscaled_and_non_finite_ones_skipped():
    data = batch()
    plain, scaled = make(), make()
    plain_sites, scaled_sites = (
        sites(plain, eps=1.0, step_size=0.3),
        sites(scaled, eps=1.0, step_size=0.3),
    )
    mat.AdversarialTrainer(plain_sites, steps=3).step(closure_for(plain, data))
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**12)
    mat.AdversarialTrainer(scaled_sites, steps=3, scaler=scaler).step(closure_for(scaled, data))
    for name in ("txt", "act"):
        torch.testing.assert_close(scaled_sites[name].m, plain_sites[name].m, rtol=1e-4, atol=1e-8)
    for n, g in grads(scaled).items():  # parameter gradients stay scaled, for scaler.step()
        torch.testing.assert_close(g, grads(plain)[n] * 2.0**12, rtol=1e-4, atol=1e-6)

    # A scale that overflows: the loss is finite, its scaled gradients are not (the scaler's
    # case, skipped and counted; a loss that is not finite is an error, tests/test_nonfinite.py).
    model = make()
    pert = mat.MomentPerturbation(model.tok, granularity="universal")
    overflowing = torch.amp.GradScaler("cpu", init_scale=float("inf"))
    trainer = mat.AdversarialTrainer({"txt": pert}, mode="free", scaler=overflowing)
    stats = trainer.step(closure_for(model, data))
    assert stats.skipped == {"txt": 1} and pert.skipped == 1
    assert pert.t == 0 and torch.equal(pert.delta, torch.zeros(8))


def test_resume_from_state_dict_continues_the_same_trajectory():
    def train(steps, resume_at=None):
        model = make()
        pert = mat.MomentPerturbation(model.tok, eps=0.3, step_size=0.1, granularity="universal")
        trainer = mat.AdversarialTrainer({"txt": pert}, steps=2)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
        for i in range(steps):
            if i == resume_at:  # a new process: fresh objects, state from the checkpoint
                state = copy.deepcopy((model.state_dict(), opt.state_dict(), pert.state_dict()))
                model = make(seed=99)
                model.load_state_dict(state[0])
                opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
                opt.load_state_dict(state[1])
                pert = mat.MomentPerturbation(
                    model.tok, eps=0.3, step_size=0.1, granularity="universal"
                )
                pert.load_state_dict(state[2])
                trainer = mat.AdversarialTrainer({"txt": pert}, steps=2)
            trainer.step(closure_for(model, batch(i)))
            opt.step()
            opt.zero_grad()
        return model, pert

    whole, whole_pert = train(6)
    resumed, resumed_pert = train(6, resume_at=3)
    assert torch.equal(whole_pert.delta, resumed_pert.delta)
    assert whole_pert.t == resumed_pert.t == 12
    for a, b in zip(whole.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_trainer_options_are_the_keywords_a_user_sets():
    # The one list the HF trainer's trainer_options and the docs use: AdversarialTrainer's
    # keywords, less what an integration supplies (the sites, the model, the scaler, backward).
    keywords = inspect.signature(mat.AdversarialTrainer).parameters
    supplied = {"sites", "model", "scaler", "backward"}
    assert set(mat.TRAINER_OPTIONS) == set(keywords) - supplied
    assert len(mat.TRAINER_OPTIONS) == len(set(mat.TRAINER_OPTIONS))


def test_bad_trainer_input_gets_clear_errors():
    model = make()
    pert = mat.MomentPerturbation(model.tok)
    with pytest.raises(ValueError, match="unknown mode 'pgd'; valid: ascent, free"):
        mat.AdversarialTrainer({"txt": pert}, mode="pgd")
    with pytest.raises(ValueError, match="site name 'txt' used twice"):
        mat.AdversarialTrainer([("txt", pert), ("txt", mat.MomentPerturbation(model.act))])
    with pytest.raises(ValueError, match="'txt' and 'again' perturb the same module"):
        mat.AdversarialTrainer([("txt", pert), ("again", mat.MomentPerturbation(model.tok))])
    with pytest.raises(ValueError, match="free mode .* needs granularity='universal'"):
        mat.AdversarialTrainer({"txt": pert}, mode="free")
    with pytest.raises(ValueError, match="steps >= 2"):
        mat.AdversarialTrainer({"txt": pert}, steps=1)
    trainer = mat.AdversarialTrainer({"txt": pert})
    with pytest.raises(KeyError, match=r"unknown sites \['img'\]"):
        trainer.step(closure_for(model, batch()), masks={"img": None})
    with pytest.raises(TypeError, match="scalar floating-point loss"):
        trainer.step(lambda: model(*batch()[:2]))
    assert not pert._armed  # an error inside a step leaves the site disarmed
