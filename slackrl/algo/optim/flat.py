"""One flat vector for a list of member-batched tensors, so that a per-element rule runs as a few whole-vector ops.

AdaTerm applies the same element-wise recursion to every parameter tensor, with statistics (D, w, ν) per slice: per
(member, copy) of the batched layers' (M, C, rows, cols) tensors, per member otherwise
(:func:`~slackrl.algo.optim.base.stat_axes`). :class:`FlatLayout` lays the tensors end to end (each slice a
contiguous segment), and only the per-slice means loop over tensors, one op each. The element-wise ops are
memory-bound once the vectors outgrow the CPU's caches (a 12-member Hopper critic is 1.7 M floats per vector), so
they run block by block (:meth:`FlatLayout.blocks`, at most 256 KiB per vector): a block is whole slices of one
tensor seen as a (slices, elements) matrix, or one part of a slice too long for a block, so each per-slice
statistic broadcasts over its elements as a (slices, 1) column, with no per-element copy of it, and the block's
temporaries stay in cache. On an accelerator the whole vector is one block instead, each statistic gathered per
element (``FlatLayout(one_block=True)``). The element-wise arithmetic and each slice's mean are the same operations
on the same numbers as tensor by tensor, so the results are bit-identical.

The target rules do not use it: t-soft's and CAT-soft's few terms per tensor ran faster as they are (per tensor,
and ``torch._foreach_*``) than flattened, which adds a copy in and out of the flat vectors and the expansion of each
per-slice statistic over its elements.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch

from slackrl.algo.optim.base import stat_shape

CHUNK = 65_536
"""Most elements in one block of :meth:`FlatLayout.blocks` (256 KiB of float32: a few vectors' blocks fit in L2)."""


class Block(NamedTuple):
    """Elements ``lo:hi`` of a flat vector, seen as ``(rows, cols)``: ``rows`` slices (``first`` onwards) of
    ``cols`` elements each, or (``rows == 1``) ``cols`` elements of slice ``first``; or, with ``slice_of`` (each
    element's slice), the whole vector as one row of slices of any lengths."""

    lo: int
    hi: int
    first: int
    rows: int
    cols: int
    slice_of: torch.Tensor | None = None

    def of(self, flat: torch.Tensor) -> torch.Tensor:
        """This block of an element vector, as a (rows, cols) view."""
        return flat[self.lo : self.hi].view(self.rows, self.cols)

    def column(self, per_slice: torch.Tensor) -> torch.Tensor:
        """This block's slices' entries of a per-slice vector, broadcasting over the block: a (rows, 1) view, or
        with ``slice_of`` the entries gathered per element (1, cols)."""
        if self.slice_of is not None:
            return per_slice[self.slice_of].view(1, self.cols)
        return per_slice[self.first : self.first + self.rows].view(self.rows, 1)


class FlatLayout:
    """Where each tensor of a list, and each of its statistic slices, lies in one flat vector.

    ``one_block`` (default: on an accelerator, not on a CPU) makes :meth:`blocks` a single block over every tensor,
    its statistics gathered per element: a few large kernels and no loop over tensors, where kernel launches
    rather than cache misses are what costs."""

    def __init__(self, tensors: Sequence[torch.Tensor], one_block: bool | None = None) -> None:
        if not tensors:
            raise ValueError("FlatLayout needs at least one tensor")
        self.shapes = [tuple(t.shape) for t in tensors]
        self.stat_shapes = [stat_shape(t) for t in tensors]
        self.numels = [t.numel() for t in tensors]
        self.slice_counts = [math.prod(s) for s in self.stat_shapes]
        self.size, self.slices = sum(self.numels), sum(self.slice_counts)
        self.offsets = _offsets(self.numels)
        self.slice_offsets = _offsets(self.slice_counts)
        device = tensors[0].device
        members = [torch.arange(s[0], device=device).repeat_interleave(c // s[0]) for s, c in zip(self.stat_shapes, self.slice_counts)]
        self.slice_member = torch.cat(members)
        """The member of each slice, shape (slices,)."""
        self.slice_tensor = torch.cat([torch.full((c,), i, device=device) for i, c in enumerate(self.slice_counts)])
        """The index (into the tensor list) of each slice's tensor, shape (slices,)."""
        if one_block is None:
            one_block = device.type != "cpu"
        if one_block:
            lengths = torch.tensor([n // c for n, c in zip(self.numels, self.slice_counts)], device=device)
            slice_of = torch.arange(self.slices, device=device).repeat_interleave(lengths[self.slice_tensor])
            self._blocks = [Block(0, self.size, 0, 1, self.size, slice_of)]
        else:  # blocks sized for a CPU's caches
            self._blocks = [b for spans in zip(self.offsets, self.slice_offsets, self.slice_counts, self.numels)
                            for b in _tensor_blocks(*spans, CHUNK)]

    def blocks(self) -> list[Block]:
        """The blocks that cover the flat vector, in order (each at most ``CHUNK`` elements, or one in all)."""
        return self._blocks

    def flatten(self, tensors: Sequence[torch.Tensor | None], dtype: torch.dtype | None = None) -> torch.Tensor:
        """The tensors end to end in a new vector (zeros where a tensor is None)."""
        ref = next(t for t in tensors if t is not None)
        parts = [torch.zeros(n, dtype=ref.dtype, device=ref.device) if t is None else t.reshape(-1)
                 for t, n in zip(tensors, self.numels)]
        return torch.cat(parts).to(dtype or ref.dtype)

    def views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Each tensor's part of an element vector, in its own shape (views, so writes go through)."""
        return [flat[a:b].view(shape) for a, b, shape in zip(self.offsets, self.offsets[1:], self.shapes)]

    def stat_views(self, per_slice: torch.Tensor) -> list[torch.Tensor]:
        """Each tensor's part of a per-slice vector, in its statistic shape ((M,) or (M, C))."""
        spans = zip(self.slice_offsets, self.slice_offsets[1:], self.stat_shapes)
        return [per_slice[a:b].view(shape) for a, b, shape in spans]

    def slice_mask(self, members: torch.Tensor | None, tensors: torch.Tensor | None = None) -> torch.Tensor | None:
        """Per slice: its member is in ``members`` (bool (M,)) and its tensor in ``tensors`` (bool per tensor).

        None (every slice) when both are None.
        """
        if members is None and tensors is None:
            return None
        mask = torch.ones(self.slices, dtype=torch.bool, device=self.slice_member.device)
        if members is not None:
            mask = mask & torch.as_tensor(members, device=mask.device)[self.slice_member]
        if tensors is not None:
            mask = mask & tensors.to(mask.device)[self.slice_tensor]
        return mask


def _tensor_blocks(offset: int, first_slice: int, slices: int, numel: int, most: int) -> list[Block]:
    """Blocks of one tensor's ``slices`` equal slices (``numel`` elements from ``offset``), each ≤ ``most`` elements."""
    length = numel // slices
    if length > most:  # a slice longer than a block: its parts, one block each
        return [Block(offset + i * length + a, offset + i * length + min(a + most, length), first_slice + i, 1,
                      min(most, length - a))
                for i in range(slices) for a in range(0, length, most)]
    per_block = most // length
    return [Block(offset + r * length, offset + min(r + per_block, slices) * length, first_slice + r,
                  min(per_block, slices - r), length)
            for r in range(0, slices, per_block)]


def _offsets(sizes: Sequence[int]) -> list[int]:
    out = [0]
    for n in sizes:
        out.append(out[-1] + n)
    return out
