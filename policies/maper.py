"""MAPer, the performer: an Episodic-Transformer-style policy with MAT on its four inputs.

h_txt (instruction), h_ans (the QA statements), h_img (frames) and h_act (previous action and
object) are each made by their own module (`txt_in`, `ans_in`, `img_in`, `act_in`), so a
`mat.MomentPerturbation` on that module is the paper's delta_txt, delta_ans, delta_img or
delta_act. [h_txt; h_ans; h_img; h_act] + positional encoding + modality embeddings go through
an N-layer transformer whose masks are exact (see `policies.transformer`): the output at step t
depends on the language, the answers, frames <= t and actions < t only. Heads read the frame
tokens: the action type, and the manipulated object where the task has objects.

>>> import torch
>>> config = PolicyConfig(text=("words",), image=("resnet",), d_model=16, heads=2, words_dim=8)
>>> model = MAPer(config, {"words": 0}, {"resnet": 6}, num_actions=4, num_objects=2, vocab_size=10)
>>> inputs = Inputs(text={"words": (torch.tensor([[2, 3]]), torch.tensor([[True, True]]), None)},
...                 answers={"words": (torch.tensor([[1]]), torch.tensor([[True]]), None)},
...                 answer_mask=torch.tensor([[False]]), frames={"resnet": torch.randn(1, 3, 6)},
...                 frame_mask=torch.ones(1, 3, dtype=torch.bool),
...                 prev_actions=torch.tensor([[4, 0, 1]]), prev_objects=torch.tensor([[2, 2, 2]]))
>>> model(inputs)[0].shape
torch.Size([1, 3, 4])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from policies.config import WORDS, PolicyConfig
from policies.features import TextFeatures, sentences
from policies.transformer import NEVER, Transformer


@dataclass
class Inputs:
    """One batch of B subgoal episodes of up to T steps, featurised.

    `answers[role]` holds B*A strings' features (A answer slots per sample, row-major), read
    token by token like the instruction; `answer_mask` (B, A) says which slots are real.
    `prev_actions[:, t]` is the action before step t (`num_actions`, the start token, at
    t = 0) and `prev_objects` its object (`num_objects` for none).
    """

    text: dict[str, TextFeatures]
    answers: dict[str, TextFeatures]
    answer_mask: torch.Tensor  # (B, A) bool
    frames: dict[str, torch.Tensor]  # role -> (B, T, F)
    frame_mask: torch.Tensor  # (B, T) bool
    prev_actions: torch.Tensor  # (B, T) long
    prev_objects: torch.Tensor  # (B, T) long

    def to(self, device: str | torch.device) -> Inputs:
        def move(x):
            if isinstance(x, dict):
                return {k: move(v) for k, v in x.items()}
            if isinstance(x, tuple):
                return tuple(move(v) for v in x)
            return x.to(device) if isinstance(x, torch.Tensor) else x

        return Inputs(**{f.name: move(getattr(self, f.name)) for f in fields(self)})


class TextInput(nn.Module):
    """h_txt: the instruction's tokens, the text encoders joined (or word embeddings)."""

    def __init__(self, config: PolicyConfig, dims: dict[str, int], words: nn.Embedding | None):
        super().__init__()
        self.roles, self.join, self.words = config.text, config.join, words
        d = config.d_model
        if words is not None:
            self.proj = nn.Linear(words.embedding_dim, d)
        elif self.join == "feature" or len(self.roles) == 1:
            self.proj = nn.Linear(sum(dims[r] for r in self.roles), d)
        else:
            self.projs = nn.ModuleDict({r: nn.Linear(dims[r], d) for r in self.roles})

    def forward(self, feats: dict[str, TextFeatures]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.words is not None:
            ids, mask, _ = feats[WORDS]
            return self.proj(self.words(ids)), mask
        if self.join == "feature" or len(self.roles) == 1:
            # The paper's [h_ctxt; h_deb]: the last encoder's tokens, each joined on the feature
            # axis with the earlier encoders' sentence vectors (CLIP's text embedding is one
            # vector per sentence, as in the reference code).
            tokens, mask, _ = feats[self.roles[-1]]
            parts = [
                sentences(feats, r)[:, None].expand(-1, tokens.shape[1], -1)
                for r in self.roles[:-1]
            ]
            return self.proj(torch.cat([*parts, tokens], -1)), mask
        hs = [self.projs[r](feats[r][0]) for r in self.roles]
        return torch.cat(hs, 1), self.mask(feats)

    def mask(self, feats: dict[str, TextFeatures]) -> torch.Tensor:
        if self.words is not None or self.join == "feature" or len(self.roles) == 1:
            return feats[self.roles[-1]][1]
        return torch.cat([feats[r][1] for r in self.roles], 1)


class PooledAnswerInput(nn.Module):
    """h_ans with `answers="pooled"`: one token per QA statement, its sentence vectors joined
    (one token per encoder with the sequence join); word embeddings are averaged."""

    def __init__(self, config: PolicyConfig, dims: dict[str, int], words: nn.Embedding | None):
        super().__init__()
        self.roles, self.words, d = config.text, words, config.d_model
        self.per_answer = 1 if words is not None or config.join == "feature" else len(self.roles)
        if words is not None:
            self.proj = nn.Linear(words.embedding_dim, d)
        elif self.per_answer == 1:
            self.proj = nn.Linear(sum(dims[r] for r in self.roles), d)
        else:
            self.projs = nn.ModuleDict({r: nn.Linear(dims[r], d) for r in self.roles})

    def forward(self, feats: dict[str, TextFeatures], answer_mask: torch.Tensor) -> torch.Tensor:
        b, a = answer_mask.shape
        if self.words is not None:
            ids, mask, _ = feats[WORDS]
            w = mask.unsqueeze(-1).float()
            pooled = (self.words(ids) * w).sum(1) / w.sum(1).clamp_min(1)
            return self.proj(pooled).view(b, a, -1)
        if self.per_answer == 1:
            vectors = [sentences(feats, r) for r in self.roles]
            return self.proj(torch.cat(vectors, -1)).view(b, a, -1)
        hs = [self.projs[r](sentences(feats, r)).view(b, a, 1, -1) for r in self.roles]
        return torch.cat(hs, 2).view(b, a * len(self.roles), -1)


class ImageInput(nn.Module):
    """h_img: per frame, [h_cimg; h_res] on the feature axis (or one token per encoder).

    With `grid_attention`, each encoder's grid cells (`grids[role]` = (cells, channels), stored
    after its pooled vector) are also attention-pooled with a query made from the language, and
    the result (cell features plus a learned embedding of the cell's place) is added: a frame is
    one token, and "where is the purple box" is the one thing about it a step needs.
    """

    def __init__(
        self,
        config: PolicyConfig,
        dims: dict[str, int],
        grids: dict[str, tuple[int, int]] | None = None,
    ):
        super().__init__()
        self.roles, d = config.image, config.d_model
        self.feature = config.join == "feature" or len(self.roles) == 1
        if self.feature:
            self.proj = nn.Linear(sum(dims[r] for r in self.roles), d)
        else:
            self.projs = nn.ModuleDict({r: nn.Linear(dims[r], d) for r in self.roles})
        self.grids = {r: g for r, g in (grids or {}).items() if config.grid_attention}
        if self.grids:
            self.query = nn.Linear(d, d)
            self.cells = nn.ModuleDict({r: nn.Linear(c, d) for r, (_, c) in self.grids.items()})
            self.places = nn.ParameterDict(
                {r: nn.Parameter(torch.zeros(p, d)) for r, (p, _) in self.grids.items()}
            )

    def per_step(self) -> int:
        return 1 if self.feature else len(self.roles)

    def forward(
        self, frames: dict[str, torch.Tensor], language: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, T, per_step * d): a step's tokens side by side, split again by the caller.
        `language` (B, d) is the query of the grid attention."""
        if self.feature:
            out = self.proj(torch.cat([frames[r] for r in self.roles], -1))
            for role in self.grids:
                out = out + self._attend(role, frames[role], language)
            return out
        return torch.cat(
            [
                self.projs[r](frames[r])
                + (self._attend(r, frames[r], language) if r in self.grids else 0.0)
                for r in self.roles
            ],
            -1,
        )

    def _attend(
        self, role: str, frames: torch.Tensor, language: torch.Tensor | None
    ) -> torch.Tensor:
        """Attention pooling of a frame's grid cells (W x_p + b + place_p), queried by the
        language. Computed without building the (B, T, P, d) cells: a cell's score is
        x_p . (W^T q) + (b + place_p) . q, and since the weights sum to 1 the pooled cell is
        W (sum_p w_p x_p) + b + sum_p w_p place_p."""
        if language is None:
            raise ValueError("ImageInput: grid attention is queried by the language; pass it")
        p, c = self.grids[role]
        b, t, _ = frames.shape
        x = frames[..., -p * c :].reshape(b, t, p, c)
        lin, places = cast(nn.Linear, self.cells[role]), self.places[role]
        q = self.query(language)  # (B, d)
        scores = x @ (q @ lin.weight)[:, None, :, None]  # (B, T, P, 1)
        scores = scores.squeeze(-1) + (q @ (lin.bias + places).T)[:, None, :]
        weights = scores.div(lin.out_features**0.5).softmax(-1)  # (B, T, P)
        pooled = (weights.unsqueeze(-2) @ x).squeeze(-2)  # (B, T, c)
        return lin(pooled) + weights @ places


class ActionInput(nn.Module):
    """h_act: embedding of the previous action type plus that of its object."""

    def __init__(self, d: int, num_actions: int, num_objects: int) -> None:
        super().__init__()
        self.actions = nn.Embedding(num_actions + 1, d)  # + the start token
        self.objects = nn.Embedding(num_objects + 1, d)  # + "no object"

    def forward(self, prev_actions: torch.Tensor, prev_objects: torch.Tensor) -> torch.Tensor:
        return self.actions(prev_actions) + self.objects(prev_objects)


class MAPer(nn.Module):
    """The performer. `forward(inputs)` gives (action logits, object logits) per step; for
    online use, `begin(...)` caches the language and `extend(...)` feeds new steps.

    Args:
        config: the policy's config (sizes, inputs, MAT sites).
        text_dims: each text encoder's feature size, by role.
        frame_dims: each image encoder's feature size, by role.
        num_actions: the low-level actions the action head scores.
        num_objects: the object classes the object head scores; 0 for no object head.
        vocab_size: the word embeddings' vocabulary size, when the config reads words.
        frame_grids: each image encoder's grid (cells, channels), for grid attention.
    """

    def __init__(
        self,
        config: PolicyConfig,
        text_dims: dict[str, int],
        frame_dims: dict[str, int],
        num_actions: int,
        num_objects: int = 0,
        vocab_size: int = 0,
        frame_grids: dict[str, tuple[int, int]] | None = None,
    ) -> None:
        super().__init__()
        self.config, d = config, config.d_model
        self.num_actions, self.num_objects = num_actions, num_objects
        words = nn.Embedding(vocab_size, config.words_dim) if WORDS in config.text else None
        self.words = words
        self.txt_in = TextInput(config, text_dims, words)
        # h_ans: the QA statements' tokens, joined like the instruction's (the reference code
        # appends the QA text to the instruction), or one pooled vector per statement
        if config.answers == "tokens":
            self.ans_in: TextInput | PooledAnswerInput = TextInput(config, text_dims, words)
        else:
            self.ans_in = PooledAnswerInput(config, text_dims, words)
        self.img_in = ImageInput(config, frame_dims, frame_grids)
        self.act_in = ActionInput(d, num_actions, num_objects)
        self.modality = nn.Embedding(4, d)  # txt, ans, img, act
        self.pe: torch.Tensor  # a buffer: it follows the model's device, never its state_dict
        self.register_buffer("pe", _sinusoid(config.max_len, d), persistent=False)
        self.drop = nn.Dropout(config.input_dropout)
        self.encoder = Transformer(
            d, config.heads, config.ff, config.layers, config.dropout, config.attention_dropout
        )
        self.action_head = nn.Linear(d, num_actions)
        self.object_head = nn.Linear(d, num_objects) if num_objects else None

    def sites(self) -> dict[str, nn.Module]:
        """The module behind each MAT site name."""
        return {"txt": self.txt_in, "ans": self.ans_in, "img": self.img_in, "act": self.act_in}

    def site_masks(self, inputs: Inputs) -> dict[str, torch.Tensor]:
        """Padding masks of each site's output, for `AdversarialTrainer.step(masks=...)`.

        Args:
            inputs: the batch the model is run on.
        """
        return {
            "txt": self.txt_in.mask(inputs.text),
            "ans": self._answer_token_mask(inputs),
            "img": inputs.frame_mask,
            "act": inputs.frame_mask,
        }

    def _answer_token_mask(self, inputs: Inputs) -> torch.Tensor:
        """The mask of `ans_in`'s output: (B * A, L_ans) real tokens of real answers (unused
        slots hold the empty string), or with pooled answers (B, A * per answer)."""
        if isinstance(self.ans_in, PooledAnswerInput):
            return inputs.answer_mask.repeat_interleave(self.ans_in.per_answer, 1)
        tokens = self.ans_in.mask(inputs.answers)
        return tokens & inputs.answer_mask.reshape(-1, 1)

    # -- the sequence ---------------------------------------------------------------------------

    def _language(
        self, inputs: Inputs
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Language tokens, their query and key times, and their masked mean (B, d)."""
        txt, txt_mask = self.txt_in(inputs.text)
        b = inputs.answer_mask.shape[0]
        if isinstance(self.ans_in, PooledAnswerInput):
            ans = self.ans_in(inputs.answers, inputs.answer_mask)  # (B, A * per answer, d)
        else:
            ans, _ = self.ans_in(inputs.answers)  # (B * A, L_ans, d)
            ans = ans.reshape(b, -1, ans.shape[-1])  # an episode's answers one after the other
        ans_mask = self._answer_token_mask(inputs).reshape(b, -1)
        # A token's position is its place among its sample's real tokens of that segment. Each
        # text role (in a sequence join) and each token answer is padded to the batch's longest,
        # so counting padding would move a sample's later roles and answers with the company it
        # keeps in a batch (or a DDP shard).
        x = torch.cat(
            [
                self._embed(txt, _real_positions(txt_mask), 0),
                self._embed(ans, _real_positions(ans_mask), 1),
            ],
            1,
        )
        mask = torch.cat([txt_mask, ans_mask], 1)
        queries = torch.full(mask.shape, -1, dtype=torch.long, device=x.device)
        keys = torch.where(mask, queries, torch.full_like(queries, NEVER))
        w = mask.unsqueeze(-1).to(x.dtype)
        summary = (torch.cat([txt, ans], 1) * w).sum(1) / w.sum(1).clamp_min(1)
        return x, queries, keys, summary

    def _steps(
        self, inputs: Inputs, t0: int, language: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        img = self.img_in(inputs.frames, language)  # (B, T, n * d)
        b, t, _ = img.shape
        n, d = self.img_in.per_step(), self.config.d_model
        steps = torch.arange(t0, t0 + t)
        img = self._embed(img.view(b, t, n, d), steps[:, None], 2)
        act = self._embed(self.act_in(inputs.prev_actions, inputs.prev_objects), steps, 3)
        x = torch.cat([img, act[:, :, None]], 2).view(b, t * (n + 1), d)
        times = steps.repeat_interleave(n + 1).to(x.device).expand(b, -1)
        return x, times

    def _embed(self, h: torch.Tensor, positions: torch.Tensor, modality: int) -> torch.Tensor:
        pe = self.pe[positions.clamp_max(self.config.max_len - 1).to(self.pe.device)]
        return self.drop(h) + pe + self.modality.weight[modality]

    def _heads(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, s, d = out.shape
        n = self.img_in.per_step()
        frames = out.view(b, s // (n + 1), n + 1, d)[:, :, :n].mean(2)  # a step's frame tokens
        objects = None if self.object_head is None else self.object_head(frames)
        return self.action_head(frames), objects

    # -- training and inference -----------------------------------------------------------------

    def forward(self, inputs: Inputs) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Action logits (B, T, actions) and object logits (B, T, objects; None without objects).

        Args:
            inputs: the batch of episodes, every step at once.
        """
        lang, lang_q, lang_k, summary = self._language(inputs)
        steps, times = self._steps(inputs, 0, summary)
        x = torch.cat([lang, steps], 1)
        out = self.encoder(x, torch.cat([lang_q, times], 1), torch.cat([lang_k, times], 1))
        return self._heads(out[:, lang.shape[1] :])

    @torch.no_grad()
    def begin(self, inputs: Inputs) -> list[dict]:
        """Run the language (instruction + answers) once; the caches `extend` appends to.

        Args:
            inputs: the batch whose language (instruction and answers) is read.
        """
        caches = self.encoder.new_caches()
        lang, q, k, summary = self._language(inputs)
        self.encoder(lang, q, k, caches)
        caches[0]["language"] = summary  # the grid attention's query, for every later step
        return caches

    @torch.no_grad()
    def extend(
        self, caches: list[dict], inputs: Inputs, t0: int
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Feed steps t0.. (frames, previous actions of `inputs`); their logits (B, T_new, ...).

        Args:
            caches: what `begin` returned, appended to in place.
            inputs: the new steps' frames and previous actions.
            t0: the time step of the first new step.
        """
        steps, times = self._steps(inputs, t0, caches[0]["language"])
        return self._heads(self.encoder(steps, times, times, caches))

    def step(
        self, caches: list[dict], inputs: Inputs, t: int
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One online step: `inputs` holds step t alone; logits (B, actions), (B, objects).

        Args:
            caches: what `begin` returned, appended to in place.
            inputs: step t's frames and previous action, alone.
            t: the time step fed.
        """
        if inputs.prev_actions.shape[1] != 1:
            raise ValueError(
                f"MAPer.step feeds one step, got {inputs.prev_actions.shape[1]}; use extend()"
            )
        logits, objects = self.extend(caches, inputs, t)
        return logits[:, 0], None if objects is None else objects[:, 0]


def imitation_loss(
    logits: torch.Tensor,
    obj_logits: torch.Tensor | None,
    actions: torch.Tensor,
    objects: torch.Tensor,
    counts: tuple[int, int] | None = None,
    object_weight: float = 1.0,
) -> torch.Tensor:
    """`MAPer.loss` from logits already computed (a DDP wrapper's forward gives those)."""
    n_act = int((actions != -100).sum()) if counts is None else counts[0]
    loss = F.cross_entropy(logits.flatten(0, 1), actions.flatten(), reduction="sum")
    loss = loss / max(n_act, 1)
    if obj_logits is not None:
        n_obj = int((objects != -100).sum()) if counts is None else counts[1]
        if n_obj:
            term = F.cross_entropy(obj_logits.flatten(0, 1), objects.flatten(), reduction="sum")
            loss = loss + object_weight * term / n_obj
    return loss


def _sinusoid(length: int, d: int) -> torch.Tensor:
    position = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(length, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(position * freq), torch.cos(position * freq)
    return pe


def _real_positions(mask: torch.Tensor) -> torch.Tensor:
    """(B, S) position of each token among its row's real ones (padding takes the last's)."""
    return (mask.long().cumsum(1) - 1).clamp_min(0)
