"""mat.attack: PGD in embedding space against worst cases known in closed form, the ball per group,
the every-iterate rule, and a model left exactly as it was found."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import mat
from mat.attack import pgd, robust_accuracy


def embedding(rows):
    """An eval-mode nn.Embedding whose table is `rows`: emb(ids) looks the batch up."""
    emb = nn.Embedding(*rows.shape).eval()
    with torch.no_grad():
        emb.weight.copy_(rows)
    return emb


def binary_case(n=48, d=5, seed=3):
    """logits = W x + b over an embedding x: the worst case of a ball is known in closed form.

    Returns (emb, head, ids, labels, margins, d) with margins m_b = (w_y - w_o) . x_b + b_y - b_o
    and d_b = w_y - w_o, the direction that lowers the margin fastest."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g)
    head = nn.Linear(d, 2).eval()
    with torch.no_grad():
        head.weight.copy_(torch.randn(2, d, generator=g))
        head.bias.copy_(torch.randn(2, generator=g) * 0.1)
    labels = torch.randint(0, 2, (n,), generator=g)
    w, b = head.weight.detach(), head.bias.detach()
    sign = (2 * labels - 1).float()[:, None]  # +1: w1 - w0, -1: w0 - w1
    direction = sign * (w[1] - w[0])
    margins = (direction * x).sum(1) + sign[:, 0] * (b[1] - b[0])
    return embedding(x), head, torch.arange(n), labels, margins, direction


def assert_away(values, thresholds, gap=1e-3):
    """The analytic set is only asserted where no sample sits on the boundary."""
    assert float((values - thresholds).abs().min()) > gap


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_pgd_finds_exactly_the_analytic_non_robust_set_of_a_linear_model(norm):
    # Two classes: the margin m = d . x + c, d = w_y - w_o. Over an L2 ball of radius eps the
    # worst delta is -eps d / ||d|| and lowers m by eps ||d||; over an Linf box it is
    # -eps sign(d), lowering m by eps ||d||_1. Robust iff m > that drop.
    emb, head, ids, labels, margins, d = binary_case()
    size = d.norm(dim=1) if norm == "l2" else d.abs().sum(dim=1)
    labels = labels.clone()
    labels[:5] = -100  # these positions do not count
    counted = labels != -100
    radii = [0.0, 0.1, 0.25, 0.5, 1.0]
    result = robust_accuracy(lambda: head(emb(ids)), labels, {"x": emb}, radii, norm=norm, steps=10)
    assert result.radii == tuple(radii)
    assert torch.equal(result.counted, counted)
    for eps, robust, accuracy, loss in zip(radii, result.robust, result.accuracy, result.loss):
        assert_away(margins[counted], eps * size[counted])
        expected = (margins > eps * size) & counted
        assert 0 < int(expected.sum()) < int(counted.sum()), "the radius must split the batch"
        assert robust.dtype == torch.bool and torch.equal(robust, expected), eps
        assert accuracy == pytest.approx(float(expected[counted].float().mean()))
        # cross-entropy of two classes at margin m is log(1 + exp(-m)); the attack's final
        # point sits on the worst case, m - eps * size
        ce = [math.log1p(math.exp(-(m - eps * s))) for m, s in zip(margins[5:], size[5:])]
        assert loss == pytest.approx(sum(ce) / len(ce), rel=1e-5)


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_the_final_delta_is_the_analytic_worst_case(norm):
    emb, head, ids, labels, margins, d = binary_case(n=6)
    result = pgd(lambda: head(emb(ids)), labels, {"x": emb}, eps=0.3, norm=norm)
    worst = -0.3 * (d / d.norm(dim=1, keepdim=True) if norm == "l2" else d.sign())
    torch.testing.assert_close(result.deltas["x"], worst, rtol=0, atol=1e-6)


def test_several_sites_each_get_their_own_ball():
    # logits = W [x1; x2]: each site's ball lowers the margin by eps times the norm of its own
    # part of d, so the drop is eps (||d1|| + ||d2||), not eps ||d||.
    emb, head, ids, labels, margins, d = binary_case(n=40, d=7)
    x = emb.weight.detach()
    first, second = embedding(x[:, :3]), embedding(x[:, 3:])

    def forward():
        return head(torch.cat([first(ids), second(ids)], dim=-1))

    eps = 0.4
    drop = eps * (d[:, :3].norm(dim=1) + d[:, 3:].norm(dim=1))
    assert_away(margins, drop)
    result = pgd(forward, labels, {"a": first, "b": second}, eps=eps)
    expected = margins > drop
    assert 0 < int(expected.sum()) < len(expected)
    assert torch.equal(result.robust, expected)
    for name in ("a", "b"):
        norms = result.deltas[name].norm(dim=1)
        torch.testing.assert_close(norms, torch.full_like(norms, eps))


class TokenModel(nn.Module):
    """Tokens -> per-token logits, non-linear, and a pooled per-sample variant."""

    def __init__(self, vocab=40, dim=6, classes=3):
        super().__init__()
        self.emb = nn.Embedding(vocab, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 16), nn.Tanh(), nn.Linear(16, classes))

    def forward(self, tokens, pooled=False):
        h = self.mlp(self.emb(tokens))
        return h.mean(dim=1) if pooled else h


def token_batch(b=4, length=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 40, (b, length), generator=g), torch.randint(
        0, 3, (b, length), generator=g
    )


@pytest.mark.parametrize("random_start", [False, True])
@pytest.mark.parametrize(
    "norm, granularity", [("l2", "sample"), ("l2", "token"), ("linf", "sample")]
)
def test_the_ball_is_respected_per_group(norm, granularity, random_start):
    torch.manual_seed(0)
    model = TokenModel().eval()
    tokens, labels = token_batch()
    eps = 0.2
    delta = pgd(
        lambda: model(tokens),
        labels,
        {"emb": model.emb},
        eps=eps,
        norm=norm,
        granularity=granularity,
        random_start=random_start,
    ).deltas["emb"]
    assert delta.shape == (4, 5, 6) and delta.dtype == torch.float32
    if norm == "linf":
        sizes = delta.abs()  # per entry
    elif granularity == "sample":
        sizes = delta.pow(2).sum(dim=(1, 2)).sqrt()  # one number per sample
    else:
        sizes = delta.pow(2).sum(dim=2).sqrt()  # one per position
    assert float(sizes.max()) <= eps * (1 + 1e-6)
    assert float(sizes.max()) == pytest.approx(eps, rel=1e-5)  # the attack reaches the surface


def test_relative_radius_is_a_fraction_of_the_clean_norm_and_padding_gets_nothing():
    # Output (B, L, D) summed over all positions, padding too, into a linear head: the gradient
    # is the same at every position, yet only real ones move, so the final delta has norm
    # eps * r_b exactly, r_b the norm of the sample's real positions only.
    rows = torch.tensor(
        [[3.0, 4.0], [1.0, 2.0], [2.0, 0.0], [0.0, 5.0], [9.0, 9.0], [1.0, 1.0]]
    )  # ids 0..5
    tokens = torch.tensor([[0, 1, 4], [2, 3, 5]])
    mask = torch.tensor([[1, 1, 0], [1, 1, 1]])  # position (0, 2) is padding
    r = [math.sqrt(9 + 16 + 1 + 4), math.sqrt(4 + 0 + 25 + 1 + 1)]  # by hand, padding left out
    head = nn.Linear(2, 2).eval()
    labels = torch.tensor([0, 1])
    for scale, random_start in [(1.0, False), (2.0, False), (1.0, True)]:
        emb = embedding(rows * scale)

        def forward(emb=emb):
            return head(emb(tokens).sum(dim=1))

        result = pgd(
            forward,
            labels,
            {"emb": emb},
            eps=0.1,
            radius="relative",
            masks={"emb": mask},
            random_start=random_start,
        )
        delta = result.deltas["emb"]
        assert torch.equal(delta[0, 2], torch.zeros(2))  # padding: no delta at all
        norms = delta.pow(2).sum(dim=(1, 2)).sqrt().tolist()
        assert norms == pytest.approx([0.1 * scale * r[0], 0.1 * scale * r[1]], rel=1e-5)


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_random_start_is_uniform_in_the_ball_and_skips_padding(norm):
    # The logits ignore the perturbation (times 0), so the gradient is zero and the final delta
    # is the random start itself. Each sample has 2 real entries (position 1 is padding), so
    # uniform in an L2 ball of radius 0.5 puts a fraction 0.5^2 = 1/4 of the samples within
    # 0.25 of the centre and gives a mean norm of 0.5 * 2 / 3; uniform in [-0.5, 0.5] per entry
    # gives a mean |entry| of 0.25.
    n = 4000
    emb, head = embedding(torch.ones(2 * n, 2)), nn.Linear(2, 2).eval()
    tokens, mask = torch.arange(2 * n).reshape(n, 2), torch.tensor([[True, False]] * n)
    rng = torch.get_rng_state()
    delta = pgd(
        lambda: head((emb(tokens) * 0).sum(dim=1)),
        torch.zeros(n, dtype=torch.long),
        {"emb": emb},
        eps=0.5,
        norm=norm,
        random_start=True,
        masks={"emb": mask},
        steps=1,
    ).deltas["emb"]
    assert torch.equal(torch.get_rng_state(), rng)  # drawn from the attack's own generator
    assert torch.equal(delta[:, 1], torch.zeros(n, 2))
    if norm == "l2":
        norms = delta[:, 0].norm(dim=1)
        assert float(norms.max()) <= 0.5 * (1 + 1e-6)
        assert float((norms <= 0.25).float().mean()) == pytest.approx(0.25, abs=0.03)
        assert float(norms.mean()) == pytest.approx(1 / 3, abs=0.01)
    else:
        assert float(delta.abs().max()) <= 0.5
        assert float(delta[:, 0].abs().mean()) == pytest.approx(0.25, abs=0.01)


def test_relative_radius_per_token():
    rows = torch.tensor([[3.0, 4.0], [0.0, 0.5]])
    emb, head = embedding(rows), nn.Linear(2, 2).eval()
    result = pgd(
        lambda: head(emb(torch.tensor([[0, 1]]))),
        torch.tensor([[0, 1]]),
        {"emb": emb},
        eps=0.2,
        radius="relative",
        granularity="token",
    )
    norms = result.deltas["emb"][0].norm(dim=1).tolist()
    assert norms == pytest.approx([0.2 * 5.0, 0.2 * 0.5], rel=1e-5)


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(40, 6)
        self.drop = nn.Dropout(0.5)
        self.norm = nn.LayerNorm(6)
        self.head = nn.Linear(6, 3)

    def forward(self, tokens):
        return self.head(self.norm(self.drop(self.emb(tokens))))


def test_the_model_is_left_exactly_as_it_was():
    torch.manual_seed(0)
    model = Net().eval()
    model.head.train()  # a non-site module's flag, whatever it is, survives
    model.norm.weight.requires_grad_(False)
    model.emb.weight.grad = torch.full_like(model.emb.weight, 0.5)  # the caller's accumulation
    model.head.weight.grad = torch.full_like(model.head.weight, -2.0)
    grads = {n: p.grad for n, p in model.named_parameters()}
    tokens, labels = token_batch()
    flags = [m.training for m in model.modules()]
    needs = [p.requires_grad for p in model.parameters()]
    state = {k: v.clone() for k, v in model.state_dict().items()}
    before = model(tokens)
    rng = torch.get_rng_state()

    pgd(lambda: model(tokens), labels, {"emb": model.emb}, eps=0.5, random_start=True, steps=3)

    assert torch.equal(torch.get_rng_state(), rng)
    assert [m.training for m in model.modules()] == flags
    assert [p.requires_grad for p in model.parameters()] == needs
    for name, p in model.named_parameters():
        assert p.grad is grads[name]  # the same tensor (or None), not a fresh one
    assert torch.equal(model.emb.weight.grad, torch.full_like(model.emb.weight, 0.5))
    assert torch.equal(model.head.weight.grad, torch.full_like(model.head.weight, -2.0))
    assert model.head.bias.grad is None and model.norm.bias.grad is None
    for m in model.modules():
        assert not m._forward_hooks and not m._forward_pre_hooks
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert torch.equal(model(tokens), before)  # bit-identical


def test_hooks_are_removed_when_forward_raises():
    model = Net().eval()
    tokens, labels = token_batch()
    calls = []

    def forward():
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("out of memory, say")
        return model(tokens)

    with pytest.raises(RuntimeError, match="out of memory"):
        pgd(forward, labels, {"emb": model.emb}, eps=0.5)
    assert not model.emb._forward_hooks


def test_works_under_no_grad_and_is_deterministic_per_seed():
    torch.manual_seed(0)
    model = Net().eval()
    tokens, labels = token_batch()

    def attack(seed):
        return pgd(
            lambda: model(tokens), labels, {"emb": model.emb}, eps=0.5, random_start=True, seed=seed
        )

    plain = attack(0)
    with torch.no_grad():
        quiet = attack(0)
    assert torch.equal(plain.deltas["emb"], quiet.deltas["emb"])
    assert plain.loss == quiet.loss and torch.equal(plain.robust, quiet.robust)
    assert plain.loss > plain.clean_loss  # it is an ascent
    assert not torch.equal(attack(1).deltas["emb"], plain.deltas["emb"])


class Bump(nn.Module):
    """logits = [0, f(y)] with f(y) = 1 - 10 (y - 1)^2: class 1 wins only for |y - 1| < 0.316."""

    def forward(self, y):
        return torch.cat([torch.zeros_like(y), 1 - 10 * (y - 1) ** 2], dim=-1)


def test_a_position_flipped_by_any_iterate_is_not_robust():
    # Label 0 everywhere. Sample 0 starts at y = 0 (f = -9, right). Its gradient sign is that
    # of f'(y) = -20 (y - 1): at 0 it is +, so an L2 step of 1.2 (a 1-D group: the step is
    # 1.2 * sign) lands on y = 1.2, where f = 0.6 > 0: wrong. There f' = -4, so the next step
    # goes back to 0: right again. With 2 steps the final prediction is right, yet the sample
    # was flipped inside the ball. Sample 1 starts at -1.5 (f = -61.5, a gradient of ~1e-25
    # that still gets a full step): -0.3, then 0.9 projected back onto eps = 2: y = 0.5,
    # f = -1.5, right all along.
    emb, bump = embedding(torch.tensor([[0.0], [-1.5]])), Bump()
    ids, labels = torch.arange(2), torch.tensor([0, 0])
    result = pgd(lambda: bump(emb(ids)), labels, {"y": emb}, eps=2.0, steps=2, step_size=1.2)
    assert result.deltas["y"][:, 0].tolist() == pytest.approx([0.0, 2.0])
    final = bump(emb(ids) + result.deltas["y"])
    assert final.argmax(dim=-1).tolist() == [0, 0]  # the last iterate alone looks robust
    assert result.robust.tolist() == [False, True]
    # Loss at the final point, by hand: log(1 + e^f) at f(0) = -9 and f(0.5) = -1.5.
    expected = (math.log1p(math.exp(-9.0)) + math.log1p(math.exp(-1.5))) / 2
    assert result.loss == pytest.approx(expected, rel=1e-5)


def test_a_generic_loss_is_maximised_and_reported_under_attack():
    # Loss: the negative margin, logit_other - logit_true per sample. Its worst case over an
    # L2 ball is -(m - eps ||d||), the same direction as the cross-entropy's.
    emb, head, ids, labels, margins, d = binary_case(n=10)

    def negative_margin(logits, labels):
        true = logits.gather(-1, labels[:, None])[:, 0]
        return logits.gather(-1, (1 - labels)[:, None])[:, 0] - true

    def forward():
        return head(emb(ids))

    for loss in (negative_margin, lambda z, y: negative_margin(z, y).mean()):
        result = pgd(forward, labels, {"x": emb}, eps=0.3, loss=loss)
        assert result.clean_loss == pytest.approx(float(-margins.mean()), rel=1e-5)
        assert result.loss == pytest.approx(float((0.3 * d.norm(dim=1) - margins).mean()), rel=1e-5)
        assert torch.equal(result.robust, margins > 0.3 * d.norm(dim=1))


def test_coexists_with_a_training_hook_on_the_same_module():
    emb, head, ids, labels, margins, d = binary_case()
    pert = mat.MomentPerturbation(emb, eps=0.3)
    pert.arm()  # armed, but the model is in eval mode: the training hook is a no-op
    result = pgd(lambda: head(emb(ids)), labels, {"x": emb}, eps=0.25)
    assert torch.equal(result.robust, margins > 0.25 * d.norm(dim=1))
    assert len(emb._forward_hooks) == 1  # the training hook, and only it
    pert.disarm()
    emb.train()  # and it still trains: one MAT step, then exactly its delta is added
    with pert.armed():
        F.cross_entropy(head(emb(ids)), labels).backward()
    assert pert.update() and pert.norm() == pytest.approx(0.3, abs=1e-6)
    with pert.armed():
        torch.testing.assert_close((emb(ids) - emb.weight).detach(), pert.delta)
    pert.remove()


def test_deltas_are_float32_under_a_low_precision_model():
    emb, head, ids, labels, margins, d = binary_case(n=8)
    emb, head = emb.to(torch.bfloat16), head.to(torch.bfloat16)
    result = pgd(lambda: head(emb(ids)), labels, {"x": emb}, eps=0.3)
    delta = result.deltas["x"]
    assert delta.dtype == torch.float32 and delta.device == emb.weight.device
    assert delta.norm(dim=1).tolist() == pytest.approx([0.3] * 8, rel=1e-5)


class Ids(nn.Module):
    def forward(self, x):
        return x.argmax(dim=-1)


def bad_calls():
    """(what to change, the error, what it must say) for one attack call."""
    return [
        ({"norm": "l1"}, ValueError, "unknown norm 'l1'; valid: l2, linf"),
        ({"eps": 0.0}, ValueError, "eps must be a number > 0"),
        ({"eps": -1.0}, ValueError, "eps must be a number > 0"),
        ({"steps": 0}, ValueError, "steps must be an int >= 1"),
        ({"steps": 2.5}, ValueError, "steps must be an int >= 1"),
        ({"step_size": 0.0}, ValueError, "step_size must be a number > 0"),
        ({"granularity": "universal"}, ValueError, "granularity 'universal'; valid: sample, token"),
        ({"radius": "rel"}, ValueError, "unknown radius 'rel'; valid: absolute, relative"),
        ({"radius": "relative", "norm": "linf"}, ValueError, "'relative' needs norm 'l2'"),
        ({"labels": torch.tensor([0, 1, 0])}, ValueError, r"labels of shape \(3,\) do not fit"),
        ({"labels": torch.zeros(4)}, TypeError, "labels must be an integer tensor.*float32"),
        ({"labels": torch.ones(4, dtype=torch.bool)}, TypeError, "labels must be an integer"),
        ({"labels": torch.full((4,), -100)}, ValueError, "no position counts"),
        ({"sites": {}}, TypeError, "sites must be a non-empty mapping"),
        ({"sites": "emb"}, TypeError, "sites must be a non-empty mapping"),
        ({"masks": {"other": torch.ones(4)}}, ValueError, "masks for unknown site"),
        ({"masks": {"emb": torch.ones(3)}}, ValueError, r"mask of shape \(3,\) does not fit"),
        ({"masks": {"emb": [1, 1, 1, 1]}}, TypeError, "mask must be a tensor"),
    ]


@pytest.mark.parametrize("change, error, message", bad_calls())
def test_bad_input_gets_one_clear_error(change, error, message):
    emb, head = embedding(torch.eye(4)), nn.Linear(4, 2).eval()
    kwargs = {"labels": torch.tensor([0, 1, 0, 1]), "sites": {"emb": emb}, "eps": 0.1}
    kwargs.update(change)
    with pytest.raises(error, match=message):
        pgd(lambda: head(emb(torch.arange(4))), **kwargs)
    assert not emb._forward_hooks


def test_bad_sites_and_forwards_get_clear_errors():
    emb, head = embedding(torch.eye(4)), nn.Linear(4, 2).eval()
    ids, labels = torch.arange(4), torch.tensor([0, 1, 0, 1])

    def forward():
        return head(emb(ids))

    pert = mat.MomentPerturbation(emb)
    with pytest.raises(TypeError, match="expected an nn.Module .* got MomentPerturbation"):
        pgd(forward, labels, {"emb": pert}, eps=0.1)
    pert.remove()
    with pytest.raises(ValueError, match="'a' and 'b' are the same module"):
        pgd(forward, labels, {"a": emb, "b": emb}, eps=0.1)
    with pytest.raises(
        ValueError, match=r"site 'emb': Embedding is in training mode; call model.eval"
    ):
        pgd(forward, labels, {"emb": emb.train()}, eps=0.1)
    emb.eval()
    block = nn.Sequential(nn.Linear(4, 4), nn.Dropout(0.1)).eval()
    block[1].train()
    with pytest.raises(ValueError, match=r"Sequential has submodules \(1\) in training mode"):
        pgd(lambda: head(block(emb(ids))), labels, {"block": block}, eps=0.1)
    with pytest.raises(ValueError, match="site 'head2': Linear never ran in forward"):
        pgd(forward, labels, {"head2": nn.Linear(4, 2).eval()}, eps=0.1)
    with pytest.raises(ValueError, match="ran twice in one forward"):
        pgd(lambda: head(emb(ids) + emb(ids)), labels, {"emb": emb}, eps=0.1)
    ids_site = Ids().eval()
    with pytest.raises(TypeError, match="site 'ids': Ids returned a torch.int64 tensor"):
        pgd(lambda: head(emb(ids_site(emb(ids)))), labels, {"ids": ids_site}, eps=0.1)
    with pytest.raises(TypeError, match=r"forward\(\) must return the logits"):
        pgd(lambda: (forward(),), labels, {"emb": emb}, eps=0.1)
    with torch.inference_mode(), pytest.raises(RuntimeError, match="outside torch.inference_mode"):
        pgd(forward, labels, {"emb": emb}, eps=0.1)
    with pytest.raises(TypeError, match="pass the radii, not eps="):
        robust_accuracy(forward, labels, {"emb": emb}, [0.1], eps=0.1)
    with pytest.raises(ValueError, match="each radius must be a number >= 0"):
        robust_accuracy(forward, labels, {"emb": emb}, [0.1, -0.1])
    assert not emb._forward_hooks and not head._forward_hooks


def test_model_in_training_mode_beyond_the_sites_is_refused_when_given():
    emb = nn.Embedding(4, 2)
    model = nn.Sequential(emb, nn.Dropout(0.5), nn.Linear(2, 2)).eval()
    model[1].train()  # a dropout above the site, left in training mode
    forward, labels = (lambda: model(torch.arange(4))), torch.tensor([0, 1, 0, 1])
    mat.attack.pgd(forward, labels, {"emb": emb}, eps=0.1)  # the sites alone cannot see it
    with pytest.raises(ValueError, match=r"Sequential has modules in training mode \(1\)"):
        mat.attack.robust_accuracy(forward, labels, {"emb": emb}, [0.0, 0.1], model=model)
