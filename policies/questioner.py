"""The Questioner (DialFRED's design) and the simple questioners beside it.

The learned one: an LSTM encoder over the instruction's words and an attention decoder
conditioned on the current frame feature. Decoding step 1 chooses among none / location /
appearance / direction; step 2, fed the choice, chooses the object the question is about (a
question about an object the subgoal does not involve is invalid, as in DialFRED). A value head
on the first decoder state is the critic of its actor-critic training (`policies.rl`).

Every questioner answers one call: `questions(instructions, frames, step)` -> for each episode
the (type, noun) questions to ask now.

>>> q = AskAppearance(objects=("ball", "box"))
>>> q.questions(["pick up the box"], None, 0), q.questions(["pick up the box"], None, 5)
([[('appearance', 'box')]], [[]])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from encoders.progress import progress_bar
from policies.config import QuestionerConfig
from policies.data import CHOICES, Demo, Vocab, words

NEEDS_NOUN = (False, True, True, False)  # per CHOICES: location and appearance name an object


@dataclass
class Decision:
    choice: torch.Tensor  # (B,) index into CHOICES
    noun: torch.Tensor  # (B,) object index (meaningful where NEEDS_NOUN[choice])
    log_prob: torch.Tensor  # (B,) log p(choice) + log p(noun | choice) where a noun is needed
    entropy: torch.Tensor  # (B,) of the choice distribution
    value: torch.Tensor  # (B,) the critic's estimate of the return from here


class QuestionerNet(nn.Module):
    """The learned Questioner's network (see the module docstring).

    Args:
        vocab_size: the word embeddings' vocabulary size (index 0 pads).
        frame_dim: the size of the current frame's feature vector.
        num_objects: the object classes a question can be about.
        config: the embedding and hidden sizes.
    """

    def __init__(
        self, vocab_size: int, frame_dim: int, num_objects: int, config: QuestionerConfig
    ) -> None:
        super().__init__()
        e, h = config.embed, config.hidden
        self.words = nn.Embedding(vocab_size, e, padding_idx=0)
        self.encoder = nn.LSTM(e, h, batch_first=True)
        self.enc2dec = nn.Sequential(nn.Linear(h, h), nn.Tanh())
        self.frame = nn.Linear(frame_dim, h)
        self.tokens = nn.Embedding(len(CHOICES) + 1, e)  # the start token, then each choice
        self.cell = nn.LSTMCell(e + h, h)
        self.attn_query = nn.Linear(h, h, bias=False)  # DialFRED's SoftDotAttention
        self.attn_out = nn.Linear(2 * h, h, bias=False)
        self.choice_head = nn.Linear(h, len(CHOICES))
        self.noun_head = nn.Linear(h, max(num_objects, 1))
        self.value_head = nn.Linear(h, 1)

    def forward(
        self,
        ids: torch.Tensor,
        mask: torch.Tensor,
        frame: torch.Tensor,
        choice: torch.Tensor | None = None,
        noun: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        greedy: bool = False,
    ) -> Decision:
        """Choose (or, given `choice`/`noun`, score) a question for each of B instructions.

        Args:
            ids: the instructions' word indices (B, L), 0 padding.
            mask: (B, L) bool, True at real words.
            frame: the current frames' features (B, frame_dim).
            choice: given choices (B,) to score; None chooses.
            noun: given objects (B,) to score; None chooses.
            generator: the random generator of the draws.
            greedy: take the argmax rather than draw.
        """
        lengths = mask.sum(1).clamp_min(1).cpu()
        packed = nn.utils.rnn.pack_padded_sequence(
            self.words(ids), lengths, batch_first=True, enforce_sorted=False
        )
        enc, (h, c) = self.encoder(packed)  # h: the state after each instruction's last word
        enc, _ = nn.utils.rnn.pad_packed_sequence(enc, batch_first=True, total_length=ids.shape[1])
        h, c = self.enc2dec(h[0]), c[0]
        frame = torch.tanh(self.frame(frame))
        start = self.tokens(torch.zeros(len(ids), dtype=torch.long, device=ids.device))
        out1, (h, c) = self._decode(start, frame, h, c, enc, mask)
        choice_logits = self.choice_head(out1)
        value = self.value_head(out1).squeeze(-1)
        if choice is None:
            choice = _pick(choice_logits, generator, greedy)
        out2, _ = self._decode(self.tokens(choice + 1), frame, h, c, enc, mask)
        noun_logits = self.noun_head(out2)
        if noun is None:
            noun = _pick(noun_logits, generator, greedy)
        log_p = F.log_softmax(choice_logits, -1)
        needs = torch.tensor(NEEDS_NOUN, device=ids.device)[choice]
        noun_lp = F.log_softmax(noun_logits, -1).gather(1, noun.clamp_min(0)[:, None])[:, 0]
        log_prob = log_p.gather(1, choice[:, None])[:, 0] + torch.where(needs, noun_lp, 0.0)
        entropy = -(log_p.exp() * log_p).sum(-1)
        return Decision(choice, noun, log_prob, entropy, value)

    def _decode(self, token, frame, h, c, enc, mask):
        h, c = self.cell(torch.cat([token, frame], -1), (h, c))
        scores = torch.einsum("bld,bd->bl", enc, self.attn_query(h))
        weights = scores.masked_fill(~mask, float("-inf")).softmax(-1)
        context = torch.einsum("bl,bld->bd", weights, enc)
        return torch.tanh(self.attn_out(torch.cat([context, h], -1))), (h, c)


def _pick(logits: torch.Tensor, generator: torch.Generator | None, greedy: bool) -> torch.Tensor:
    if greedy:
        return logits.argmax(-1)
    probs = logits.detach().float().softmax(-1).cpu()
    return torch.multinomial(probs, 1, generator=generator)[:, 0].to(logits.device)


def instruction_ids(vocab: Vocab, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
    ids = [vocab.encode(s) for s in instructions]
    out = torch.zeros(len(ids), max(len(x) for x in ids), dtype=torch.long)
    for i, x in enumerate(ids):
        out[i, : len(x)] = torch.tensor(x)
    return out, out != 0


class LearnedQuestioner:
    """A `QuestionerNet` asking at the start and every `ask_every` steps.

    With `sample=True` it draws from its distributions (`generator`) and keeps every decision
    in `trace` as (step, episode slots, Decision), with gradients, for actor-critic.

    Args:
        net: the Questioner's network.
        vocab: the instructions' word indices.
        objects: the object class names, in the net's noun order.
        ask_every: steps between asks (it asks at step 0 and every multiple).
        sample: draw from the distributions (and keep a trace) rather than take the argmax.
        generator: the random generator of the draws.
    """

    def __init__(
        self,
        net: QuestionerNet,
        vocab: Vocab,
        objects: Sequence[str],
        ask_every: int = 5,
        sample: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        self.net, self.vocab, self.objects = net, vocab, tuple(objects)
        self.ask_every, self.sample, self.generator = ask_every, sample, generator
        self.trace: list[tuple[int, list[int], Decision]] = []

    def questions(
        self,
        instructions: Sequence[str],
        frames: torch.Tensor,
        step: int,
        slots: Sequence[int] | None = None,
    ) -> list[list[tuple[str, str | None]]]:
        """For each episode, the (type, noun) questions to ask now: none between asks.

        Args:
            instructions: each episode's instruction.
            frames: the current frames' features (B, frame_dim).
            step: the episodes' time step.
            slots: the episodes' indices, kept in `trace`; None for 0..B-1.
        """
        if step % self.ask_every:
            return [[] for _ in instructions]
        ids, mask = instruction_ids(self.vocab, instructions)
        device = next(self.net.parameters()).device
        with torch.set_grad_enabled(self.sample and self.net.training):
            d = self.net(
                ids.to(device),
                mask.to(device),
                frames.to(device),
                generator=self.generator,
                greedy=not self.sample,
            )
        if self.sample:
            self.trace.append((step, list(slots or range(len(instructions))), d))
        out: list[list[tuple[str, str | None]]] = []
        for choice, noun in zip(d.choice.tolist(), d.noun.tolist()):
            if choice == 0:
                out.append([])
            else:
                qtype = CHOICES[choice]
                out.append([(qtype, self.objects[noun] if NEEDS_NOUN[choice] else None)])
        return out


class NeverAsk:
    """Asks nothing: the performer alone."""

    def questions(self, instructions, frames, step, slots=None):
        """No questions for any episode.

        Args:
            instructions (Sequence[str]): each episode's instruction.
            frames (torch.Tensor | None): the current frames' features (unused).
            step (int): the episodes' time step.
            slots (Sequence[int] | None): the episodes' indices (unused).
        """
        return [[] for _ in instructions]


class AskAll:
    """At the start, all three questions: location and appearance of the instruction's first
    object word, and direction.

    Args:
        objects: the object class names the instruction's words are matched against.
    """

    def __init__(self, objects: Sequence[str]) -> None:
        self.objects = tuple(objects)

    def questions(self, instructions, frames, step, slots=None):
        """For each episode, the (type, noun) questions to ask now: at step 0 only.

        Args:
            instructions (Sequence[str]): each episode's instruction.
            frames (torch.Tensor | None): the current frames' features (unused).
            step (int): the episodes' time step.
            slots (Sequence[int] | None): the episodes' indices (unused).
        """
        if step:
            return [[] for _ in instructions]
        out = []
        for text in instructions:
            noun = first_object(text, self.objects)
            qs = [] if noun is None else [("location", noun), ("appearance", noun)]
            out.append([*qs, ("direction", None)])
        return out


class AskAppearance:
    """At the start, the appearance of the instruction's first object word, once.

    Args:
        objects: the object class names the instruction's words are matched against.
    """

    def __init__(self, objects: Sequence[str]) -> None:
        self.objects = tuple(objects)

    def questions(self, instructions, frames, step, slots=None):
        """For each episode, the (type, noun) questions to ask now: at step 0 only.

        Args:
            instructions (Sequence[str]): each episode's instruction.
            frames (torch.Tensor | None): the current frames' features (unused).
            step (int): the episodes' time step.
            slots (Sequence[int] | None): the episodes' indices (unused).
        """
        if step:
            return [[] for _ in instructions]
        nouns = [first_object(text, self.objects) for text in instructions]
        return [[] if n is None else [("appearance", n)] for n in nouns]


def first_object(instruction: str, objects: Sequence[str]) -> str | None:
    """The first word of the instruction that names an object class."""
    return next((w for w in words(instruction) if w in objects), None)


def pretrain(
    net: QuestionerNet,
    vocab: Vocab,
    demos: Sequence[Demo],
    frames: torch.Tensor,
    config: QuestionerConfig,
    batch_size: int = 64,
    progress: bool = False,
) -> list[float]:
    """Supervised: the necessary-question label of each demo (`Demo.question`), at its first
    frame (`frames`, (N, F)). Returns the mean loss of each epoch."""
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.pretrain_lr, weight_decay=5e-4)
    ids, mask = instruction_ids(vocab, [d.instruction for d in demos])
    choice = torch.tensor([d.question[0] for d in demos])
    noun = torch.tensor([max(d.question[1], 0) for d in demos])
    net.train()
    history = []
    epochs = progress_bar(
        range(config.pretrain_epochs),
        desc="questioner pretraining",
        unit="epoch",
        disable=not progress,
    )
    for _ in epochs:
        order = torch.randperm(len(demos), generator=generator)
        total = 0.0
        for start in range(0, len(demos), batch_size):
            rows = order[start : start + batch_size]
            d = net(ids[rows], mask[rows], frames[rows], choice=choice[rows], noun=noun[rows])
            loss = -d.log_prob.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(rows)
        history.append(total / len(demos))
        epochs.set_postfix(loss=f"{history[-1]:.3f}", refresh=False)
    return history
