"""The Questioner: its decisions, supervised pretraining, rewards and a critic that learns."""

import numpy as np
import pytest
import torch

from benchmarks.tasks.base import VectorEnv
from policies.config import QuestionerConfig
from policies.data import CHOICES, Vocab
from policies.online import EpisodeRecord
from policies.questioner import (
    AskAll,
    AskAppearance,
    LearnedQuestioner,
    NeverAsk,
    QuestionerNet,
    first_object,
    instruction_ids,
    pretrain,
)
from policies.rl import decision_rewards, discounted, train_rl

CONFIG = QuestionerConfig(embed=8, hidden=16, pretrain_epochs=30, pretrain_lr=1e-2)


def test_simple_questioners_ask_what_they_say():
    objects = ("ball", "box", "door", "key")
    texts = ["open the door", "put the ball next to the key", "turn around"]
    assert NeverAsk().questions(texts, None, 0) == [[], [], []]
    assert AskAll(objects).questions(texts, None, 0) == [
        [("location", "door"), ("appearance", "door"), ("direction", None)],
        [("location", "ball"), ("appearance", "ball"), ("direction", None)],
        [("direction", None)],
    ]
    assert AskAll(objects).questions(texts, None, 5) == [[], [], []]
    assert AskAppearance(objects).questions(texts, None, 0) == [
        [("appearance", "door")],
        [("appearance", "ball")],
        [],
    ]
    assert first_object("Pick up the KEY.", objects) == "key"


def test_scoring_a_decision_is_its_log_probability():
    torch.manual_seed(0)
    net = QuestionerNet(10, 6, 4, CONFIG)
    ids, mask = torch.tensor([[2, 3, 0], [4, 0, 0]]), torch.tensor([[1, 1, 0], [1, 0, 0]]).bool()
    frame = torch.randn(2, 6)
    d = net(ids, mask, frame, choice=torch.tensor([2, 3]), noun=torch.tensor([1, 2]))
    # Second route: the two heads' log-softmax, picked by hand; direction (3) has no noun term.
    scored = net(ids, mask, frame, choice=torch.tensor([2, 2]), noun=torch.tensor([1, 1]))
    free = net(ids, mask, frame, choice=torch.tensor([3, 3]), noun=torch.tensor([0, 0]))
    assert torch.allclose(d.log_prob[0], scored.log_prob[0])
    assert torch.allclose(d.log_prob[1], free.log_prob[1])
    # The choice part alone: log p(direction) does not depend on the noun passed.
    other = net(ids, mask, frame, choice=torch.tensor([3, 3]), noun=torch.tensor([3, 3]))
    assert torch.equal(free.log_prob, other.log_prob)
    # Padding after an instruction's last word changes nothing (packed LSTM, masked attention).
    longer = net(
        torch.tensor([[2, 3, 0, 0], [4, 0, 0, 0]]),
        torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0]]).bool(),
        frame,
        choice=torch.tensor([2, 3]),
        noun=torch.tensor([1, 2]),
    )
    assert torch.allclose(longer.log_prob, d.log_prob, atol=1e-6)


def test_pretraining_learns_the_necessary_question_labels(tiny_demos):
    _, train, _, _ = tiny_demos
    vocab = Vocab.build(d.instruction for d in train)
    frames = torch.from_numpy(
        np.stack([d.frames[0] for d in train]).reshape(len(train), -1)[:, :64]
    )
    frames = frames.float() / 255
    torch.manual_seed(0)
    net = QuestionerNet(len(vocab), frames.shape[1], 4, CONFIG)
    history = pretrain(net, vocab, train, frames, CONFIG, batch_size=8)
    assert history[-1] < 0.5 * history[0]
    ids, mask = instruction_ids(vocab, [d.instruction for d in train])
    d = net.eval()(ids, mask, frames, greedy=True)
    labels = torch.tensor([x.question[0] for x in train])
    majority = max(float((labels == c).float().mean()) for c in range(len(CHOICES)))
    accuracy = float((d.choice == labels).float().mean())
    assert accuracy > majority and accuracy >= 0.8


def test_rewards_follow_dialfred():
    config = QuestionerConfig()
    # Decisions at steps 0 and 5 of a 12-step failure: an invalid question, then none.
    record = EpisodeRecord(0, False, 12, 3, [(0, "location", "key", False)])
    r = decision_rewards(record, [0, 5], config)
    assert r == pytest.approx([-0.1 - 0.05, -0.07])
    # Two valid questions at step 0, success after 3 steps.
    record = EpisodeRecord(
        0, True, 3, 0, [(0, "appearance", "ball", True), (0, "direction", None, True)]
    )
    assert decision_rewards(record, [0], config) == pytest.approx([-0.05 * 2 - 0.03 + 1.0])
    assert discounted([0.0, 0.0, 1.0], 0.9) == pytest.approx([0.81, 0.9, 1.0])


def test_actor_critic_trains_the_critic(make_performer, tiny_demos):
    task, _, _, test = tiny_demos
    performer, _, _ = make_performer("dialmat-no-mat")
    frame_dim = sum(performer.featurizer.frame_dims(performer.spec.frame_shape).values())
    config = QuestionerConfig(embed=8, hidden=16, rl_episodes=48, rl_batch=4, rl_lr=1e-2, seed=1)
    torch.manual_seed(0)
    net = QuestionerNet(len(performer.spec.vocab), frame_dim, len(task.objects), config)
    value_before = net.value_head.weight.detach().clone()
    venv = VectorEnv(lambda: task.make_env(max_steps=30), 4)
    history = train_rl(
        net,
        performer.spec.vocab,
        performer,
        venv,
        test,
        [e.subgoal.instruction for e in test],
        config,
        progress=False,
    )
    critic = [h["critic_loss"] for h in history]
    assert len(critic) == 12
    # The critic is trained: its head moved (the reference's V, cut out of the graph, never
    # does), its loss fell, and its estimate closed in on the returns it saw.
    assert not torch.equal(net.value_head.weight, value_before)
    assert np.mean(critic[-3:]) < 0.5 * critic[0]
    gap = [abs(h["mean_value"] - h["mean_return"]) for h in history]
    assert np.mean(gap[-3:]) < 0.5 * gap[0]
    assert all(np.isfinite(h["actor_loss"]) for h in history)


def test_a_sampling_questioner_keeps_its_decisions_for_training():
    torch.manual_seed(0)
    vocab = Vocab.build(["go to the ball"])
    net = QuestionerNet(len(vocab), 4, 2, CONFIG).train()
    asker = LearnedQuestioner(net, vocab, ("ball", "box"), sample=True, generator=torch.Generator())
    asker.questions(["go to the ball"] * 3, torch.zeros(3, 4), 0, [0, 2, 5])
    assert asker.questions(["go to the ball"], torch.zeros(1, 4), 3) == [[]]  # not a turn to ask
    ((step, slots, decision),) = asker.trace
    assert step == 0 and slots == [0, 2, 5] and decision.log_prob.requires_grad
