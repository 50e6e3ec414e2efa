"""Actor-critic training of the Questioner against the frozen performer (DialFRED's rewards).

A decision is taken at the subgoal's start and every `ask_every` performer steps. Its reward is
the question's (`reward_valid` / `reward_invalid`, 0 for none), plus `reward_step` for each
performer step until the next decision, plus `reward_success` on the last decision of a
successful episode. Returns are discounted over decisions; the actor follows the advantage
G - V, and the critic V is trained on (G - V)^2 (the reference code cuts V out of the graph, so
its critic never learns).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from encoders.progress import progress_bar
from policies import checkpoint
from policies.config import QuestionerConfig
from policies.data import Vocab
from policies.online import EpisodeRecord, run_episodes
from policies.policy import Performer
from policies.questioner import LearnedQuestioner, QuestionerNet


def decision_rewards(
    record: EpisodeRecord, decision_steps: Sequence[int], config: QuestionerConfig
) -> list[float]:
    """The reward of each of an episode's decisions (taken at `decision_steps`).

    >>> record = EpisodeRecord(0, True, 7, 0, [(0, "appearance", "ball", True)])
    >>> [round(r, 2) for r in decision_rewards(record, [0, 5], QuestionerConfig())]
    [-0.1, 0.98]
    """
    rewards = []
    for j, step in enumerate(decision_steps):
        end = decision_steps[j + 1] if j + 1 < len(decision_steps) else record.steps
        r = sum(
            config.reward_valid if valid else config.reward_invalid
            for s, _, _, valid in record.asked
            if s == step
        )
        r += config.reward_step * (end - step)
        if j == len(decision_steps) - 1 and record.success:
            r += config.reward_success
        rewards.append(r)
    return rewards


def discounted(rewards: Sequence[float], gamma: float) -> list[float]:
    """Discounted returns, each reward's own included.

    >>> discounted([1.0, 0.0, 1.0], 0.5)
    [1.25, 0.5, 1.0]
    """
    out, g = [], 0.0
    for r in reversed(rewards):
        g = r + gamma * g
        out.append(g)
    return out[::-1]


def train_rl(
    net: QuestionerNet,
    vocab: Vocab,
    performer: Performer,
    venv: Any,
    episodes: Sequence[Any],
    instructions: Sequence[str],
    config: QuestionerConfig,
    out: str | Path | None = None,
    variant: str = "",
    progress: bool = True,
) -> list[dict]:
    """`config.rl_episodes` episodes from `episodes` (cycled in a seeded order), one update per
    `config.rl_batch`. With `out`, `out/questioner-rl.pt` is saved after every update and an
    existing one is resumed. Returns per update: success rate, questions, losses."""
    optimizer = torch.optim.Adam(net.parameters(), lr=config.rl_lr)
    order = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(config.seed))
    batches = -(-config.rl_episodes // config.rl_batch)
    history: list[dict] = []
    path = None if out is None else Path(out) / "questioner-rl.pt"
    saved = (
        None if path is None else checkpoint.resumable(path, kind="questioner-rl", variant=variant)
    )
    if saved is not None:  # else none, or damaged and set aside: from the start
        net.load_state_dict(saved["net"])
        optimizer.load_state_dict(saved["optimizer"])
        history = saved["history"]
    bar = progress_bar(
        total=batches,
        initial=len(history),
        desc="questioner RL",
        unit="batch",
        disable=not progress,
    )
    net.train()
    for b in range(len(history), batches):
        n = min(config.rl_batch, config.rl_episodes - b * config.rl_batch)
        rows = [int(order[(b * config.rl_batch + j) % len(episodes)]) for j in range(n)]
        generator = torch.Generator().manual_seed(config.seed * 1_000_003 + b)
        asker = LearnedQuestioner(
            net, vocab, performer.spec.objects, config.ask_every, sample=True, generator=generator
        )
        records = run_episodes(
            performer,
            venv,
            [episodes[i] for i in rows],
            [instructions[i] for i in rows],
            asker,
            max_questions=config.max_questions,
        )
        stats = _update(net, optimizer, records, asker.trace, config, venv.num_envs)
        stats.update(batch=b, success_rate=sum(r.success for r in records) / len(records))
        history.append(stats)
        if path is not None:
            payload = {
                "net": net.state_dict(),
                "optimizer": optimizer.state_dict(),
                "history": history,
            }
            checkpoint.save(path, payload, kind="questioner-rl", variant=variant)
        bar.update(1)
        bar.set_postfix(
            sr=f"{stats['success_rate']:.2f}", critic=f"{stats['critic_loss']:.3f}", refresh=False
        )
    bar.close()
    return history


def _update(net, optimizer, records, trace, config: QuestionerConfig, chunk: int) -> dict:
    # Each trace entry is (step, slots within its chunk, Decision); chunks follow each other in
    # `records` order, and a new chunk starts where the step goes back to 0.
    per_episode: dict[int, list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]]] = {}
    base = -chunk
    for step, slots, d in trace:
        if step == 0:
            base += chunk
        for p, slot in enumerate(slots):
            per_episode.setdefault(base + slot, []).append(
                (step, d.log_prob[p], d.value[p], d.entropy[p])
            )
    log_probs, values, entropies, returns = [], [], [], []
    for i, record in enumerate(records):
        decisions = per_episode.get(i, [])
        if not decisions:
            continue
        rewards = decision_rewards(record, [s for s, *_ in decisions], config)
        returns += discounted(rewards, config.gamma)
        for _, lp, v, h in decisions:
            log_probs.append(lp)
            values.append(v)
            entropies.append(h)
    g = torch.tensor(returns)
    lp, v, h = torch.stack(log_probs), torch.stack(values), torch.stack(entropies)
    advantage = g - v
    actor = -(advantage.detach() * lp).mean()
    critic = advantage.pow(2).mean()
    loss = actor + config.value_weight * critic - config.entropy * h.mean()
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
    optimizer.step()
    return {
        "actor_loss": float(actor.detach()),
        "critic_loss": float(critic.detach()),
        "mean_return": float(g.mean()),
        "mean_value": float(v.detach().mean()),
        "questions": sum(len(r.asked) for r in records) / len(records),
    }
