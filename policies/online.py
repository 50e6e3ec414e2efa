"""Online episodes: the performer acts, the questioner asks, the oracle answers, many at once.

The environment is any vector environment with `num_envs`, `reset(episodes) -> frames`,
`step(actions) -> (frames, done, results)` (results with `done`, `success`, `steps`, `fails`)
and `ask(i, qtype, noun) -> answer or None` (None: an invalid question); the benchmarks'
`VectorEnv` is one. Episodes go `num_envs` at a time; every tick, one featurisation of the
frames and one forward of the performer serve all of them. The performer runs incrementally
(`MAPer.extend`): only when an answer changes the language is the history run again. Nothing is
encoded twice in an episode chunk: a frame its episode showed before (a failed action, a turn
back) keeps the features it had, and each distinct instruction or answer is encoded once, its
token features trimmed of padding and padded again as each batch needs.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from encoders.progress import progress_bar
from policies.data import QUESTION_TYPES, qa_statement
from policies.features import Featurizer, TextFeatures
from policies.maper import Inputs
from policies.policy import Performer


class Questioner(Protocol):
    def questions(
        self,
        instructions: Sequence[str],
        frames: torch.Tensor,
        step: int,
        slots: Sequence[int] | None = None,
    ) -> list[list[tuple[str, str | None]]]: ...


@dataclass
class EpisodeRecord:
    index: int  # position in the episodes given
    success: bool
    steps: int
    fails: int
    asked: list[tuple[int, str, str | None, bool]] = field(default_factory=list)
    # (step, question type, noun, valid) of every question, in order


def run_episodes(
    performer: Performer,
    venv: Any,
    episodes: Sequence[Any],
    instructions: Sequence[str],
    questioner: Questioner,
    on_done: Callable[[EpisodeRecord, Any, int], None] | None = None,
    max_questions: int = 100,
    progress: bool = False,
    repeat_failed: bool = False,
) -> list[EpisodeRecord]:
    """Every episode to its end; `on_done(record, venv, env_index)` runs as each one ends
    (before its environment is reused), for whatever else the caller reads from it.

    Actions are the performer's argmax, except that unless `repeat_failed` an action that just
    failed (changed nothing) is not chosen again at once: the expert never fails, so a policy
    imitating it has never seen what to do after a failure, and greedy decoding in an unchanged
    state repeats the failed action until max_fails. This generalises the reference code's
    obstruction detection (a failed MoveAhead becomes a rotation) to every action.

    Args:
        performer: the performer that acts, in eval mode while the episodes run.
        venv: the vector environment the episodes run in, `num_envs` at a time.
        episodes: what `venv.reset` starts each episode from.
        instructions: each episode's instruction.
        questioner: what decides the questions asked at each step.
        on_done: called as each episode ends with its record, the venv and its env index.
        max_questions: the most questions one episode may ask.
        progress: show a progress bar.
        repeat_failed: let the performer repeat an action that just failed.
    """
    if len(episodes) != len(instructions):
        raise ValueError(f"{len(episodes)} episodes but {len(instructions)} instructions")
    model = performer.model
    was = model.training
    model.eval()
    records: list[EpisodeRecord] = []
    bar = progress_bar(total=len(episodes), desc="episodes", unit="ep", disable=not progress)
    run = _Episodes(
        performer, venv, episodes, instructions, questioner, on_done, max_questions, bar,
        repeat_failed,
    )  # fmt: skip
    for start in range(0, len(episodes), venv.num_envs):
        records += _run_chunk(run, range(start, min(start + venv.num_envs, len(episodes))))
    bar.close()
    model.train(was)
    return records


@dataclass(frozen=True)
class _Episodes:
    """What every chunk of `run_episodes` shares (its arguments, and the progress bar)."""

    performer: Performer
    venv: Any
    episodes: Sequence[Any]
    instructions: Sequence[str]
    questioner: Questioner
    on_done: Callable[[EpisodeRecord, Any, int], None] | None
    max_questions: int
    bar: Any
    repeat_failed: bool


def _run_chunk(run: _Episodes, chunk: range) -> list[EpisodeRecord]:
    """The episodes of `chunk` (indices into `run.episodes`), one environment each, to their end."""
    performer, venv, episodes, questioner = run.performer, run.venv, run.episodes, run.questioner
    instructions, on_done, limit, bar = run.instructions, run.on_done, run.max_questions, run.bar
    repeat_failed = run.repeat_failed
    model, featurizer, spec = performer.model, performer.featurizer, performer.spec
    m = len(chunk)
    texts = [instructions[j] for j in chunk]
    frames = venv.reset([episodes[j] for j in chunk])
    # The latest answer of each question type (DialFRED replaces the QA when it asks again),
    # in the order training shows them: location, appearance, direction.
    latest: list[dict[str, str]] = [{} for _ in range(m)]
    records: list[EpisodeRecord | None] = [None] * m
    asked: list[list] = [[] for _ in range(m)]
    n_actions, n_objects = len(spec.actions), len(spec.objects)
    takes_object = torch.tensor([a in spec.object_actions for a in spec.actions])
    # The model runs the live episodes only: `live` holds their environment indices, in the
    # order of the rows of every tensor below (the history and the key/value caches too).
    live = list(range(m))
    prev_a = torch.full((m,), n_actions, dtype=torch.long)
    prev_o = torch.full((m,), n_objects, dtype=torch.long)
    failed = torch.zeros(m, dtype=torch.bool)  # the previous action changed nothing
    history: list[tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]] = []
    memo = TextMemo(featurizer)
    seen: list[dict[bytes, int]] = [{} for _ in range(m)]  # a frame's digest -> its first tick
    caches = None
    t = 0
    while live:
        feats = _frame_features(featurizer, frames[live], live, seen, history)  # on its device
        vectors = torch.cat([feats[r] for r in spec.config.image], 1)
        live_texts = [texts[i] for i in live]
        questions = questioner.questions(live_texts, vectors, t, live)
        changed = False
        for i, qs in zip(live, questions):
            for qtype, noun in qs:
                if len(asked[i]) >= limit:
                    break
                answer = venv.ask(i, qtype, noun)
                asked[i].append((t, qtype, noun, answer is not None))
                if answer is not None:
                    statement = qa_statement(qtype, noun, answer)
                    changed = changed or latest[i].get(qtype) != statement
                    latest[i][qtype] = statement
        history.append((feats, prev_a, prev_o))
        if caches is None or changed:  # the language changed: run the whole history again
            answers = [[latest[i][q] for q in QUESTION_TYPES if q in latest[i]] for i in live]
            full = _inputs(memo, live_texts, answers, history).to(performer.device)
            caches = model.begin(full)
            logits, obj_logits = model.extend(caches, full, 0)
        else:
            step = _inputs(memo, live_texts, None, history[-1:])
            logits, obj_logits = model.step(caches, step.to(performer.device), t)
            logits = logits[:, None]
            obj_logits = None if obj_logits is None else obj_logits[:, None]
        scores = logits[:, -1].float().cpu()
        if not repeat_failed and failed.any():
            rows = failed.nonzero()[:, 0]
            scores[rows, prev_a[rows]] = float("-inf")
        action = scores.argmax(-1)
        obj = torch.zeros_like(action) if obj_logits is None else obj_logits[:, -1].argmax(-1).cpu()
        actions = [0] * venv.num_envs
        for row, i in enumerate(live):
            actions[i] = int(action[row])
        frames, _, results = venv.step(actions)
        keep = []
        for row, i in enumerate(live):
            r = results[i]
            failed[row] = r is not None and r.failed
            if r is not None and r.done:
                record = EpisodeRecord(chunk[i], bool(r.success), r.steps, r.fails, asked[i])
                records[i] = record
                if on_done is not None:
                    on_done(record, venv, i)
                bar.update(1)
            else:
                keep.append(row)
        prev_a = action
        prev_o = torch.where(takes_object[action], obj, n_objects)
        if len(keep) < len(live):  # drop the finished episodes' rows everywhere
            rows = torch.tensor(keep, dtype=torch.long)
            live = [live[row] for row in keep]
            prev_a, prev_o, failed = prev_a[rows], prev_o[rows], failed[rows]
            history = [
                ({r: v[rows] for r, v in f.items()}, a[rows], o[rows]) for f, a, o in history
            ]
            caches = _select_rows(caches, rows) if live else None
        t += 1
    return [r for r in records if r is not None]  # every one: the loop ends when none is live


def _select_rows(caches: list[dict], rows: torch.Tensor) -> list[dict]:
    """The key/value caches of `MAPer.begin`/`extend` for the given batch rows only."""
    return [
        {k: None if v is None else v.index_select(0, rows.to(v.device)) for k, v in c.items()}
        for c in caches
    ]


def _frame_features(featurizer: Featurizer, view, live, seen, history) -> dict[str, torch.Tensor]:
    """The live episodes' frame features: a frame its episode showed before (`seen[i]`: digest
    -> tick) is copied from the history, row for row with `live`; the rest are encoded."""
    keys = [hashlib.blake2b(v.tobytes(), digest_size=16).digest() for v in view]
    ticks = [seen[i].get(k) for i, k in zip(live, keys)]
    new = [row for row, tick in enumerate(ticks) if tick is None]
    for row in new:
        seen[live[row]][keys[row]] = len(history)  # the tick these features are appended at
    if len(new) == len(view):
        return featurizer.frame_features(view)
    out = {r: v.new_empty(v.shape) for r, v in history[-1][0].items()}
    for row, tick in enumerate(ticks):
        if tick is not None:
            for r, v in history[tick][0].items():
                out[r][row] = v[row]
    if new:
        rows = torch.tensor(new)
        for r, v in featurizer.frame_features(view[new]).items():
            out[r][rows.to(v.device)] = v
    return out


class TextMemo:
    """`Featurizer.text`, each distinct string encoded once: its features are kept trimmed of
    padding and padded again, with zeros under a False mask, to the longest string a call asks.

    >>> from policies.config import TINY_ENCODERS, PolicyConfig
    >>> from policies.data import Vocab
    >>> memo = TextMemo(Featurizer(PolicyConfig(**TINY_ENCODERS), Vocab.build(["go"])))
    >>> tokens, mask, pooled = memo.text(["go", "go to the red ball"])["clip-text"]
    >>> mask.sum(1).tolist(), len(memo.rows)
    ([3, 7], 2)
    """

    def __init__(self, featurizer: Featurizer) -> None:
        self.featurizer = featurizer
        self.rows: dict[str, dict[str, tuple[torch.Tensor, torch.Tensor | None]]] = {}

    def text(self, strings: Sequence[str]) -> dict[str, TextFeatures]:
        new = sorted(set(strings) - self.rows.keys())  # sorted: the same batch, run to run
        if new:
            encoded = self.featurizer.text(new)
            for k, s in enumerate(new):
                self.rows[s] = {
                    role: (tokens[k, : int(mask[k].sum())], None if pooled is None else pooled[k])
                    for role, (tokens, mask, pooled) in encoded.items()
                }
        out = {}
        for role in self.featurizer.config.text:
            parts = [self.rows[s][role] for s in strings]
            tokens = torch.nn.utils.rnn.pad_sequence([t for t, _ in parts], batch_first=True)
            lengths = torch.tensor([len(t) for t, _ in parts], device=tokens.device)
            mask = torch.arange(tokens.shape[1], device=tokens.device) < lengths[:, None]
            vectors = [p for _, p in parts if p is not None]  # one encoder: all or none
            pooled = torch.stack(vectors) if vectors else None
            out[role] = (tokens, mask, pooled)
        return out


def _inputs(memo: TextMemo, texts, answers, steps) -> Inputs:
    """Inputs of the live episodes: the language (unless `answers` is None: not needed) and
    the given steps."""
    frames = {r: torch.stack([s[0][r] for s in steps], 1) for r in steps[0][0]}
    m, t = len(texts), len(steps)
    if answers is not None:
        slots = max(1, max(len(a) for a in answers))
        flat = [a[j] if j < len(a) else "" for a in answers for j in range(slots)]
        text, answer_feats = memo.text(texts), memo.text(flat)
        mask = torch.tensor([[j < len(a) for j in range(slots)] for a in answers])
    else:
        text, answer_feats, mask = {}, {}, torch.zeros(m, 1, dtype=torch.bool)
    return Inputs(
        text=text,
        answers=answer_feats,
        answer_mask=mask,
        frames=frames,
        frame_mask=torch.ones(m, t, dtype=torch.bool),
        prev_actions=torch.stack([s[1] for s in steps], 1),
        prev_objects=torch.stack([s[2] for s in steps], 1),
    )
