"""Packed rows (several sequences to a row): every per-sample group is a sequence's.

The numbers are by hand (a row of lengths 3 and 5), by Hugging Face's own NEFTune hook run on
each sequence alone, and by the same sequences as padded rows of their own.
"""

import math

import pytest
import torch
from torch import nn
from torch.nn import functional as F

import mat
from mat.packing import layout

POSITIONS = torch.tensor([[0, 1, 2, 0, 1, 2, 3, 4]])  # sequences of lengths 3 and 5
A, B = slice(0, 3), slice(3, 8)  # where they sit in the row


def noise_of(pert, module, x, positions):
    """What the armed hook adds to module(x) on packed rows (module in training mode)."""
    pert.set_positions(positions)
    with pert.armed():
        noisy = module(x)
    pert.set_positions(None)
    return (noisy - module(x)).detach()


# -- the layout ------------------------------------------------------------------------------


def test_layout_unpacks_each_sequence_into_a_row_of_its_own_and_packs_it_back():
    lay = layout(torch.tensor([[0, 1, 2, 0, 1], [0, 1, 2, 3, 9]]))  # 9: a jump starts one
    assert lay.lengths.tolist() == [3, 2, 4, 1] and lay.longest == 4
    x = torch.arange(10.0).reshape(2, 5, 1)
    assert lay.unpack(x)[..., 0].tolist() == [
        [0, 1, 2, 0],
        [3, 4, 0, 0],
        [5, 6, 7, 8],
        [9, 0, 0, 0],
    ]
    assert lay.mask.sum(dim=1).tolist() == [3, 2, 4, 1]
    assert torch.equal(lay.pack(lay.unpack(x)), x)


def test_padded_positions_belong_to_no_sequence():
    # TRL pads a row with a sequence of its own (0, 1, ...); the mask leaves it out.
    lay = layout(torch.tensor([[0, 1, 2, 0, 1, 0, 1, 2]]), torch.tensor([[1] * 5 + [0] * 3]))
    assert lay.lengths.tolist() == [3, 2]
    packed = lay.pack(torch.ones(2, 3, 1))[0, :, 0]
    assert packed.tolist() == [1, 1, 1, 1, 1, 0, 0, 0]  # padding gets nothing back
    assert layout(torch.tensor([[0, 1]]), torch.tensor([[0, 0]])).sequences == 0


def test_gradients_flow_through_pack_to_the_unpacked_leaf():
    lay = layout(POSITIONS)
    z = torch.zeros(2, 5, 3, requires_grad=True)
    w = torch.randn(1, 8, 3)
    (lay.pack(z) * w).sum().backward()
    assert torch.equal(z.grad[0, :3], w[0, A]) and torch.equal(z.grad[1], w[0, B])
    assert torch.count_nonzero(z.grad[0, 3:]) == 0  # the empty slots of the short sequence


def test_trls_padding_free_collator_gives_one_sequence_per_example():
    sft = pytest.importorskip("trl.trainer.sft_trainer")
    collate = sft.DataCollatorForLanguageModeling(pad_token_id=0, padding_free=True)
    batch = collate([{"input_ids": [1, 2, 3]}, {"input_ids": [4, 5, 6, 7, 8]}, {"input_ids": [9]}])
    # One row of every example end to end, position ids restarting at 0, no attention mask.
    assert batch["input_ids"].shape == (1, 9) and "attention_mask" not in batch
    assert layout(batch["position_ids"]).lengths.tolist() == [3, 5, 1]


# -- NEFTune: L is the sequence's ------------------------------------------------------------


def test_neftunes_magnitude_is_alpha_over_root_l_d_with_each_sequences_own_l():
    d, alpha = 4, 2.0
    emb = nn.Embedding(10, d)
    pert = mat.NEFTune(emb, alpha=alpha, seed=3)
    noise = noise_of(pert, emb, torch.arange(8)[None], POSITIONS)
    # By hand: the site's generator draws U(-1, 1) for the sequences as rows of their own,
    # (2 sequences, 5 positions, d); the first keeps its first 3 positions.
    u = torch.rand(2, 5, d, generator=torch.Generator().manual_seed(3)) * 2 - 1
    torch.testing.assert_close(noise[0, A], u[0, :3] * alpha / math.sqrt(3 * d))
    torch.testing.assert_close(noise[0, B], u[1] * alpha / math.sqrt(5 * d))
    assert noise[0, A].abs().max() <= alpha / math.sqrt(3 * d)
    assert noise[0, A].abs().max() > alpha / math.sqrt(5 * d)  # above the longer one's bound


def test_neftune_matches_transformers_hook_on_each_sequence_alone_not_on_the_row():
    hf = pytest.importorskip("transformers.integrations.neftune")
    d, alpha, seed, lengths = 8, 5.0, 7, (3, 5)
    emb = nn.Embedding(10, d)
    ids = torch.arange(8)[None]
    ours = noise_of(mat.NEFTune(emb, alpha=alpha, seed=seed), emb, ids, POSITIONS)
    clean = emb(ids).detach()
    emb.neftune_noise_alpha = alpha
    handle = emb.register_forward_hook(hf.neftune_post_forward_hook)
    with torch.random.fork_rng():
        for s, where in enumerate((A, B)):
            # The same stream: ours draws each sequence as a row of the longest's length.
            torch.manual_seed(seed)
            torch.rand(s * max(lengths) * d)
            alone = emb(ids[:, where]).detach() - clean[:, where]
            torch.testing.assert_close(ours[:, where], alone)
        # On the packed row transformers takes the row's L, 8: every sequence gets less.
        torch.manual_seed(seed)
        row = emb(ids).detach() - clean
        u = torch.rand(1, 8, d, generator=torch.Generator().manual_seed(seed)) * 2 - 1
        torch.testing.assert_close(row, u * alpha / math.sqrt(8 * d))
    handle.remove()


# -- the ball and the relative radius: per sequence, by hand ---------------------------------


def steps_on_a_packed_row(pert, x, w, steps=2):
    """A trainer step whose loss is sum(w * y) (so the gradient at every position is w)."""
    trainer = mat.AdversarialTrainer({"x": pert}, steps=steps)
    module = pert.module
    stats = trainer.step(lambda: (w * module(x)).sum(), positions={"x": POSITIONS})
    return stats


def test_pgds_relative_ball_is_each_sequences_own_clean_norm():
    torch.manual_seed(0)
    x, w = torch.randn(1, 8, 4), torch.randn(1, 8, 4)
    eps = 0.1
    pert = mat.PGD(nn.Identity(), eps=eps, step_size=0.5, radius="relative")
    stats = steps_on_a_packed_row(pert, x, w)
    added = pert.pass_delta  # one step along w, projected onto eps * r of each sequence
    for where in (A, B):
        r = x[0, where].norm()
        torch.testing.assert_close(added[0, where], eps * r * w[0, where] / w[0, where].norm())
    mean = eps * (x[0, A].norm() + x[0, B].norm()) / 2
    assert stats.delta_norm["x"] == pytest.approx(float(mean), rel=1e-5)
    assert stats.delta_norm_relative["x"] == pytest.approx(eps, rel=1e-5)


def test_mats_first_step_is_alpha_r_per_sequence():
    torch.manual_seed(1)
    x, w = torch.randn(1, 8, 4), torch.randn(1, 8, 4)
    alpha = 0.05
    pert = mat.MomentPerturbation(nn.Identity(), eps=0.1, step_size=alpha, radius="relative")
    stats = steps_on_a_packed_row(pert, x, w)
    # t = 1: m_hat = g, v_hat = g^2, so D = g / sqrt(g^2 + 1e-8), normalised per sequence.
    direction = w / (w.pow(2) + 1e-8).sqrt()
    for where in (A, B):
        d = direction[0, where]
        torch.testing.assert_close(
            pert.pass_delta[0, where], alpha * x[0, where].norm() * d / d.norm()
        )
    assert stats.delta_norm_relative["x"] == pytest.approx(alpha, rel=1e-5)
    assert pert.delta.shape == (2, 5, 4)  # kept as the sequences' rows


def test_freelbs_random_start_is_init_mag_over_root_l_d_per_sequence():
    emb = nn.Embedding(10, 16)
    pert = mat.FreeLB(emb, init_mag=1.0)
    start = noise_of(pert, emb, torch.arange(8)[None], POSITIONS)
    for where, length in ((A, 3), (B, 5)):
        bound = 1.0 / math.sqrt(length * 16)
        assert bound * 0.9 < start[0, where].abs().max() <= bound


# -- packed rows are the same sequences as padded rows ---------------------------------------

SEQS = ([1, 2, 3], [4, 5, 6, 7, 8], [9, 10, 11, 12])
PACKED_IDS = torch.tensor([[1, 2, 3, 4, 5, 6, 7, 8], [9, 10, 11, 12, 0, 0, 0, 0]])
PACKED_POS = torch.tensor([[0, 1, 2, 0, 1, 2, 3, 4], [0, 1, 2, 3, 0, 1, 2, 3]])  # TRL's tail
PACKED_MASK = torch.tensor([[1] * 8, [1] * 4 + [0] * 4])
PADDED_IDS = torch.tensor([s + [0] * (5 - len(s)) for s in SEQS])
PADDED_MASK = torch.tensor([[1] * len(s) + [0] * (5 - len(s)) for s in SEQS])
# (packed row, packed slice) -> (padded row, its real positions), sequence by sequence
WHERE = [
    ((0, A), (0, slice(0, 3))),
    ((0, B), (1, slice(0, 5))),
    ((1, slice(0, 4)), (2, slice(0, 4))),
]


class PerToken(nn.Module):
    """Logits position by position: no sequence sees another, so packing changes nothing."""

    def __init__(self):
        super().__init__()
        self.emb, self.head = nn.Embedding(13, 6), nn.Linear(6, 5)

    def forward(self, ids):
        return self.head(torch.tanh(self.emb(ids)))


def run(method, options, packed):
    torch.manual_seed(0)
    model = PerToken()
    pert = mat.create_perturbation(method, model.emb, seed=5, **options)
    trainer = mat.AdversarialTrainer({"tok": pert})
    ids, mask = (PACKED_IDS, PACKED_MASK) if packed else (PADDED_IDS, PADDED_MASK)
    labels = (ids % 5).masked_fill(mask == 0, -100)

    def closure():
        logits = model(ids)
        loss = F.cross_entropy(logits.flatten(0, 1), labels.flatten(), reduction="sum")
        return (loss, logits) if trainer.needs_logits else loss

    where = {"positions": {"tok": PACKED_POS}} if packed else {}
    stats = trainer.step(closure, masks={"tok": mask}, **where)
    return pert, stats, model


METHODS = (
    [(m, {}) for m in mat.list_perturbations()]
    + [
        (m, {"radius": "relative", "granularity": g})
        for m in ("moment", "random", "pgd", "fgm", "freelb")
        for g in ("sample", "token")
    ]
    + [("moment", {"granularity": "token"}), ("moment", {"init_std": 0.3})]
)


@pytest.mark.parametrize("method, options", METHODS, ids=lambda v: str(v) if v else "")
def test_packed_rows_give_each_sequence_what_it_gets_as_a_padded_row(method, options):
    packed, packed_stats, packed_model = run(method, options, packed=True)
    padded, padded_stats, padded_model = run(method, options, packed=False)
    # The sequences as rows of the longest's length: the same draws, gradients and groups.
    factor = torch.ones(3, 1, 1)
    if method == "neftune":  # the padded rows' L is 5 (padding counted, as HF's); packed, L_s
        factor = (5 / torch.tensor([3.0, 5.0, 4.0])).sqrt().reshape(3, 1, 1)
    assert packed.delta is None or packed.delta.shape == padded.delta.shape == (3, 5, 6)
    if packed.delta is not None:
        torch.testing.assert_close(packed.delta, padded.delta)
    got, want = packed.pass_delta, padded.pass_delta
    for (row, there), (seq, here) in WHERE:
        torch.testing.assert_close(got[row, there], want[seq, here] * factor[seq])
    assert torch.count_nonzero(got[1, 4:]) == 0  # the padding tail gets nothing
    if method != "neftune":
        assert packed_stats.delta_norm["tok"] == pytest.approx(padded_stats.delta_norm["tok"])
    if type(packed).schedule is mat.ASCENT:  # a loss summed over the same positions
        assert packed_stats.losses == pytest.approx(padded_stats.losses)
        torch.testing.assert_close(packed_model.head.weight.grad, padded_model.head.weight.grad)


def universal_step(positions):
    """A universal relative MAT step on PACKED_IDS: its stats and delta."""
    torch.manual_seed(0)
    model = PerToken()
    pert = mat.MomentPerturbation(model.emb, eps=0.5, granularity="universal", radius="relative")
    trainer = mat.AdversarialTrainer({"tok": pert})
    stats = trainer.step(lambda: model(PACKED_IDS).pow(2).sum(), positions={"tok": positions})
    return stats, pert.delta


def test_a_universal_delta_is_the_same_on_packed_and_plain_rows():
    # One vector for every position, r the mean norm of a position: no group is a sequence's.
    packed, packed_delta = universal_step(PACKED_POS)
    plain, plain_delta = universal_step(None)
    torch.testing.assert_close(packed_delta, plain_delta)
    assert packed.delta_norm == pytest.approx(plain.delta_norm)


# -- plain rows again, and refusals ----------------------------------------------------------


def test_the_trainer_sets_positions_for_the_step_only():
    emb = nn.Embedding(10, 4)
    pert = mat.NEFTune(emb, alpha=1.0)
    trainer = mat.AdversarialTrainer({"e": pert})
    ids = torch.arange(8)[None]
    trainer.step(lambda: emb(ids).sum(), positions={"e": POSITIONS})
    assert pert.layout is None and pert.pass_delta.shape == (1, 8, 4)
    noise = noise_of(pert, emb, ids, None)  # plain rows: the row's L, 8
    assert noise.abs().max() <= 1.0 / math.sqrt(8 * 4)


def test_what_cannot_be_packed_is_refused_in_one_line_naming_the_site():
    pert = mat.PGD(nn.Linear(3, 3), name="pooled")
    pert.set_positions(torch.tensor([[0, 1, 0]]))
    with pert.armed(), pytest.raises(ValueError, match="site 'pooled': PGD cannot treat packed"):
        pert.module(torch.randn(1, 3))  # one vector a row: no positions to pack
    pert.set_mask(torch.ones(1, 4))
    with pert.armed(), pytest.raises(ValueError, match=r"padding mask of shape \(1, 4\) does not"):
        pert.module(torch.randn(1, 3, 3))
    with pytest.raises(TypeError, match="position ids must be a \\(B, L\\) integer tensor"):
        pert.set_positions(torch.zeros(1, 3))


def test_r3fs_relative_noise_is_each_sequences_rms():
    torch.manual_seed(2)
    x = torch.randn(1, 8, 16)
    pert = mat.R3F(nn.Identity(), eps=0.5, radius="relative")
    noise = noise_of(pert, pert.module, x, POSITIONS)
    for where, length in ((A, 3), (B, 5)):
        bound = 0.5 * x[0, where].norm() / math.sqrt(length * 16)  # eps times r / sqrt(L_s d)
        assert bound * 0.9 < noise[0, where].abs().max() <= bound
