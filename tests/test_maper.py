"""MAPer: exact causal masks, incremental decoding, the loss, batching, MAT sites, feature tables.

Tiny real models built from configs; expected values come from hand computations or a second
route (a perturbed input, a step-by-step decode, plain log-softmax), never from pasted output.
"""

import copy
import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import mat
from policies.batch import IGNORE, choose_answers, collate
from policies.config import TINY_ENCODERS, PolicyConfig
from policies.data import Demo, Vocab
from policies.features import FeatureTables, Featurizer
from policies.maper import Inputs, MAPer, imitation_loss

LENGTHS = (5, 3)  # episode lengths of the two samples; the second is padded by two steps
T = max(LENGTHS)
B = len(LENGTHS)
ANSWER_SLOTS = ((True, True), (True, False))  # sample 1's second answer slot is padding
NUM_ACTIONS, NUM_OBJECTS, VOCAB = 5, 3, 20
TEXT_DIMS = {"clip-text": 6, "deberta": 5}
FRAME_DIMS = {"clip-image": 7, "resnet": 4}
FRAME_GRIDS = {"clip-image": (3, 2), "resnet": (2, 2)}  # (cells, channels) at each vector's end
TINY = dict(
    d_model=16, heads=2, ff=32, layers=2, dropout=0.0, attention_dropout=0.0, input_dropout=0.0
)
TINY["grid_attention"] = True  # these tests exercise it (the paper's default is off)

KINDS = ("feature", "sequence", "words", "feature-pooled", "sequence-pooled", "words-pooled")
# "-pooled": answers="pooled", one vector per QA statement instead of its tokens


def tiny_config(kind: str, **extra) -> PolicyConfig:
    kind, pooled = kind.removesuffix("-pooled"), kind.endswith("-pooled")
    answers = "pooled" if pooled else "tokens"
    if kind == "words":  # the baseline: trainable word embeddings, ResNet frames
        return PolicyConfig(
            text=("words",), image=("resnet",), words_dim=8, answers=answers, **TINY, **extra
        )
    return PolicyConfig(join=kind, answers=answers, **TINY, **extra)


def tiny_model(kind: str, seed: int = 0, num_objects: int = NUM_OBJECTS, **extra) -> MAPer:
    config = tiny_config(kind, **extra)
    torch.manual_seed(seed)
    return MAPer(
        config,
        {} if kind.startswith("words") else TEXT_DIMS,
        {r: FRAME_DIMS[r] for r in config.image},
        num_actions=NUM_ACTIONS,
        num_objects=num_objects,
        vocab_size=VOCAB if kind.startswith("words") else 0,
        frame_grids={r: FRAME_GRIDS[r] for r in config.image},
    )


def _text(config: PolicyConfig, lengths: list[int], g: torch.Generator) -> dict:
    """Features of len(lengths) strings, each with that many real tokens (more in later roles)."""
    n, out = len(lengths), {}
    for r, role in enumerate(config.text):
        real = [k + r for k in lengths]  # roles tokenise differently: different lengths
        width = max(real) + 1  # at least one padded position in every row
        mask = torch.arange(width)[None] < torch.tensor(real)[:, None]
        if role == "words":
            ids = torch.randint(2, VOCAB, (n, width), generator=g) * mask
            out[role] = (ids, mask, None)
        else:
            d = TEXT_DIMS[role]
            tokens = torch.randn(n, width, d, generator=g)
            out[role] = (tokens, mask, torch.randn(n, d, generator=g))
    return out


def random_inputs(config: PolicyConfig, seed: int = 0, num_objects: int = NUM_OBJECTS) -> Inputs:
    g = torch.Generator().manual_seed(seed)
    frame_mask = torch.arange(T)[None] < torch.tensor(LENGTHS)[:, None]
    prev_actions = torch.randint(0, NUM_ACTIONS, (B, T), generator=g)
    prev_actions[:, 0] = NUM_ACTIONS  # the start token
    prev_objects = torch.randint(0, num_objects + 1, (B, T), generator=g)
    return Inputs(
        text=_text(config, [4, 2], g),
        answers=_text(config, [3, 2, 4, 1], g),  # B * A rows, row-major
        answer_mask=torch.tensor(ANSWER_SLOTS),
        frames={r: torch.randn(B, T, FRAME_DIMS[r], generator=g) for r in config.image},
        frame_mask=frame_mask,
        prev_actions=prev_actions,
        prev_objects=prev_objects,
    )


def clone(inputs: Inputs) -> Inputs:
    return copy.deepcopy(inputs)


def steps_of(inputs: Inputs, a: int, b: int) -> Inputs:
    """Steps a..b-1 of `inputs`: same language, only those frames and previous actions."""
    return dataclasses.replace(
        inputs,
        frames={r: f[:, a:b] for r, f in inputs.frames.items()},
        frame_mask=inputs.frame_mask[:, a:b],
        prev_actions=inputs.prev_actions[:, a:b],
        prev_objects=inputs.prev_objects[:, a:b],
    )


def scramble_text(feats: dict, row: int, real: bool, g: torch.Generator) -> None:
    """Replace row `row`'s real (or only its padded) token features in place; also the pooled
    vector when `real`. Masks stay as they were."""
    for ids_or_tokens, mask, pooled in feats.values():
        where = mask[row] if real else ~mask[row]
        if ids_or_tokens.dtype == torch.long:
            shift = 1 + torch.randint(0, VOCAB - 3, (1,), generator=g)
            fresh = (ids_or_tokens[row] - 2 + shift) % (VOCAB - 2) + 2  # another id, not 0 or 1
            ids_or_tokens[row] = torch.where(where, fresh, ids_or_tokens[row])
        else:
            fresh = 10 * torch.randn(ids_or_tokens[row].shape, generator=g)
            ids_or_tokens[row] = torch.where(where[:, None], fresh, ids_or_tokens[row])
            if real and pooled is not None:
                pooled[row] = torch.randn(pooled[row].shape, generator=g)


def other_ids(x: torch.Tensor, count: int) -> torch.Tensor:
    """A different valid index at every position."""
    return (x + 1) % count


def assert_differs(a: torch.Tensor, b: torch.Tensor) -> None:
    assert (a - b).abs().max() > 1e-4, "expected the logits to change"


# -- 1. exact causal masks ------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_step_t_sees_only_language_and_steps_up_to_t(kind):
    model = tiny_model(kind).eval()
    inputs = random_inputs(model.config)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        act, obj = model(inputs)
        assert act.shape == (B, T, NUM_ACTIONS) and obj.shape == (B, T, NUM_OBJECTS)
        for t in range(T):
            future = clone(inputs)
            for f in future.frames.values():
                f[:, t + 1 :] = 10 * torch.randn(f[:, t + 1 :].shape, generator=g)
            future.prev_actions[:, t + 1 :] = other_ids(
                future.prev_actions[:, t + 1 :], NUM_ACTIONS + 1
            )
            future.prev_objects[:, t + 1 :] = other_ids(
                future.prev_objects[:, t + 1 :], NUM_OBJECTS + 1
            )
            a, o = model(future)
            assert torch.equal(a[:, : t + 1], act[:, : t + 1]), f"a future step leaked into {t}"
            assert torch.equal(o[:, : t + 1], obj[:, : t + 1])

            now = clone(inputs)  # the frame at t itself: step t must see it
            for f in now.frames.values():
                f[:, t] = 10 * torch.randn(f[:, t].shape, generator=g)
            a, o = model(now)
            assert torch.equal(a[:, :t], act[:, :t])
            for i, n in enumerate(LENGTHS):
                if t < n:
                    assert_differs(a[i, t], act[i, t])
                    assert_differs(o[i, t], obj[i, t])

            before = clone(inputs)  # prev_actions[t] is the action *before* step t: seen at t
            before.prev_actions[:, t] = other_ids(before.prev_actions[:, t], NUM_ACTIONS + 1)
            a, _ = model(before)
            assert torch.equal(a[:, :t], act[:, :t])
            for i, n in enumerate(LENGTHS):
                if t < n:
                    assert_differs(a[i, t], act[i, t])


@pytest.mark.parametrize("kind", KINDS)
def test_padding_is_invisible_and_language_is_seen_from_step_0(kind):
    model = tiny_model(kind).eval()
    inputs = random_inputs(model.config)
    g = torch.Generator().manual_seed(2)
    short = LENGTHS[1]
    with torch.no_grad():
        act, obj = model(inputs)

        padded = clone(inputs)  # the short episode's padded steps
        for f in padded.frames.values():
            f[1, short:] = 10 * torch.randn(f[1, short:].shape, generator=g)
        padded.prev_actions[1, short:] = other_ids(padded.prev_actions[1, short:], NUM_ACTIONS + 1)
        padded.prev_objects[1, short:] = other_ids(padded.prev_objects[1, short:], NUM_OBJECTS + 1)
        a, o = model(padded)
        assert torch.equal(a[1, :short], act[1, :short]) and torch.equal(a[0], act[0])
        assert torch.equal(o[1, :short], obj[1, :short]) and torch.equal(o[0], obj[0])

        pad_tokens = clone(inputs)  # padded instruction tokens of sample 1
        scramble_text(pad_tokens.text, 1, real=False, g=g)
        assert torch.equal(model(pad_tokens)[0], act)

        pad_answer = clone(inputs)  # padded tokens of sample 1's real answer (row 2)
        scramble_text(pad_answer.answers, 2, real=False, g=g)
        assert torch.equal(model(pad_answer)[0], act)

        pad_slot = clone(inputs)  # sample 1's unused answer slot (row 3), all of it
        scramble_text(pad_slot.answers, 3, real=True, g=g)
        scramble_text(pad_slot.answers, 3, real=False, g=g)
        assert torch.equal(model(pad_slot)[0], act)

        instruction = clone(inputs)  # sample 0's instruction: seen from step 0, by sample 0 only
        scramble_text(instruction.text, 0, real=True, g=g)
        a, o = model(instruction)
        assert_differs(a[0, 0], act[0, 0])
        assert_differs(o[0, 0], obj[0, 0])
        assert torch.equal(a[1], act[1])

        answer = clone(inputs)  # sample 1's real answer (row 2)
        scramble_text(answer.answers, 2, real=True, g=g)
        a, _ = model(answer)
        assert_differs(a[1, 0], act[1, 0])
        assert torch.equal(a[0], act[0])


def _alone(inputs: Inputs, i: int) -> Inputs:
    """Sample i as a batch of its own: its rows only, every padding cut to its own lengths."""
    slots = inputs.answer_mask.shape[1]
    used = int(inputs.answer_mask[i].sum())  # the real slots come first
    n = int(inputs.frame_mask[i].sum())

    def trim(feats: dict, rows: list[int]) -> dict:
        out = {}
        for role, (x, mask, pooled) in feats.items():
            width = int(mask[rows].sum(1).max())
            out[role] = (
                x[rows, :width],
                mask[rows, :width],
                None if pooled is None else pooled[rows],
            )
        return out

    return Inputs(
        text=trim(inputs.text, [i]),
        answers=trim(inputs.answers, list(range(i * slots, i * slots + max(used, 1)))),
        answer_mask=inputs.answer_mask[i : i + 1, : max(used, 1)],
        frames={r: f[i : i + 1, :n] for r, f in inputs.frames.items()},
        frame_mask=inputs.frame_mask[i : i + 1, :n],
        prev_actions=inputs.prev_actions[i : i + 1, :n],
        prev_objects=inputs.prev_objects[i : i + 1, :n],
    )


@pytest.mark.parametrize("kind", KINDS)
def test_a_sample_gets_the_same_outputs_alone_as_in_a_batch(kind):
    """What a sample is padded to depends on the batch (or the DDP shard) it lands in; its
    outputs must not: token answers are padded per slot, and a later answer's positions must not
    move with that padding."""
    model = tiny_model(kind).eval()
    inputs = random_inputs(model.config)
    with torch.no_grad():
        act, obj = model(inputs)
        for i, n in enumerate(LENGTHS):
            a, o = model(_alone(inputs, i))
            assert torch.allclose(a[0], act[i, :n], atol=1e-5), i
            assert torch.allclose(o[0], obj[i, :n], atol=1e-5), i


def test_feature_join_uses_every_text_encoder():
    """[h_ctxt; h_deb]: the earlier encoder enters through its sentence vector."""
    model = tiny_model("feature").eval()
    inputs = random_inputs(model.config)
    changed = clone(inputs)
    changed.text["clip-text"][2][0] += 1.0
    with torch.no_grad():
        assert_differs(model(changed)[0][0, 0], model(inputs)[0][0, 0])


def test_grid_attention_equals_attention_over_the_projected_cells():
    """The pooled cells are computed without building (B, T, P, d); the second route builds
    every cell W x_p + b + place_p and attends over them as written."""
    model = tiny_model("feature").eval()
    img = model.img_in
    g = torch.Generator().manual_seed(3)
    for role in img.grids:
        torch.nn.init.normal_(img.places[role], generator=g)  # zero at init: make them count
    frames = {r: torch.randn(B, T, FRAME_DIMS[r], generator=g) for r in img.roles}
    language = torch.randn(B, model.config.d_model, generator=g)
    for role, (p, c) in img.grids.items():
        cells = img.cells[role](frames[role][..., -p * c :].reshape(B, T, p, c))
        cells = cells + img.places[role]
        q = img.query(language)
        scores = torch.einsum("btpd,bd->btp", cells, q) / model.config.d_model**0.5
        expected = torch.einsum("btp,btpd->btd", scores.softmax(-1), cells)
        with torch.no_grad():
            got = img._attend(role, frames[role], language)
        torch.testing.assert_close(got, expected.detach(), rtol=1e-5, atol=1e-6)


# -- 2. incremental decoding ----------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_begin_extend_matches_the_full_forward(kind):
    model = tiny_model(kind).eval()
    inputs = random_inputs(model.config)
    with torch.no_grad():
        full_act, full_obj = model(inputs)

    caches = model.begin(inputs)
    one = [model.extend(caches, steps_of(inputs, t, t + 1), t) for t in range(T)]
    act = torch.cat([a for a, _ in one], 1)
    obj = torch.cat([o for _, o in one], 1)
    assert act.shape == full_act.shape and obj.shape == full_obj.shape
    torch.testing.assert_close(act, full_act, atol=1e-5, rtol=0)
    torch.testing.assert_close(obj, full_obj, atol=1e-5, rtol=0)
    real = inputs.frame_mask
    assert torch.equal(act.argmax(-1)[real], full_act.argmax(-1)[real])
    assert torch.equal(obj.argmax(-1)[real], full_obj.argmax(-1)[real])

    caches = model.begin(inputs)  # two steps in one call, then one at a time
    first, first_obj = model.extend(caches, steps_of(inputs, 0, 2), 0)
    assert first.shape == (B, 2, NUM_ACTIONS)
    rest = [model.extend(caches, steps_of(inputs, t, t + 1), t)[0] for t in range(2, T)]
    torch.testing.assert_close(torch.cat([first, *rest], 1), full_act, atol=1e-5, rtol=0)
    torch.testing.assert_close(first_obj, full_obj[:, :2], atol=1e-5, rtol=0)

    caches = model.begin(inputs)  # step(): the one-step form online inference uses
    stepped = [model.step(caches, steps_of(inputs, t, t + 1), t)[0] for t in range(T)]
    torch.testing.assert_close(torch.stack(stepped, 1), full_act, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="one step"):
        model.step(model.begin(inputs), steps_of(inputs, 0, 2), 0)


# -- 3. the loss ----------------------------------------------------------------------------------


def targets():
    actions = torch.tensor([[0, 3, 1, 4, 2], [2, 2, 0, IGNORE, IGNORE]])
    objects = torch.tensor([[IGNORE, 1, IGNORE, 2, IGNORE], [0, IGNORE, IGNORE, IGNORE, IGNORE]])
    return actions, objects


def hand_terms(logits, targets_):
    """(sum of -log p(target) over the steps with a target, their number), by indexing."""
    logp = F.log_softmax(logits, -1)
    total, n = 0.0, 0
    for i in range(logits.shape[0]):
        for t in range(logits.shape[1]):
            y = int(targets_[i, t])
            if y != IGNORE:
                total -= float(logp[i, t, y])
                n += 1
    return total, n


def loss_of(model, inputs, actions, objects, **options):
    """The training loop's loss of one batch (`policies.train`): the forward, then the
    imitation loss; with the action logits."""
    logits, obj_logits = model(inputs)
    return imitation_loss(logits, obj_logits, actions, objects, **options), logits


def test_loss_is_the_mean_over_real_steps_plus_the_object_term():
    model = tiny_model("feature").eval()
    inputs = random_inputs(model.config)
    actions, objects = targets()
    with torch.no_grad():
        act, obj = model(inputs)
    a_sum, n = hand_terms(act, actions)
    o_sum, m = hand_terms(obj, objects)
    assert (n, m) == (8, 3)  # 5 + 3 real steps; 3 of them interactions

    loss, logits = loss_of(model, inputs, actions, objects)
    assert torch.equal(logits, act)
    assert loss.item() == pytest.approx(a_sum / n + o_sum / m, rel=1e-5)

    loss, _ = loss_of(model, inputs, actions, objects, object_weight=0.5)
    assert loss.item() == pytest.approx(a_sum / n + 0.5 * o_sum / m, rel=1e-5)

    # A DDP rank divides by the whole batch's counts, which it is told.
    loss, _ = loss_of(model, inputs, actions, objects, counts=(20, 7))
    assert loss.item() == pytest.approx(a_sum / 20 + o_sum / 7, rel=1e-5)

    # No interaction step anywhere: no object term (and no 0/0).
    none = torch.full_like(objects, IGNORE)
    loss, _ = loss_of(model, inputs, actions, none)
    assert loss.item() == pytest.approx(a_sum / n, rel=1e-5)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_loss_without_an_object_head():
    model = tiny_model("words", num_objects=0).eval()
    inputs = random_inputs(model.config, num_objects=0)
    actions, _ = targets()
    with torch.no_grad():
        act, obj = model(inputs)
    assert obj is None
    a_sum, n = hand_terms(act, actions)
    loss, _ = loss_of(model, inputs, actions, torch.full_like(actions, IGNORE))
    assert loss.item() == pytest.approx(a_sum / n, rel=1e-5)


# -- 4. collate -----------------------------------------------------------------------------------


def demo(key, instruction, answers, frames, actions, objects):
    return Demo(key, instruction, answers, np.zeros((frames, 4, 4, 3), np.uint8), actions, objects)


def test_collate_by_hand():
    demos = [
        demo("a", "go left", ("ans a1", "ans a2"), 3, (2, 0, 1), (-1, 1, -1)),
        demo("b", "pick it up", ("ans b1",), 2, (1, 3), (0, -1)),
    ]
    seen = []

    def text(strings):  # a featuriser that records what it was asked for
        seen.append(list(strings))
        ids = torch.tensor([[len(s) + 1] for s in strings])
        return {"words": (ids, ids > 0, None)}

    frames = [
        {"resnet": np.arange(12, dtype=np.float32).reshape(3, 4)},
        {"resnet": 100 + np.arange(8, dtype=np.float32).reshape(2, 4)},
    ]
    answers = [d.answers for d in demos]
    inputs, actions, objects = collate(demos, answers, text, frames, num_actions=4, num_objects=2)

    assert seen == [["go left", "pick it up"], ["ans a1", "ans a2", "ans b1", ""]]
    assert inputs.text["words"][0].tolist() == [[8], [11]]
    assert inputs.answers["words"][0].tolist() == [[7], [7], [7], [1]]
    assert inputs.answer_mask.tolist() == [[True, True], [True, False]]
    assert inputs.frame_mask.tolist() == [[True, True, True], [True, True, False]]
    assert actions.tolist() == [[2, 0, 1], [1, 3, -100]]
    assert objects.tolist() == [[-100, 1, -100], [0, -100, -100]]
    # step 0: the start token (4) and "no object" (2); step t: the expert's action t-1
    assert inputs.prev_actions[0].tolist() == [4, 2, 0]
    assert inputs.prev_actions[1, :2].tolist() == [4, 1]
    assert inputs.prev_objects[0].tolist() == [2, 2, 1]
    assert inputs.prev_objects[1, :2].tolist() == [2, 0]
    # a padded step still holds valid embedding indices
    assert 0 <= int(inputs.prev_actions[1, 2]) <= 4 and 0 <= int(inputs.prev_objects[1, 2]) <= 2
    expected = np.zeros((2, 3, 4), np.float32)
    expected[0] = np.arange(12).reshape(3, 4)
    expected[1, :2] = 100 + np.arange(8).reshape(2, 4)
    assert inputs.frames["resnet"].dtype == torch.float32
    assert np.array_equal(inputs.frames["resnet"].numpy(), expected)

    seen.clear()  # only some answers chosen, one sample with none
    inputs, _, _ = collate(demos, [("ans a2",), ()], text, frames, 4, 2)
    assert seen[1] == ["ans a2", ""]
    assert inputs.answer_mask.tolist() == [[True], [False]]

    seen.clear()  # no answers at all: one slot, all padding
    inputs, _, _ = collate(demos, [(), ()], text, frames, 4, 2)
    assert seen[1] == ["", ""]
    assert inputs.answer_mask.tolist() == [[False], [False]]


def test_collated_batch_runs_through_the_baseline():
    vocab = Vocab.build(["go left", "pick it up", "ans"])
    demos = [
        demo("a", "go left", ("ans a",), 3, (2, 0, 1), (-1, 1, -1)),
        demo("b", "pick it up", (), 2, (1, 3), (0, -1)),
    ]
    model = tiny_model("words")
    assert len(vocab) <= VOCAB

    def text(strings):
        ids = [vocab.encode(s) for s in strings]
        out = torch.zeros(len(ids), max(map(len, ids)), dtype=torch.long)
        for i, x in enumerate(ids):
            out[i, : len(x)] = torch.tensor(x)
        return {"words": (out, out != 0, None)}

    g = torch.Generator().manual_seed(0)
    frames = [{"resnet": torch.randn(len(d.actions), 4, generator=g).numpy()} for d in demos]
    answers = [d.answers for d in demos]
    inputs, actions, objects = collate(demos, answers, text, frames, NUM_ACTIONS, NUM_OBJECTS)
    loss, logits = loss_of(model, inputs, actions, objects)
    assert logits.shape == (2, 3, NUM_ACTIONS) and torch.isfinite(loss)


def test_choose_answers_keeps_all_none_or_a_subset_in_order():
    demos = [
        demo("a", "go", ("q1", "q2", "q3"), 1, (0,), (-1,)),
        demo("b", "go", (), 1, (0,), (-1,)),
    ]
    g = torch.Generator().manual_seed(0)
    assert choose_answers(demos, 1.0, g) == [("q1", "q2", "q3"), ()]
    assert choose_answers(demos, 0.0, g) == [(), ()]
    for _ in range(10):
        kept = choose_answers(demos, 0.5, g)[0]
        assert list(kept) == [a for a in ("q1", "q2", "q3") if a in kept]


# -- 5. MAT sites ---------------------------------------------------------------------------------


def first(out):
    return out[0] if isinstance(out, tuple) else out


@pytest.mark.parametrize("kind", KINDS)
def test_every_site_perturbs_in_training_and_not_in_eval(kind):
    model = tiny_model(kind).train()  # dropout is 0: train-mode forwards are deterministic
    inputs = random_inputs(model.config)
    assert set(model.sites()) == {"txt", "ans", "img", "act"}
    with torch.no_grad():
        clean = model(inputs)[0]
    real = inputs.frame_mask
    for name, module in model.sites().items():
        pert = mat.MomentPerturbation(module, eps=1.0, init_std=1.0, name=name)
        with torch.no_grad(), pert.armed():
            perturbed = model(inputs)[0]
            model.eval()
            in_eval = model(inputs)[0]
            model.train()
        assert_differs(perturbed[real], clean[real])
        assert torch.equal(in_eval, model.eval()(inputs)[0])
        model.train()
        pert.remove()
        with torch.no_grad():
            assert torch.equal(model(inputs)[0], clean)


def _capture_shapes(model, inputs):
    shapes, handles = {}, []
    for name, module in model.sites().items():

        def hook(mod, args, out, name=name):
            shapes[name] = tuple(first(out).shape)

        handles.append(module.register_forward_hook(hook))
    with torch.no_grad():
        model(inputs)
    for h in handles:
        h.remove()
    return shapes


@pytest.mark.parametrize("kind", KINDS)
def test_site_masks_fit_the_outputs_and_mark_exactly_what_the_steps_see(kind):
    model = tiny_model(kind).eval()
    inputs = random_inputs(model.config)
    masks = model.site_masks(inputs)
    shapes = _capture_shapes(model, inputs)
    assert set(masks) == set(shapes) == set(model.sites())
    for name, shape in shapes.items():
        assert tuple(masks[name].shape) == shape[:-1], name
        assert masks[name].dtype == torch.bool
    # By hand, from how random_inputs builds the batch.
    steps = [[True] * 5, [True] * 3 + [False] * 2]
    assert masks["img"].tolist() == masks["act"].tolist() == steps
    roles = len(model.config.text)
    # Answers are read token by token like the instruction: rows are the B * A answer slots
    # (3, 2, 4, 1 real tokens in role 0; padded to 5 + r in role r); an unused slot is all False.
    slots = [s for sample in ANSWER_SLOTS for s in sample]
    answer_tokens = zip((3, 2, 4, 1), slots)
    if kind.startswith("sequence"):  # every encoder's tokens in turn; role r: 4 + r, 2 + r
        txt = [
            sum(([True] * (k + r) + [False] * (5 - k) for r in range(roles)), []) for k in (4, 2)
        ]
        ans = [
            sum(([used and j < k + r for j in range(5 + r)] for r in range(roles)), [])
            for k, used in answer_tokens
        ]
    else:  # one encoder's tokens (the last one's)
        r = roles - 1
        txt = [[True] * (k + r) + [False] * (5 - k) for k in (4, 2)]
        ans = [[used and j < k + r for j in range(5 + r)] for k, used in answer_tokens]
    if kind.endswith("-pooled"):  # one token per answer slot (per encoder with sequence)
        per = roles if kind.startswith("sequence") else 1
        ans = [sum(([used] * per for used in sample), []) for sample in ANSWER_SLOTS]
    assert masks["txt"].tolist() == txt
    assert masks["ans"].tolist() == ans

    # And by behaviour: a position is marked real exactly when some real step sees it.
    with torch.no_grad():
        clean = model(inputs)[0]
    real = inputs.frame_mask
    g = torch.Generator().manual_seed(3)
    for name, module in model.sites().items():
        for pos in np.ndindex(*masks[name].shape):

            def hook(mod, args, out, pos=pos):
                y = first(out).clone()
                y[pos] += 10 * torch.randn(y[pos].shape, generator=g)
                return (y, *out[1:]) if isinstance(out, tuple) else y

            handle = module.register_forward_hook(hook)
            with torch.no_grad():
                noisy = model(inputs)[0]
            handle.remove()
            if masks[name][pos]:
                assert_differs(noisy[real], clean[real])
            else:
                assert torch.equal(noisy[real], clean[real]), (name, pos)


def _perts(model, **kwargs):
    return {n: mat.MomentPerturbation(m, name=n, **kwargs) for n, m in model.sites().items()}


@pytest.mark.parametrize("kind", ("feature", "sequence"))
def test_adversarial_step_keeps_padding_unperturbed(kind):
    model = tiny_model(kind).train()
    inputs = random_inputs(model.config)
    actions, objects = targets()
    masks = model.site_masks(inputs)
    perts = _perts(model, eps=0.5, init_std=0.3)
    trainer = mat.AdversarialTrainer(perts, steps=2, mode="ascent")

    def closure():
        return loss_of(model, inputs, actions, objects)[0]

    with torch.no_grad():
        clean_loss = float(closure())
    stats = trainer.step(closure, masks=masks)
    assert stats.passes == 2
    assert stats.clean_loss == pytest.approx(clean_loss, rel=1e-5)
    assert all(np.isfinite(stats.losses))
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads if g is not None)
    assert model.action_head.weight.grad is not None
    for name, pert in perts.items():
        pad = ~masks[name]
        assert pert.delta is not None and tuple(pert.delta.shape[:-1]) == tuple(pad.shape)
        assert torch.count_nonzero(pert.delta[pad]) == 0, name
        if pad.any():
            assert pert.delta[~pad].abs().sum() > 0, name

    model.zero_grad()
    for name, pert in perts.items():  # one ascent step by hand, then what the next pass adds
        pert.reset()
        pert.set_mask(masks[name])
        with pert.armed():
            closure().backward()
        assert pert.update(), name
        assert torch.count_nonzero(pert.delta[~masks[name]]) == 0, name
        assert pert.delta.norm() > 0
        with pert.armed(), torch.no_grad():
            model(inputs)
            assert torch.count_nonzero(pert.pass_delta[~masks[name]]) == 0, name
        pert.set_mask(None)

    # Control: without masks a random start fills the padding too, so the checks above can fail.
    for name, pert in perts.items():
        pert.reset()
        with pert.armed(), torch.no_grad():
            model(inputs)
        if (~masks[name]).any():
            assert torch.count_nonzero(pert.delta[~masks[name]]) > 0, name
        pert.remove()


# -- 6. feature tables ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def featurizer():
    return Featurizer(PolicyConfig(**TINY_ENCODERS), Vocab.build(["unused"]))


@pytest.fixture(scope="module")
def frame_demos():
    rng = np.random.default_rng(0)

    def frames(n):
        return rng.integers(0, 256, (n, 56, 56, 3), dtype=np.uint8)

    return [
        Demo("a", "go to the red ball", ("where is the ball? In the hall.",), frames(3), (0,) * 3,
             (-1,) * 3),
        Demo("b", "open the door", ("what does the door look like? It is blue and tall.",
                                    "which direction should I go? Left."), frames(2), (1, 2),
             (0, -1)),
    ]  # fmt: skip


@pytest.mark.parametrize("cached", (False, True), ids=("live", "cache"))
def test_feature_tables_match_live_features(featurizer, frame_demos, cached, tmp_path):
    config = featurizer.config
    assert config.text == ("clip-text", "deberta") and config.image == ("clip-image", "resnet")
    builds = 2 if cached else 1  # with a cache, the second build reads what the first wrote
    for _ in range(builds):
        tables = FeatureTables(featurizer, frame_demos, cache_dir=tmp_path if cached else None)
        strings = [
            frame_demos[1].answers[1],
            frame_demos[0].instruction,
            "",
            frame_demos[0].instruction,
            frame_demos[0].answers[0],
        ]
        for subset in (strings, strings[1:2], [""]):
            live, table = featurizer.text(subset), tables.text(subset)
            assert set(table) == set(config.text)
            for role in config.text:
                tokens, mask, pooled = table[role]
                l_tokens, l_mask, l_pooled = live[role]
                assert torch.equal(mask, l_mask), role
                assert tokens.shape == l_tokens.shape, role
                torch.testing.assert_close(tokens[mask], l_tokens[l_mask], atol=1e-5, rtol=0)
                torch.testing.assert_close(pooled, l_pooled, atol=1e-5, rtol=0)
        for i, d in enumerate(frame_demos):
            live, table = featurizer.frames(d.frames), tables.frames(i)
            assert set(table) == set(config.image)
            for role in config.image:
                assert table[role].shape == live[role].shape == (len(d.frames), live[role].shape[1])
                np.testing.assert_allclose(table[role], live[role], atol=1e-5, rtol=0)
        first = featurizer.frames(np.stack([d.frames[0] for d in frame_demos]))
        for role, vectors in tables.first_frames().items():  # what the Questioner reads
            np.testing.assert_allclose(vectors, first[role], atol=1e-5, rtol=0)
    if cached:
        assert any(tmp_path.iterdir())  # the cache was written
