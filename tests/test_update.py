"""The MAT update against numbers computed by hand and by a plain-Python second route."""

import math

import pytest
import torch
from torch import nn

import mat


def reference_steps(grads, eps, step_size=1.0, lr=1.0, betas=(0.9, 0.999), eps_div=1e-8):
    """The paper's update for one group (a flat list), in plain Python floats."""
    rho1, rho2 = betas
    n = len(grads[0])
    delta, m, v = [0.0] * n, [0.0] * n, [0.0] * n
    history = []
    for t, g in enumerate(grads, start=1):
        m = [rho1 * a + (1 - rho1) * b for a, b in zip(m, g)]
        v = [rho2 * a + (1 - rho2) * b * b for a, b in zip(v, g)]
        m_hat = [a / (1 - rho1**t) for a in m]
        v_hat = [a / (1 - rho2**t) for a in v]
        d = [lr * a / math.sqrt(b + eps_div) for a, b in zip(m_hat, v_hat)]
        d_norm = math.sqrt(sum(x * x for x in d))
        delta = [a + step_size * b / d_norm for a, b in zip(delta, d)]
        norm = math.sqrt(sum(x * x for x in delta))
        delta = [a * min(1.0, eps / norm) for a in delta]
        history.append((list(delta), list(m), list(v)))
    return history


class Linear(nn.Module):
    """A module whose output's gradient we choose: loss = sum(output * target_grad)."""

    def forward(self, x):
        return x * 1.0


def run_site(grads, granularity="sample", **kwargs):
    """Feed chosen gradients through a real hook: loss = <output, g>, so d loss / d delta = g."""
    module = Linear()
    pert = mat.MomentPerturbation(module, granularity=granularity, **kwargs)
    deltas = []
    for g in grads:
        g = torch.tensor(g)
        with pert.armed():
            (module(torch.zeros_like(g)) * g).sum().backward()
        assert pert.update()
        deltas.append(pert.delta.clone())
    return pert, deltas


def test_two_steps_by_hand():
    # Step 1, g = (3, 4): m = (0.3, 0.4), v = (0.009, 0.016); m_hat = (3, 4), v_hat = (9, 16);
    # D = (1, 1) to 1e-9; unit step (0.70711, 0.70711); projected onto eps = 0.5: 0.35355 each.
    # Step 2, g = (-1, 2): m = (0.17, 0.56), v = (0.009991, 0.019984); m_hat = m / 0.19,
    # v_hat = v / 0.001999; D = (0.400219, 0.932180), |D| = 1.014463; delta + D/|D| =
    # (0.748066, 1.272444), norm 1.476048, times 0.5 / 1.476048 = (0.253401, 0.431030).
    pert, deltas = run_site([[[3.0, 4.0]], [[-1.0, 2.0]]], eps=0.5)
    assert deltas[0][0].tolist() == pytest.approx([0.353553, 0.353553], abs=1e-6)
    assert deltas[1][0].tolist() == pytest.approx([0.253401, 0.431030], abs=1e-6)
    # The raw moments are kept, never overwritten by their bias-corrected values.
    assert pert.m[0].tolist() == pytest.approx([0.17, 0.56], abs=1e-7)
    assert pert.v[0].tolist() == pytest.approx([0.009991, 0.019984], rel=1e-6)
    assert pert.t == 2


def test_several_steps_match_the_reference_per_sample():
    torch.manual_seed(0)
    grads = torch.randn(5, 2, 3, 4)  # 5 steps, batch of 2, (3, 4) per sample
    _, deltas = run_site(grads.tolist(), eps=1.3, step_size=0.7)
    for b in range(2):  # each sample is its own group: own norm, own projection
        expected = reference_steps([g[b].flatten().tolist() for g in grads], eps=1.3, step_size=0.7)
        for t in range(5):
            assert deltas[t][b].flatten().tolist() == pytest.approx(expected[t][0], abs=1e-5)


def test_several_steps_match_the_reference_universal():
    torch.manual_seed(1)
    grads = torch.randn(4, 2, 3, 5)  # outputs (B=2, L=3, D=5); one delta of shape (5,)
    _, deltas = run_site(grads.tolist(), granularity="universal", eps=2.0, step_size=0.8)
    # Broadcasting sums the output gradient over batch and positions.
    expected = reference_steps([g.sum(dim=(0, 1)).tolist() for g in grads], eps=2.0, step_size=0.8)
    for t in range(4):
        assert deltas[t].shape == (5,)
        assert deltas[t].tolist() == pytest.approx(expected[t][0], abs=1e-5)


def test_token_granularity_normalises_each_position():
    torch.manual_seed(2)
    grads = torch.randn(3, 2, 4, 3)
    _, deltas = run_site(grads.tolist(), granularity="token", eps=0.4, step_size=1.0)
    for b in range(2):
        for pos in range(4):
            expected = reference_steps([g[b, pos].tolist() for g in grads], eps=0.4)
            assert deltas[-1][b, pos].tolist() == pytest.approx(expected[-1][0], abs=1e-5)


def test_samples_of_very_different_gradient_size_take_equal_steps():
    grads = [[[1e-6, 0.0], [0.0, 1e3]]]
    _, deltas = run_site(grads, eps=10.0, step_size=0.25)
    assert deltas[0].norm(dim=1).tolist() == pytest.approx([0.25, 0.25], abs=1e-6)


def test_eta_cancels_under_the_normalisation():
    grads = torch.randn(3, 2, 6, generator=torch.Generator().manual_seed(3)).tolist()
    _, a = run_site(grads, eps=0.9, lr=1.0)
    _, b = run_site(grads, eps=0.9, lr=250.0)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


def test_padding_gets_no_perturbation_and_no_share_of_the_norm():
    module = Linear()
    pert = mat.MomentPerturbation(module, eps=0.5)
    mask = torch.tensor([[1, 1, 0]])
    pert.set_mask(mask)
    with pert.armed():
        out = module(torch.zeros(1, 3, 2))
        (out * torch.tensor([3.0, 4.0])).sum().backward()
    pert.update()
    assert pert.delta[0, 2].tolist() == [0.0, 0.0]
    # Two real positions share the unit step, then the ball: each is (0.25, 0.25) * 0.5 / 0.5.
    assert pert.delta.norm().item() == pytest.approx(0.5, abs=1e-6)
    assert pert.delta[0, :2].flatten().tolist() == pytest.approx([0.25] * 4, abs=1e-6)


def run_site_on(x, grads, granularity="sample", mask=None, **kwargs):
    """`run_site` with a chosen clean output x (the relative radius reads its norm)."""
    module = Linear()
    pert = mat.MomentPerturbation(module, granularity=granularity, **kwargs)
    pert.set_mask(mask)
    deltas = []
    for g in grads:
        with pert.armed():
            (module(x) * g).sum().backward()
        assert pert.update()
        deltas.append(pert.delta.clone())
    return deltas


def test_a_relative_radius_is_the_reference_with_eps_and_step_times_the_output_norm():
    """Per sample: the plain-Python route with alpha and eps multiplied by ||y_b||_F."""
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 3, 4, generator=gen) * torch.tensor([0.5, 20.0])[:, None, None]
    grads = torch.randn(4, 2, 3, 4, generator=gen)
    deltas = run_site_on(x, grads, eps=0.2, step_size=0.05, radius="relative")
    for b in range(2):
        r = float(x[b].norm())
        flat = [g[b].flatten().tolist() for g in grads]
        expected = reference_steps(flat, eps=0.2 * r, step_size=0.05 * r)
        for t in range(4):
            assert deltas[t][b].flatten().tolist() == pytest.approx(expected[t][0], rel=1e-4)
    assert float(deltas[-1][1].norm() / x[1].norm()) <= 0.2 + 1e-6  # within 20% of ||y_b||


def test_a_relative_radius_per_token_and_universal():
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(2, 3, 4, generator=gen) * torch.arange(1.0, 4.0)[None, :, None]
    grads = torch.randn(3, 2, 3, 4, generator=gen)
    token = run_site_on(x, grads, granularity="token", eps=0.3, step_size=0.1, radius="relative")
    for b in range(2):
        for pos in range(3):
            r = float(x[b, pos].norm())
            flat = [g[b, pos].tolist() for g in grads]
            expected = reference_steps(flat, eps=0.3 * r, step_size=0.1 * r)
            assert token[-1][b, pos].tolist() == pytest.approx(expected[-1][0], rel=1e-4)
    # universal: one (4,) delta; r is the mean norm of a position, padding left out
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]])
    uni = run_site_on(
        x, grads, granularity="universal", mask=mask, eps=0.3, step_size=0.1, radius="relative"
    )
    r = float(x.norm(dim=-1)[mask.bool()].mean())
    summed = [(g * mask[:, :, None]).sum(dim=(0, 1)).tolist() for g in grads]
    expected = reference_steps(summed, eps=0.3 * r, step_size=0.1 * r)
    assert uni[-1].tolist() == pytest.approx(expected[-1][0], rel=1e-4)


def test_a_model_cannot_outgrow_a_relative_radius():
    """Scaling the embeddings by 10 scales a relative delta by 10 (the same perturbation, in
    proportion); an absolute delta stays as it was, so it shrinks to a tenth in proportion."""
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(2, 5, 3, generator=gen)
    grads = torch.randn(3, 2, 5, 3, generator=gen)
    small = run_site_on(x, grads, eps=0.5, step_size=0.2, radius="relative")[-1]
    big = run_site_on(10 * x, grads, eps=0.5, step_size=0.2, radius="relative")[-1]
    torch.testing.assert_close(big, 10 * small, rtol=1e-5, atol=1e-6)
    plain = run_site_on(x, grads, eps=0.5, step_size=0.2)[-1]
    torch.testing.assert_close(run_site_on(10 * x, grads, eps=0.5, step_size=0.2)[-1], plain)
    with pytest.raises(ValueError, match="unknown radius 'proportional'; valid: absolute"):
        mat.MomentConfig(radius="proportional")


def test_the_random_direction_control_keeps_the_norms_and_nothing_else():
    """direction="random": per sample, delta has the moment update's norm after every update,
    a direction unrelated to the gradient's, no perturbation on padding, the same draws for the
    same seed."""
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(3, 4, 6, generator=gen)
    grads = torch.randn(3, 3, 4, 6, generator=gen)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]])
    kw = dict(eps=0.4, step_size=0.3, mask=mask)
    moment = run_site_on(x, grads, **kw)
    random = run_site_on(x, grads, direction="random", seed=3, **kw)
    again = run_site_on(x, grads, direction="random", seed=3, **kw)
    for m, r, a in zip(moment, random, again):
        torch.testing.assert_close(r.flatten(1).norm(dim=1), m.flatten(1).norm(dim=1))
        torch.testing.assert_close(r, a)
    cosine = torch.nn.functional.cosine_similarity(moment[-1].flatten(1), random[-1].flatten(1))
    assert cosine.abs().max() < 0.6  # 24 (or fewer) dimensions: the moment one is not found
    assert random[-1][1, 2:].abs().sum() == 0 and random[-1][2, 3].abs().sum() == 0
