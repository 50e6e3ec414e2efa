"""The variant registry, training (determinism, NaN handling) and batched online episodes,
with what they encode once and reuse."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from benchmarks.tasks.base import VectorEnv
from policies import hookimpl, variants
from policies.config import TrainConfig
from policies.online import TextMemo, _frame_features, run_episodes
from policies.questioner import AskAll, LearnedQuestioner, NeverAsk, QuestionerNet
from policies.train import NonFiniteLossError, _generator, train_performer

ONE_EPOCH = TrainConfig(epochs=1, batch_size=4, checkpoint_every=1000)


def _params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_the_paper_rows_and_ablations_are_registered():
    names = [info.name for info in variants.variant_infos()]
    for name in (
        "baseline",
        "dialmat-no-mat",
        "dialmat-clip-text",
        "dialmat-mat-action",
        "dialmat-mat-text",
        "dialmat-mat-image",
        "dialmat",
    ):
        assert name in names
    base = variants.make_config("baseline")
    assert (base.text, base.image, base.mat.sites) == (("words",), ("resnet",), ())
    clip = variants.make_config("dialmat-clip-text")
    assert clip.text == ("clip-text",) and clip.mat.sites == ("txt", "ans", "img", "act")
    assert variants.make_config("dialmat-mat-action").mat.sites == ("act",)
    assert variants.make_config("dialmat-no-mat").image == ("clip-image", "resnet")


@pytest.mark.parametrize("name", [info.name for info in variants.variant_infos()])
def test_every_variant_builds_trains_and_acts(name, make_performer, tiny_demos, tmp_path):
    task, train, valid, test = tiny_demos
    performer, tables, vtables = make_performer(name)
    before = _params(performer.model)
    one_batch = train[: ONE_EPOCH.batch_size]  # an epoch of one batch, then its validation
    state = train_performer(
        performer, ONE_EPOCH, one_batch, tables, valid, vtables, tmp_path, progress=False
    )
    assert state.step == 1
    after = performer.model.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before), "no weight moved"
    venv = VectorEnv(task.make_env, 1)
    (record,) = run_episodes(performer, venv, test[:1], [test[0].subgoal.instruction], NeverAsk())
    assert record.steps >= 1 and record.asked == []


@pytest.mark.parametrize(
    "variant", ["dialmat", "dialmat-freelb", "dialmat-smart", "dialmat-r3f", "dialmat-neftune"]
)
def test_mat_sites_make_the_training_step_differ(variant, make_performer, tiny_demos, tmp_path):
    # Same seed, same batch: with a method on, the update is not the clean one.
    _, train, valid, _ = tiny_demos
    runs = {}
    for name in (variant, "dialmat-no-mat"):
        performer, tables, vtables = make_performer(
            name, dropout=0.0, attention_dropout=0.0, input_dropout=0.0
        )
        one_batch = train[: ONE_EPOCH.batch_size]
        train_performer(
            performer, ONE_EPOCH, one_batch, tables, valid, vtables, tmp_path / name, False
        )
        runs[name] = performer.model.state_dict()
    assert any(not torch.equal(runs[variant][k], runs["dialmat-no-mat"][k]) for k in runs[variant])


def test_a_third_party_variant_registers_and_bad_overrides_are_named(register_plugin):
    class Plugin:
        @hookimpl
        def register_policies(self, register):
            register("mine", {"mat.sites": ("img",), "d_model": 32}, description="ours")

    register_plugin(Plugin(), "my-variants")
    info = variants.variant_info("mine")
    assert info.plugin == "my-variants" and info.label is None and info.paper is None
    from benchmarks.config import resolve

    config = resolve("tiny", "mine").policy  # over the preset's policy (tiny: 2 heads)
    assert (config.mat.sites, config.d_model, config.mat.img.eps) == (("img",), 32, 1.0)

    class Broken:
        @hookimpl
        def register_policies(self, register):
            register("broken", {"no_such_field": 1})

    register_plugin(Broken(), "broken-variants")
    with pytest.warns(UserWarning, match="broken-variants.*no_such_field.*skipped"):
        assert "broken" not in [v.name for v in variants.variant_infos()]


def test_an_unknown_variant_lists_the_known_ones():
    with pytest.raises(variants.UnknownVariantError) as err:
        variants.make_config("dialmatt")
    assert "Did you mean: dialmat" in str(err.value) and "baseline" in str(err.value)


def test_training_is_bit_identical_for_the_same_seed(make_performer, tiny_demos, tmp_path):
    _, train, valid, _ = tiny_demos
    results = []
    for i in range(2):
        performer, tables, vtables = make_performer("dialmat", seed=3)
        config = dataclasses.replace(ONE_EPOCH, epochs=2, seed=3)
        state = train_performer(
            performer, config, train, tables, valid, vtables, tmp_path / str(i), False
        )
        results.append((performer.model.state_dict(), state.history))
    (a, ha), (b, hb) = results
    assert ha == hb
    assert all(torch.equal(a[k], b[k]) for k in a)


class PoisonedTables:
    """A feature source whose frames for some demos are NaN (as a corrupted cache would be)."""

    def __init__(self, tables, bad):
        self.tables, self.bad = tables, set(bad)

    def text(self, strings):
        return self.tables.text(strings)

    def frames(self, i):
        out = self.tables.frames(i)
        if i in self.bad:
            out = {k: np.full_like(v, np.nan) for k, v in out.items()}
        return out


@pytest.mark.parametrize("variant", ["dialmat-no-mat", "dialmat"])
def test_a_nan_batch_is_skipped_and_recorded(variant, make_performer, tiny_demos, tmp_path):
    """With MAT too: its trainer refuses the NaN loss before a backward, and the batch is
    skipped as a plain run's is, not the run stopped."""
    _, train, valid, _ = tiny_demos
    performer, tables, vtables = make_performer(variant)
    size = len(train) // 10  # ten batches or more: one skipped is within MAX_SKIPPED
    config = dataclasses.replace(ONE_EPOCH, batch_size=size)
    poisoned = PoisonedTables(tables, {0})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a skip is counted, not printed
        state = train_performer(performer, config, train, poisoned, valid, vtables, tmp_path, False)
    assert state.step >= 10 and len(state.skipped) == 1 and state.skipped[0]["epoch"] == 0
    assert state.history[0]["skipped"] == 1
    assert all(torch.isfinite(p).all() for p in performer.model.parameters())


def test_nan_everywhere_stops_training_with_a_clear_error(make_performer, tiny_demos, tmp_path):
    _, train, valid, _ = tiny_demos
    performer, tables, vtables = make_performer("dialmat-no-mat")
    poisoned = PoisonedTables(tables, range(len(train)))
    config = dataclasses.replace(ONE_EPOCH, epochs=20)
    with pytest.raises(NonFiniteLossError, match="non-finite"):
        train_performer(performer, config, train, poisoned, valid, vtables, tmp_path, False)


def test_a_short_run_that_skips_too_much_fails_and_fails_again_when_resumed(
    make_performer, tiny_demos, tmp_path
):
    """4 updates, 3 skipped: fewer than the 10 that stop a run early, but 75% > MAX_SKIPPED,
    so the run fails at its end instead of passing for trained; its resume fails the same."""
    _, train, valid, _ = tiny_demos
    performer, tables, vtables = make_performer("dialmat-no-mat")
    config = dataclasses.replace(ONE_EPOCH, batch_size=-(-len(train) // 4))
    order = torch.randperm(len(train), generator=_generator(config.seed, 0, -1)).tolist()
    poisoned = PoisonedTables(tables, order[config.batch_size :])  # every batch but the first
    for _ in range(2):
        with pytest.raises(NonFiniteLossError, match=r"3 of 4 updates .*more than 10%"):
            train_performer(performer, config, train, poisoned, valid, vtables, tmp_path, False)


def _records(performer, task, episodes, questioner, envs):
    venv = VectorEnv(task.make_env, envs)
    texts = [e.subgoal.instruction for e in episodes]
    return [
        (r.index, r.success, r.steps, r.fails, r.asked)
        for r in run_episodes(performer, venv, episodes, texts, questioner)
    ]


@pytest.mark.parametrize("asker", ["never", "all", "learned"])
def test_batched_episodes_equal_one_at_a_time(asker, make_performer, tiny_demos):
    # Padding, finished environments and re-running the history after an answer must not
    # change anyone's actions: 4 environments at once give what 1 at a time gives.
    task, train, _, test = tiny_demos
    performer, _, _ = make_performer("dialmat")
    with torch.no_grad():  # decisive logits: batch-size rounding (~1e-7) cannot flip an argmax
        performer.model.action_head.weight.mul_(100)
    if asker == "never":
        q = NeverAsk()
    elif asker == "all":
        q = AskAll(task.objects)
    else:
        torch.manual_seed(0)
        frame_dim = sum(performer.featurizer.frame_dims(performer.spec.frame_shape).values())
        net = QuestionerNet(len(performer.spec.vocab), frame_dim, len(task.objects), _qconfig())
        with torch.no_grad():  # make it ask location questions, about whichever noun
            net.choice_head.bias.copy_(torch.tensor([0.0, 9.0, 0.0, 0.0]))
        q = LearnedQuestioner(net.eval(), performer.spec.vocab, task.objects, ask_every=2)
    episodes = test[:6]
    single = _records(performer, task, episodes, q, 1)
    batched = _records(performer, task, episodes, q, 4)
    assert single == batched
    if asker == "all":
        assert all(len(asked) >= 1 for *_, asked in single)


def _qconfig():
    from policies.config import QuestionerConfig

    return QuestionerConfig(embed=8, hidden=16)


class LoggingVectorEnv(VectorEnv):
    """A real VectorEnv that remembers, per env, each action and whether it failed."""

    def __init__(self, make_env, n):
        super().__init__(make_env, n)
        self.log = [[] for _ in range(n)]

    def step(self, actions):
        frames, done, results = super().step(actions)
        for i, r in enumerate(results):
            if r is not None:
                self.log[i].append((int(actions[i]), r.failed))
        return frames, done, results


@pytest.mark.parametrize("repeat_failed", [False, True])
def test_a_failed_action_is_not_repeated_at_once(repeat_failed, make_performer, tiny_demos):
    task, _, _, test = tiny_demos
    performer, _, _ = make_performer("dialmat-no-mat", seed=1)
    venv = LoggingVectorEnv(task.make_env, 1)
    repeats = 0
    for episode in test:
        venv.log = [[]]
        run_episodes(
            performer,
            venv,
            [episode],
            [episode.subgoal.instruction],
            NeverAsk(),
            repeat_failed=repeat_failed,
        )
        log = venv.log[0]
        repeats += sum(a == b and failed for (a, failed), (b, _) in zip(log, log[1:]))
    if repeat_failed:
        assert repeats > 0  # an untrained greedy policy does loop on a failure
    else:
        assert repeats == 0


def test_pooled_answers_train_and_are_read_online(make_performer, tiny_demos, tmp_path):
    task, train, valid, test = tiny_demos
    performer, tables, vtables = make_performer("dialmat", answers="pooled")
    train_performer(performer, ONE_EPOCH, train[:4], tables, valid, vtables, tmp_path, False)
    venv = VectorEnv(task.make_env, 2)
    texts = [e.subgoal.instruction for e in test[:2]]
    records = run_episodes(performer, venv, test[:2], texts, AskAll(task.objects))
    assert all(len(r.asked) >= 1 for r in records)


@pytest.mark.parametrize("variant", ["dialmat", "baseline"])  # encoders' tokens; word ids
def test_the_text_memo_gives_what_the_featurizer_gives(variant, make_performer):
    performer, _, _ = make_performer(variant)
    featurizer = performer.featurizer
    memo = TextMemo(featurizer)
    calls = [
        ["go to the red ball", "open the door"],
        ["open the door", "", "pick up the purple key, please"],  # one known, two new
        ["go to the red ball", "go to the red ball"],  # all known, a shorter batch
    ]
    for strings in calls:
        got, want = memo.text(strings), featurizer.text(strings)
        assert got.keys() == want.keys() == set(performer.spec.config.text)
        for role, (tokens, mask, pooled) in want.items():
            g_tokens, g_mask, g_pooled = got[role]
            assert torch.equal(g_mask, mask)  # trimmed to the longest string asked, as live
            torch.testing.assert_close(g_tokens[mask], tokens[mask], atol=1e-5, rtol=0)
            assert not g_tokens[~mask].any()  # zeros under the padding
            if pooled is None:
                assert g_pooled is None
            else:
                torch.testing.assert_close(g_pooled, pooled, atol=1e-5, rtol=0)
    assert len(memo.rows) == 4  # each distinct string encoded once


def test_a_frame_its_episode_showed_before_keeps_its_features(make_performer):
    performer, _, _ = make_performer("dialmat")
    featurizer = performer.featurizer
    a, b, c, d = np.random.default_rng(0).integers(0, 256, (4, 56, 56, 3), dtype=np.uint8)
    seen, history, live = [{}, {}, {}], [], [0, 1, 2]
    first = _frame_features(featurizer, np.stack([a, b, c]), live, seen, history)
    history.append((first, None, None))
    # episode 0 shows a again (a failed action), 1 a new frame, 2 one only episode 1 showed
    view = np.stack([a, d, b])
    feats = _frame_features(featurizer, view, live, seen, history)
    want = featurizer.frame_features(view)
    for role, vectors in want.items():
        torch.testing.assert_close(feats[role], vectors, atol=1e-5, rtol=0)
        assert torch.equal(feats[role][0], first[role][0])  # copied, not encoded again
    assert [len(s) for s in seen] == [1, 2, 2]  # another episode's frame is its own new one


def test_each_method_gets_its_own_passes_unless_mat_steps_says(make_performer):
    from policies.train import make_mat

    expected = {"dialmat": 3, "dialmat-freelb": 3, "dialmat-fgm": 2}
    for variant, steps in expected.items():
        performer, _, _ = make_performer(variant)
        sites, adversary = make_mat(performer.model, performer.spec, seed=0)
        assert adversary.steps == steps, variant
        for site in sites.values():
            site.remove()
    performer, _, _ = make_performer("dialmat", mat={"method": "fgm"})
    sites, adversary = make_mat(performer.model, performer.spec, seed=0)
    assert type(sites["txt"]).__name__ == "FGM" and adversary.steps == 2  # FGM's own K
    for site in sites.values():
        site.remove()
    performer, _, _ = make_performer("dialmat-smart", mat={"options": {"ascent_steps": 2}})
    sites, adversary = make_mat(performer.model, performer.spec, seed=0)
    assert adversary.schedule.name == "smart" and adversary.schedule.probes == 2
    assert adversary.steps is None
