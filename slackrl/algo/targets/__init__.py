"""Target-network update rules for member-batched parameters: Polyak averaging, t-soft, AT-soft and CAT-soft."""

from __future__ import annotations

from typing import Any, Sequence

import torch


@torch.no_grad()
def load_statistics(state: dict[str, Any], named: Sequence[tuple[str, Sequence[torch.Tensor]]]) -> None:
    """Copy ``state[name]`` into each named list of statistics tensors, checking counts and shapes first."""
    for key, mine in named:
        theirs = state[key]
        if len(theirs) != len(mine):
            raise ValueError(f"state[{key!r}] holds {len(theirs)} tensors, expected {len(mine)}")
        for dst, src in zip(mine, theirs):
            if dst.shape != src.shape:
                raise ValueError(f"state[{key!r}] shape {tuple(src.shape)} != {tuple(dst.shape)}")
            dst.copy_(src)
