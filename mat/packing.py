"""Packed rows: several sequences to a row, told apart by position ids that restart.

A padding-free collator (TRL's `padding_free=True`) or a packing one puts sequences end to end
in one row; the model keeps them apart through `position_ids`. A method's per-sample groups
(norms, the relative radius r, the ball, NEFTune's L) must then be per *sequence*, not per row.
`layout(position_ids, mask)` says where every position of the rows sits when each sequence is
a row of its own: `unpack` turns (B, L, ...) into (S, Lmax, ...), sequences left-aligned and
zero-filled, `pack` turns it back. Both are gathers, so gradients flow through them both ways:
a delta kept in the unpacked shape is a leaf whose gradient is per sequence.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Layout:
    """Where packed positions go when each sequence is a row of its own.

    `source` (S * Lmax,) is, for each slot of the unpacked view, the flat row position it holds
    (B * L for an empty slot); `slot` (B * L,) is, for each flat row position, its slot (S * Lmax
    for a position in no sequence: padding). `lengths` (S,) are the sequences' real positions.

    >>> lay = layout(torch.tensor([[0, 1, 2, 0, 1]]))
    >>> lay.lengths.tolist(), lay.mask.tolist()
    ([3, 2], [[True, True, True], [True, True, False]])
    >>> x = torch.arange(5.0).reshape(1, 5, 1)
    >>> lay.unpack(x)[..., 0].tolist()
    [[0.0, 1.0, 2.0], [3.0, 4.0, 0.0]]
    >>> bool(torch.equal(lay.pack(lay.unpack(x)), x))
    True
    """

    source: torch.Tensor
    slot: torch.Tensor
    lengths: torch.Tensor
    rows: tuple[int, int]  # (B, L): the packed rows' leading axes
    longest: int  # Lmax

    @property
    def sequences(self) -> int:
        """S, the number of sequences (with at least one real position)."""
        return int(self.lengths.numel())

    @functools.cached_property  # asked for at every group's norm of every pass
    def mask(self) -> torch.Tensor:
        """(S, Lmax) bool: True where a slot of the unpacked view holds a real position."""
        return (self.source < self.rows[0] * self.rows[1]).reshape(self.sequences, self.longest)

    def unpack(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, ...) -> (S, Lmax, ...): sequence s in row s, from slot 0; empty slots zero."""
        rest = x.shape[2:]
        flat = x.reshape(-1, *rest)
        flat = torch.cat([flat, flat.new_zeros(1, *rest)])  # the empty slots' source
        return flat[self.source.to(x.device)].reshape(self.sequences, self.longest, *rest)

    def pack(self, z: torch.Tensor) -> torch.Tensor:
        """(S, Lmax, ...) -> (B, L, ...): each slot back at its row position; padding zero."""
        rest = z.shape[2:]
        flat = z.reshape(-1, *rest)
        flat = torch.cat([flat, flat.new_zeros(1, *rest)])  # what a position in no sequence gets
        return flat[self.slot.to(z.device)].reshape(*self.rows, *rest)


def starts(position_ids: torch.Tensor) -> torch.Tensor:
    """(B, L) bool: True where a sequence starts, at a row's first position or where a position
    id is not the previous one plus 1 (a restart at 0, as TRL's collators emit, or any jump).

    >>> starts(torch.tensor([[0, 1, 2, 0, 1, 5]])).int().tolist()
    [[1, 0, 0, 1, 0, 1]]
    """
    first = torch.ones_like(position_ids[:, :1], dtype=torch.bool)
    jumps = position_ids[:, 1:] != position_ids[:, :-1] + 1
    return torch.cat([first, jumps], dim=1)


def layout(position_ids: torch.Tensor, mask: torch.Tensor | None = None) -> Layout:
    """The layout of packed rows with these (B, L) position ids; `mask` (B, L), 0 where padded,
    leaves padded positions out of every sequence (a sequence of padding alone is none).

    >>> lay = layout(torch.tensor([[0, 1, 2, 0, 1, 2, 3, 4]]))
    >>> lay.lengths.tolist(), lay.longest
    ([3, 5], 5)
    >>> layout(torch.tensor([[0, 1, 0, 1]]), torch.tensor([[1, 1, 1, 0]])).lengths.tolist()
    [2, 1]
    """
    b, length = position_ids.shape
    device = position_ids.device
    # Sequences are numbered over the flattened rows: every row starts one, so none spans two.
    seq = starts(position_ids).flatten().long().cumsum(0) - 1
    real = torch.ones(b * length, dtype=torch.bool, device=device)
    if mask is not None:
        real = mask.to(device).flatten() != 0
    where = real.nonzero().flatten()  # the real positions, in row order
    # Renumbered without the sequences that padding alone made; ids grow along `where`.
    _, seq = torch.unique_consecutive(seq[where], return_inverse=True)
    lengths = torch.bincount(seq, minlength=int(seq.max()) + 1 if seq.numel() else 0)
    longest = max(int(lengths.max()) if lengths.numel() else 0, 1)
    # A position's offset in its sequence: its rank among the real positions minus its first's.
    first = lengths.cumsum(0) - lengths
    offset = torch.arange(where.numel(), device=device) - first[seq]
    target = seq * longest + offset
    empty = lengths.numel() * longest
    slot = torch.full((b * length,), empty, dtype=torch.long, device=device)
    slot[where] = target
    source = torch.full((empty,), b * length, dtype=torch.long, device=device)
    source[target] = where
    return Layout(source=source, slot=slot, lengths=lengths, rows=(b, length), longest=longest)
