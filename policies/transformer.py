"""A pre-LN transformer whose attention is masked by token *times*, with a key/value cache.

Every token carries a time: language and answers -1, frame t and action-token t the step t.
A query at time q attends to the keys of time <= q, so language sees only language, and step t
sees the language and steps 0..t, never a later one. A padded language key gets time
`NEVER` (no one attends to it); padded steps past an episode's end are only ever seen by padded
queries, whose outputs are discarded. The rule needs no separate causal and padding masks and
does not care in which order tokens sit, which is what lets `extend` append steps to a cache.

>>> blocks = Transformer(d=8, heads=2, ff=16, layers=1, dropout=0.0)
>>> x = torch.randn(1, 3, 8)
>>> times = torch.tensor([[-1, 0, 1]])
>>> full = blocks(x, times, times)
>>> caches = blocks.new_caches()
>>> first = blocks(x[:, :2], times[:, :2], times[:, :2], caches)
>>> last = blocks(x[:, 2:], times[:, 2:], times[:, 2:], caches)
>>> torch.allclose(full[:, 2:], last, atol=1e-6)
True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NEVER = 1 << 30  # the time of a padded language key


class Block(nn.Module):
    def __init__(
        self, d: int, heads: int, ff: int, dropout: float, attention_dropout: float
    ) -> None:
        super().__init__()
        self.heads, self.attention_dropout = heads, attention_dropout
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor, cache: dict | None) -> torch.Tensor:
        b, s, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, s, 3, self.heads, d // self.heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, H, S, d_head)
        if cache is not None:
            if "k" in cache:
                k, v = torch.cat([cache["k"], k], 2), torch.cat([cache["v"], v], 2)
            cache["k"], cache["v"] = k, v
        p = self.attention_dropout if self.training else 0.0
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed[:, None], dropout_p=p)
        x = x + self.drop(self.proj(att.transpose(1, 2).reshape(b, s, d)))
        return x + self.drop(self.mlp(self.ln2(x)))


class Transformer(nn.Module):
    def __init__(
        self,
        d: int,
        heads: int,
        ff: int,
        layers: int,
        dropout: float,
        attention_dropout: float | None = None,
    ) -> None:
        super().__init__()
        attention = dropout if attention_dropout is None else attention_dropout
        self.blocks = nn.ModuleList(Block(d, heads, ff, dropout, attention) for _ in range(layers))
        self.norm = nn.LayerNorm(d)

    def new_caches(self) -> list[dict]:
        return [{"times": None} for _ in self.blocks]

    def forward(
        self,
        x: torch.Tensor,
        query_times: torch.Tensor,
        key_times: torch.Tensor,
        caches: list[dict] | None = None,
    ) -> torch.Tensor:
        """x (B, S, d) with their times (B, S); with `caches`, keys already cached count too."""
        if caches is not None:
            old = caches[0]["times"]
            key_times = key_times if old is None else torch.cat([old, key_times], 1)
            for c in caches:
                c["times"] = key_times
        allowed = key_times[:, None, :] <= query_times[:, :, None]  # (B, S_query, S_key)
        for i, block in enumerate(self.blocks):
            x = block(x, allowed, None if caches is None else caches[i])
        return self.norm(x)
