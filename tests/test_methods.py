"""FreeLB, PGD/FGM, SMART, R3F, NEFTune and the registry, each against a second route.

Steps are checked in numpy from gradients we choose (loss = <output, g> makes d loss / d delta =
g); random starts are re-drawn from a generator of the same seed and scaled in numpy; the
trainer's parameter gradients are rebuilt by hand with autograd on the deltas it used.
"""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import mat


class Identity(nn.Module):
    """A site whose output is its input: the hook's delta is all that changes it."""

    def forward(self, x):
        return x * 1.0


def feed(pert, module, grads, mask=None):
    """One armed pass per gradient, with loss <output, g>; the delta after each update."""
    pert.set_mask(mask)
    deltas = []
    for g in grads:
        g = torch.as_tensor(g, dtype=torch.float32)
        with pert.armed():
            (module(torch.zeros_like(g)) * g).sum().backward()
        assert pert.update()
        deltas.append(pert.delta.detach().numpy().copy())
    return deltas


def uniform(seed, shape):
    """What a site's generator of `seed` draws first as U(-1, 1)."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g) * 2 - 1).numpy().astype(np.float64)


def normal(seed, shape):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g).numpy().astype(np.float64)


def l2_rows(x):
    """Per-sample L2 norm of a (B, ...) array, broadcastable."""
    return np.sqrt((x.reshape(len(x), -1) ** 2).sum(1)).reshape(-1, *([1] * (x.ndim - 1)))


GRADS = np.random.default_rng(0).normal(size=(3, 2, 3, 4)).astype(np.float32)  # 3 steps, (2,3,4)


# -- FreeLB --------------------------------------------------------------------------------


@pytest.mark.parametrize("max_norm", [0.0, 0.05])
def test_freelb_l2_start_steps_and_ball(max_norm):
    module = Identity()
    pert = mat.FreeLB(module, adv_lr=0.04, init_mag=0.08, max_norm=max_norm, seed=7)
    mask = torch.tensor([[1, 1, 1], [1, 1, 0]])
    deltas = feed(pert, module, GRADS, mask)
    # FreeLB: U(-1, 1) * mask * init_mag / sqrt(L * d), L the real positions of each sample.
    m = mask.numpy()[:, :, None].astype(np.float64)
    delta = uniform(7, (2, 3, 4)) * m * (0.08 / np.sqrt(m.sum((1, 2)) * 4)).reshape(-1, 1, 1)
    for g, got in zip(GRADS, deltas):
        g = g * m  # padding gets no gradient through the masked hook
        delta = delta + 0.04 * g / np.maximum(l2_rows(g), 1e-8)
        if max_norm > 0:
            norm = l2_rows(delta)
            delta = np.where(norm > max_norm, delta * max_norm / norm, delta)
        np.testing.assert_allclose(got, delta, rtol=1e-5, atol=1e-7)
    if max_norm > 0:
        assert np.all(l2_rows(deltas[-1]) <= max_norm + 1e-6)


def test_freelb_linf_start_steps_and_clamp():
    module = Identity()
    pert = mat.FreeLB(module, adv_lr=0.1, init_mag=0.05, max_norm=0.12, norm="linf", seed=3)
    deltas = feed(pert, module, GRADS)
    delta = uniform(3, (2, 3, 4)) * 0.05
    for g, got in zip(GRADS, deltas):
        top = np.abs(g).reshape(2, -1).max(1).reshape(-1, 1, 1)
        delta = np.clip(delta + 0.1 * g / top, -0.12, 0.12)
        np.testing.assert_allclose(got, delta, rtol=1e-5, atol=1e-7)


def test_freelb_relative_radius_scales_with_the_clean_output():
    # The same gradients, the output 10x larger: every length is 10x larger.
    out = []
    for size in (1.0, 10.0):
        module = nn.Linear(4, 4, bias=False)
        with torch.no_grad():
            module.weight.copy_(torch.eye(4) * size)
        pert = mat.FreeLB(module, adv_lr=0.1, init_mag=0.2, max_norm=0.15, radius="relative")
        x = torch.ones(2, 3, 4)
        for g in GRADS[:2]:
            with pert.armed():
                (module(x) * torch.as_tensor(g)).sum().backward()
            pert.update()
        out.append(pert.delta.numpy())
    np.testing.assert_allclose(out[1], 10 * out[0], rtol=1e-5)
    assert np.allclose(l2_rows(out[0]), 0.15 * np.sqrt(12), rtol=1e-5)  # ||y_b|| = sqrt(12)


# -- PGD / FGM -----------------------------------------------------------------------------


def test_pgd_l2_and_signed_steps():
    module = Identity()
    deltas = feed(mat.PGD(module, eps=0.5, step_size=0.3), module, GRADS)
    delta = np.zeros((2, 3, 4))
    for g, got in zip(GRADS, deltas):
        delta = delta + 0.3 * g / l2_rows(g)
        norm = l2_rows(delta)
        delta = delta * np.minimum(1.0, 0.5 / norm)
        np.testing.assert_allclose(got, delta, rtol=1e-5, atol=1e-7)
    module = Identity()
    deltas = feed(mat.PGD(module, eps=0.25, step_size=0.1, norm="linf"), module, GRADS)
    expected = np.clip(0.1 * np.sign(GRADS).cumsum(0), -0.25, 0.25)  # the clamp never binds
    np.testing.assert_allclose(np.stack(deltas), expected, atol=1e-7)  # early, so cumsum is exact


def test_fgm_is_one_step_of_length_eps_and_two_passes():
    module = Identity()
    (delta,) = feed(mat.FGM(module, eps=0.7), module, GRADS[:1])
    np.testing.assert_allclose(delta, 0.7 * GRADS[0] / l2_rows(GRADS[0]), rtol=1e-5)
    assert mat.AdversarialTrainer({"x": mat.FGM(Identity())}).steps == 2
    assert mat.AdversarialTrainer({"x": mat.PGD(Identity())}).steps == 3


# -- SMART ---------------------------------------------------------------------------------


def unit(x, norm_p, axes, guard):
    if norm_p == "inf":
        return x / (np.abs(x).max(axis=axes, keepdims=True) + guard)
    if norm_p == "l2":
        return x / (np.sqrt((x**2).sum(axis=axes, keepdims=True)) + guard)
    return np.sign(x)


@pytest.mark.parametrize("raw_step", [False, True])
@pytest.mark.parametrize("norm_p", ["inf", "l2", "l1"])
@pytest.mark.parametrize("granularity", ["token", "sample"])
def test_smart_step_normalises_the_gradient_or_is_mt_dnns_raw_sum(norm_p, granularity, raw_step):
    module = Identity()
    pert = mat.SMART(
        module, norm_p=norm_p, granularity=granularity, eps=0.3, seed=5, raw_step=raw_step
    )
    g = GRADS[0] * 1e-2  # small enough that the raw step leaves the start noise in the direction
    (got,) = feed(pert, module, [g])
    axes = (2,) if granularity == "token" else (1, 2)
    # SMART's Algorithm 1 adds step_size * g / ||g||; mt-dnn adds step_size * g as it is.
    step = g if raw_step else unit(g, norm_p, axes, 0.0)
    x = normal(5, (2, 3, 4)) * 1e-5 + 1e-3 * step
    np.testing.assert_allclose(got, 0.3 * unit(x, norm_p, axes, 1e-6), rtol=1e-4, atol=1e-7)


# -- R3F and NEFTune: noise re-drawn every forward -----------------------------------------


def test_r3f_noise_is_its_generators_uniform_or_normal_draw():
    for kind, draw in (("uniform", uniform), ("normal", normal)):
        module = Identity()
        pert = mat.R3F(module, eps=0.01, noise=kind, seed=11)
        x = torch.zeros(2, 3, 4)
        with pert.armed():
            first, second = module(x), module(x)
        np.testing.assert_allclose(first.numpy(), 0.01 * draw(11, (2, 3, 4)), rtol=1e-5)
        assert not torch.equal(first, second)  # a fresh draw per forward
        assert not pert.update()  # nothing to ascend


def test_neftune_noise_magnitude_and_training_mode_only():
    module = nn.Embedding(20, 8)
    pert = mat.NEFTune(module, alpha=5.0, seed=2)
    tokens = torch.tensor([[1, 2, 3, 4, 5]])
    clean = module(tokens).detach()
    with pert.armed():
        noisy = module(tokens).detach()
        module.eval()
        in_eval = module(tokens).detach()
        module.train()
    bound = 5.0 / math.sqrt(5 * 8)  # alpha / sqrt(L * d)
    np.testing.assert_allclose((noisy - clean).numpy(), bound * uniform(2, (1, 5, 8)), rtol=1e-5)
    assert torch.equal(in_eval, clean)


def test_neftune_relative_noise_scales_with_the_output():
    module = nn.Linear(4, 4, bias=False)
    pert = mat.NEFTune(module, alpha=1.0, radius="relative", seed=0)
    x = torch.ones(2, 3, 4)
    with pert.armed():
        noise = (module(x) - module.weight.new_zeros(1)).detach() - x @ module.weight.T.detach()
    r = l2_rows((x @ module.weight.T).detach().numpy())
    np.testing.assert_allclose(noise.numpy(), uniform(0, (2, 3, 4)) / np.sqrt(12) * r, rtol=1e-4)


# -- the trainer's schedules, rebuilt by hand ------------------------------------------------


class Classifier(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.emb = nn.Embedding(30, 8)
        self.head = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 3))

    def logits_from(self, h):
        return self.head(h).mean(dim=1)

    def forward(self, tokens):
        return self.logits_from(self.emb(tokens))


DATA = (torch.randint(0, 30, (4, 5), generator=torch.Generator().manual_seed(1)),)
LABELS = torch.tensor([0, 1, 2, 1])


def counted(model, calls):
    def closure():
        calls.append(1)
        logits = model(DATA[0])
        return F.cross_entropy(logits, LABELS), logits

    return closure


def param_grads(model):
    return [p.grad.clone() for p in model.parameters()]


def by_hand(model, objective):
    """Gradients of objective(model) w.r.t. the parameters, on a fresh zero_grad."""
    model.zero_grad()
    objective().backward()
    out = param_grads(model)
    model.zero_grad()
    return out


def summed_symmetric_kl(logits, target):
    """KL(p || q) + KL(q || p) summed over rows, written out (not mat.symmetric_kl)."""
    p, q = F.log_softmax(logits, -1), F.log_softmax(target, -1)
    return (p.exp() * (p - q) + q.exp() * (q - p)).sum()


def test_smart_schedule_gradients_and_delta_by_hand():
    model = Classifier()
    pert = mat.SMART(model.emb, norm_p="l2", eps=0.5, weight=2.0, seed=4)
    trainer = mat.AdversarialTrainer({"emb": pert})
    calls = []
    stats = trainer.step(counted(model, calls))
    got, used = param_grads(model), pert.delta.clone()
    assert len(calls) == 3 and stats.passes == 3  # clean, one probe, final
    # The delta: the start, one normalised step on the symmetric KL to the detached clean
    # logits (summed over the batch's rows as mt-dnn's stable_kl(..., reduce=False) is), the
    # sum normalised to eps = 0.5 per token.
    h = model.emb(DATA[0]).detach()
    clean = model.logits_from(h).detach()
    start = torch.as_tensor(normal(4, (4, 5, 8)) * 1e-5, dtype=torch.float32).requires_grad_()
    (g,) = torch.autograd.grad(summed_symmetric_kl(model.logits_from(h + start), clean), start)
    g = g.double().numpy()
    unit = g / np.sqrt((g**2).sum(-1, keepdims=True))  # SMART's Algorithm 1: g / ||g||, per token
    x = start.detach().numpy() + 1e-3 * unit
    expected = 0.5 * x / (np.sqrt((x**2).sum(-1, keepdims=True)) + 1e-6)
    np.testing.assert_allclose(used.numpy(), expected, rtol=1e-4, atol=1e-8)

    # The parameters: clean loss + 2 * symmetric KL at that delta, one objective.
    def objective():
        logits = model(DATA[0])
        adv = model.logits_from(model.emb(DATA[0]) + used)
        return F.cross_entropy(logits, LABELS) + 2.0 * mat.symmetric_kl(adv, logits)

    for a, b in zip(got, by_hand(model, objective)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    with torch.no_grad():
        clean_loss = float(F.cross_entropy(model(DATA[0]), LABELS))
    assert stats.clean_loss == pytest.approx(clean_loss)


def test_r3f_schedule_sends_the_kl_through_both_predictions():
    model = Classifier()
    pert = mat.R3F(model.emb, eps=0.1, weight=0.7, seed=9)
    calls = []
    stats = mat.AdversarialTrainer({"emb": pert}).step(counted(model, calls))
    got = param_grads(model)
    assert len(calls) == 2 and stats.passes == 2
    noise = torch.as_tensor(uniform(9, (4, 5, 8)) * 0.1, dtype=torch.float32)

    def objective(detach):
        logits = model(DATA[0])
        h = model.emb(DATA[0])
        noised = model.logits_from((h.detach() if detach else h) + noise)
        return F.cross_entropy(logits, LABELS) + 0.7 * mat.symmetric_kl(
            noised, logits, detach_target=False
        )

    # fairseq's: the noised copy starts from the detached embeddings, so the KL reaches the
    # embedding table only through the clean prediction.
    for a, b in zip(got, by_hand(model, lambda: objective(detach=True))):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    emb_grad = got[0]
    model.zero_grad()
    pert.remove()
    pert = mat.R3F(model.emb, eps=0.1, weight=0.7, seed=9, detach=False)
    mat.AdversarialTrainer({"emb": pert}).step(counted(model, []))
    kept = param_grads(model)
    for a, b in zip(kept, by_hand(model, lambda: objective(detach=False))):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    assert not torch.allclose(kept[0], emb_grad)  # detach=False: the site's table learns more


def test_neftune_schedule_is_one_noised_pass():
    model = Classifier()
    pert = mat.NEFTune(model.emb, alpha=3.0, seed=1)
    calls = []
    stats = mat.AdversarialTrainer({"emb": pert}).step(counted(model, calls))
    assert len(calls) == 1 and stats.clean_loss is None and stats.passes == 1
    got = param_grads(model)
    noise = torch.as_tensor(uniform(1, (4, 5, 8)) * 3.0 / math.sqrt(40), dtype=torch.float32)

    def objective():
        return F.cross_entropy(model.logits_from(model.emb(DATA[0]) + noise), LABELS)

    for a, b in zip(got, by_hand(model, objective)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_freelb_schedule_averages_k_perturbed_passes():
    model = Classifier()
    pert = mat.FreeLB(model.emb, adv_lr=0.3, init_mag=0.5, seed=6)
    deltas = []
    original = pert._added

    def spy(y):  # record what each pass added
        out = original(y)
        deltas.append(out.detach().clone())
        return out

    pert._added = spy
    calls = []
    stats = mat.AdversarialTrainer({"emb": pert}, steps=3).step(counted(model, calls))
    got = param_grads(model)
    assert len(calls) == 3 and stats.clean_loss is None
    assert not torch.equal(deltas[0], torch.zeros_like(deltas[0]))  # pass 0 is not clean

    def objective():
        h = model.emb(DATA[0])
        return sum(F.cross_entropy(model.logits_from(h + d), LABELS) for d in deltas) / 3

    for a, b in zip(got, by_hand(model, objective)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_a_non_finite_smart_probe_drops_the_term_as_mt_dnn_does():
    model = Classifier()
    pert = mat.SMART(model.emb, seed=0)
    trainer = mat.AdversarialTrainer({"emb": pert})
    calls = []
    scaler = torch.amp.GradScaler("cpu", init_scale=float("inf"))  # scaled gradients overflow
    trainer.scaler = scaler
    stats = trainer.step(counted(model, calls))
    assert stats.skipped == {"emb": 1} and stats.kl is None and len(calls) == 2


# -- the registry and the trainer's checks ---------------------------------------------------


def test_every_built_in_is_created_by_name_and_steps_a_model():
    names = ["fgm", "freelb", "moment", "neftune", "pgd", "r3f", "random", "smart"]
    assert [n for n in mat.list_perturbations() if n in names] == names
    for name in names:
        model = Classifier()
        pert = mat.create_perturbation(name, model.emb, seed=1, site="emb")
        assert pert.name == "emb" and isinstance(pert, mat.Perturbation)
        stats = mat.AdversarialTrainer(pert).step(counted(model, []))
        assert math.isfinite(stats.adv_loss)
        assert all(p.grad is not None for p in model.parameters())
        pert.remove()
    assert mat.create_perturbation("random", Identity()).config.direction == "random"


def test_registry_errors_name_the_method_and_what_is_valid():
    with pytest.raises(KeyError, match=r"Unknown perturbation 'freelbb'\. Did you mean: freelb\?"):
        mat.create_perturbation("freelbb", Identity())
    with pytest.raises(TypeError, match="unknown option.*adv_rate.*valid: adv_lr"):
        mat.create_perturbation("freelb", Identity(), adv_rate=0.1)
    with pytest.raises(TypeError, match="sets direction='random' itself"):
        mat.create_perturbation("random", Identity(), direction="moment")
    with pytest.raises(ValueError, match="FreeLB config: unknown norm 'l3'; valid: l2, linf"):
        mat.FreeLB(Identity(), norm="l3")
    with pytest.raises(ValueError, match="radius 'relative' needs norm 'l2'"):
        mat.PGDConfig(norm="linf", radius="relative")
    with pytest.raises(ValueError, match="registered already"):
        mat.register_perturbation("pgd", mat.PGD)


def test_register_perturbation_adds_a_method_for_this_process():
    class Halving(mat.PGD):
        method = "halving-test"

    mat.register_perturbation("halving-test", Halving, description="a test method")
    try:
        pert = mat.create_perturbation("halving-test", Identity(), eps=0.2)
        assert isinstance(pert, Halving) and "halving-test" in mat.list_perturbations()
        assert mat.get_method("halving-test").source == "register_perturbation"
    finally:
        mat.unregister_perturbation("halving-test")
    assert "halving-test" not in mat.list_perturbations()
    with pytest.raises(KeyError, match="not added by register_perturbation"):
        mat.unregister_perturbation("pgd")


def test_trainer_refuses_mixed_schedules_and_misplaced_options():
    model = Classifier()
    other = nn.Embedding(30, 8)
    with pytest.raises(ValueError, match=r"differ in schedules: a \(smart: smart\), b \(pgd: asc"):
        mat.AdversarialTrainer({"a": mat.SMART(model.emb), "b": mat.PGD(other)})
    with pytest.raises(ValueError, match="steps not an option of the 'smart' .*ascent_steps"):
        mat.AdversarialTrainer({"a": mat.SMART(model.emb)}, steps=3)
    with pytest.raises(ValueError, match="kl_weight not an option of the 'r3f' schedule"):
        mat.AdversarialTrainer({"a": mat.R3F(other)}, kl_weight=1.0)
    with pytest.raises(ValueError, match="clean_weight not an option of the 'noise' schedule"):
        mat.AdversarialTrainer({"a": mat.NEFTune(other)}, clean_weight=2.0)
    with pytest.raises(ValueError, match="differ in default steps"):
        mat.AdversarialTrainer({"a": mat.FGM(model.emb), "b": mat.PGD(other)})
    with pytest.raises(ValueError, match="clean_weight weighs a clean pass 0"):
        mat.AdversarialTrainer({"a": mat.FreeLB(other)}, clean_weight=2.0)
    with pytest.raises(TypeError, match=r"must return \(loss, logits\)"):
        mat.AdversarialTrainer({"a": mat.R3F(other)}).step(lambda: model(DATA[0]).sum())


def test_state_dict_round_trip_for_every_method():
    for name in mat.list_perturbations():
        a = mat.create_perturbation(name, nn.Linear(4, 4), seed=3)
        b = mat.create_perturbation(name, nn.Linear(4, 4), seed=99)
        x = torch.zeros(2, 3, 4)
        with a.armed():  # every method's output keeps the graph (R3F's detach included)
            (a.module(x) * torch.as_tensor(GRADS[0])).sum().backward()
        a.update()
        b.load_state_dict(a.state_dict())
        assert b.t == a.t and b.generator.get_state().equal(a.generator.get_state())
        # R3F and NEFTune draw their noise afresh each pass: no delta to carry; the others do
        assert (a.delta is None) == (name in ("r3f", "neftune")), name
        if a.delta is not None:
            assert a.delta.abs().sum() > 0 and torch.equal(a.delta, b.delta), name


# -- the anchors' behaviour where we once drifted --------------------------------------------


def test_fgm_moves_delta_by_eps_whatever_eps_is():
    for eps in (0.5, 2.0, 7.0):
        module = Identity()
        (delta,) = feed(mat.create_perturbation("fgm", module, eps=eps), module, GRADS[:1])
        assert np.sqrt((delta**2).sum(axis=(1, 2))) == pytest.approx([eps, eps], rel=1e-5)


def test_what_the_hook_added_is_nothing_on_padded_positions_for_every_method():
    mask = torch.tensor([[1, 1, 0], [1, 0, 0]], dtype=torch.bool)
    for name in mat.list_perturbations():
        module = Identity()
        pert = mat.create_perturbation(name, module, seed=2)
        pert.set_mask(mask)
        x = torch.randn(2, 3, 4)
        with pert.armed():
            out = module(x)
        assert torch.equal(out[~mask], x[~mask]), name  # padding untouched...
        assert torch.count_nonzero(pert.pass_delta[~mask]) == 0, name  # ...and reported so
        torch.testing.assert_close(pert.pass_delta, out.detach() - x)


def fitted_classifier(seed=0):
    """A sequence classifier trained until it is confident: the KL's curvature at the clean
    point is then tiny, which is where an unnormalised probe step cannot move delta."""
    torch.manual_seed(seed)
    emb = nn.Embedding(100, 16)
    head = nn.Sequential(nn.Flatten(), nn.Linear(10 * 16, 32), nn.Tanh(), nn.Linear(32, 2))
    x = torch.randint(0, 100, (128, 10))
    labels = (x == 7).any(1).long()
    opt = torch.optim.Adam([*emb.parameters(), *head.parameters()], 1e-2)
    for _ in range(100):
        opt.zero_grad()
        F.cross_entropy(head(emb(x)), labels).backward()
        opt.step()
    opt.zero_grad()
    return emb, head, x, labels


def smart_start_and_final(emb, head, x, labels, **config):
    pert = mat.SMART(emb, seed=1, granularity="sample", norm_p="l2", **config)
    starts = []
    init = pert._init_delta
    pert._init_delta = lambda y: (lambda d: starts.append(d.clone()) or d)(init(y))

    def closure():
        logits = head(emb(x))
        return F.cross_entropy(logits, labels), logits

    mat.AdversarialTrainer({"emb": pert}).step(closure)
    pert.remove()
    return starts[0].flatten(1), pert.delta.flatten(1)


@pytest.mark.parametrize("radius", ["absolute", "relative"])
def test_smarts_probe_moves_delta_away_from_its_random_start(radius):
    emb, head, x, labels = fitted_classifier()
    start, final = smart_start_and_final(emb, head, x, labels, eps=0.05, radius=radius)
    assert F.cosine_similarity(start, final, dim=1).mean() < 0.5  # measured 0.14-0.27
    # mt-dnn's raw step (delta + step_size * g) stays on the start, even at 10^4 its step.
    start, final = smart_start_and_final(
        emb, head, x, labels, eps=0.05, radius=radius, raw_step=True, step_size=10.0
    )
    assert F.cosine_similarity(start, final, dim=1).min() > 0.99


def test_smarts_relative_probe_finds_the_same_direction_at_any_embedding_scale():
    emb, head, x, labels = fitted_classifier()
    # In float64: a confident sample's KL gradient at the 1e-5 start is below float32's
    # resolution, and its direction would be rounding noise at either scale.
    emb, head = emb.double(), head.double()
    start, final = smart_start_and_final(emb, head, x, labels, eps=0.05, radius="relative")
    with torch.no_grad():  # the same function of the input, its embeddings 10x as large
        emb.weight.mul_(10.0)
        head[1].weight.div_(10.0)
    start10, final10 = smart_start_and_final(emb, head, x, labels, eps=0.05, radius="relative")
    torch.testing.assert_close(start10, 10 * start, rtol=1e-4, atol=1e-9)
    assert F.cosine_similarity(final10, final, dim=1).min() > 0.999  # the same direction,
    # 10x as long (to 1%: mt-dnn's guard, 1e-6 added to the norm, is absolute; it shows where a
    # saturated sample's gradient is exactly 0 and delta keeps its 1e-5 r start).
    torch.testing.assert_close(final10.norm(dim=1), 10 * final.norm(dim=1), rtol=1e-2, atol=0)


# -- what a review found ---------------------------------------------------------------------


def test_smarts_probe_under_a_loss_scaler_steps_as_without_one():
    # mt-dnn's raw step at a size where the gradient's magnitude shows: a wrong unscaling of
    # the summed probe (the loss scale, the rows) would move delta differently.
    emb, head, x, labels = fitted_classifier()
    config = dict(eps=0.05, radius="relative", raw_step=True, step_size=1e5)
    start, plain = smart_start_and_final(emb, head, x, labels, **config)
    assert F.cosine_similarity(start, plain, dim=1).mean() < 0.99  # the gradient counts
    pert = mat.SMART(emb, seed=1, granularity="sample", norm_p="l2", **config)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**16)

    def closure():
        logits = head(emb(x))
        return F.cross_entropy(logits, labels), logits

    mat.AdversarialTrainer({"emb": pert}, scaler=scaler).step(closure)
    pert.remove()
    torch.testing.assert_close(pert.delta.flatten(1), plain, rtol=1e-3, atol=1e-6)


def test_a_plugin_on_an_equal_schedule_shares_a_trainer_and_neutral_weights_are_accepted():
    class Mine(mat.PGD):
        method = "mine"
        schedule = mat.Ascent()  # equal to mat.ASCENT, not the same object

    model = Classifier()
    trainer = mat.AdversarialTrainer({"a": Mine(model.emb), "b": mat.PGD(nn.Embedding(30, 8))})
    assert trainer.schedule.name == "ascent"
    # A shared option table: clean_weight 1 and kl_weight 0 ask nothing of any schedule.
    for name in ("neftune", "smart", "r3f"):
        pert = mat.create_perturbation(name, nn.Linear(4, 4))
        mat.AdversarialTrainer({"x": pert}, clean_weight=1.0, kl_weight=0.0)


def test_a_state_missing_a_config_field_is_refused_naming_the_method_and_the_field():
    # No missing field is read as its default, not even where this site's value is the default
    # (pgd's eps here): the code that saved the state may not have done what the default does.
    cases = (
        ("smart", ("raw_step",), "SMART state lacks config field(s) raw_step; ", "SMARTConfig"),
        ("r3f", ("size", "detach"), "R3F state lacks config field(s) detach, size; ", "R3FConfig"),
        ("pgd", ("eps",), "PGD state lacks config field(s) eps; ", "PGDConfig"),
    )
    for name, fields, lacks, config in cases:
        state = mat.create_perturbation(name, nn.Linear(4, 4), seed=3).state_dict()
        for field in fields:
            del state["config"][field]
        fresh = mat.create_perturbation(name, nn.Linear(4, 4), site="emb", seed=9)
        before = fresh.generator.get_state()
        with pytest.raises(ValueError) as err:
            fresh.load_state_dict(state)
        want = f"site 'emb': the saved {lacks}a state holds every field of {config}"
        assert str(err.value) == want
        assert fresh.generator.get_state().equal(before)  # nothing of it was loaded


def test_a_universal_relative_delta_survives_an_all_padded_batch():
    module = Identity()
    pert = mat.MomentPerturbation(module, eps=0.5, granularity="universal", radius="relative")
    trainer = mat.AdversarialTrainer({"u": pert}, mode="free")
    x = torch.randn(2, 3, 4, requires_grad=True)
    for mask in (torch.ones(2, 3), torch.zeros(2, 3), torch.ones(2, 3)):
        stats = trainer.step(lambda: module(x).pow(2).sum(), masks={"u": mask})
        assert torch.isfinite(pert.delta).all() and np.isfinite(stats.delta_norm_relative["u"])


def test_budget_is_refused_where_an_option_beside_it_would_unmake_it():
    with pytest.raises(ValueError, match="size='entry' sizes each entry"):
        mat.create_perturbation("r3f", nn.Linear(2, 2), budget=0.1, size="entry")
    with pytest.raises(ValueError, match="max_norm=0 leaves it unbounded"):
        mat.create_perturbation("freelb", nn.Linear(2, 2), budget=0.1, max_norm=0.0)
