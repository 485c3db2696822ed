"""The flat (all tensors at once, chunked) AdaTerm, and t-soft, give bit for bit what each tensor gets alone."""

from __future__ import annotations

import torch

from slackrl.algo.optim import flat
from slackrl.algo.optim.adaterm import AdaTerm
from slackrl.algo.targets.tsoft import TSoftTarget

SHAPES = [(3, 2, 5, 7), (3, 2, 1, 7), (3,), (3, 4, 6), (3, 2, 9, 7)]


def _tensors(seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(s, generator=gen) for s in SHAPES]


def test_adaterm_on_all_tensors_equals_adaterm_on_each_alone(monkeypatch) -> None:
    """Several tensors in one flat vector, in 40-element chunks; masks and a missing gradient included."""
    monkeypatch.setattr(flat, "CHUNK", 40)  # many blocks, uneven last ones, a 63-element slice in two parts
    together = [p.clone().requires_grad_() for p in _tensors(0)]
    alone = [p.clone().requires_grad_() for p in _tensors(0)]
    opt = AdaTerm(together)
    singles = [AdaTerm([p]) for p in alone]
    gen = torch.Generator().manual_seed(1)
    for it in range(6):
        active = torch.tensor([True, it != 2, it % 2 == 0])
        for i, (a, b) in enumerate(zip(together, alone)):
            g = torch.randn(a.shape, generator=gen) * (30.0 if it == 3 else 1.0)  # an outlier step at it = 3
            a.grad, b.grad = (None, None) if (i == 1 and it == 4) else (g.clone(), g.clone())
        opt.step(active)
        for single in singles:
            single.step(active)
        for a, b, single in zip(together, alone, singles):
            assert torch.equal(a, b)
            for key in ("exp_avg", "exp_var", "dof", "step"):
                assert torch.equal(opt.state[a][key], single.state[b][key]), key
    assert opt.state[together[1]]["step"].tolist() == [5.0, 4.0, 2.0]  # no gradient at it = 4: no step


def test_blocks_cover_the_vector_in_order_within_single_tensors(monkeypatch) -> None:
    monkeypatch.setattr(flat, "CHUNK", 40)
    layout = flat.FlatLayout(_tensors(0))
    blocks = layout.blocks()
    assert [b.lo for b in blocks] == [0] + [b.hi for b in blocks[:-1]] and blocks[-1].hi == layout.size
    assert all(b.rows * b.cols == b.hi - b.lo <= 40 for b in blocks)
    # (3, 2, 5, 7): six 35-element slices, one per block; (3, 2, 9, 7): six 63-element slices, 40 + 23 each
    assert [(b.rows, b.cols) for b in blocks[:6]] == [(1, 35)] * 6
    assert [(b.rows, b.cols) for b in blocks[-12:]] == [(1, 40), (1, 23)] * 6
    # (3, 2, 1, 7): five 7-element slices fit in a block of 40, then the sixth; (3,): three 1-element slices
    assert [(b.rows, b.cols) for b in blocks[6:9]] == [(5, 7), (1, 7), (3, 1)]
    marks = torch.arange(layout.slices, dtype=torch.float32)
    for b in blocks:  # a block's column holds the slices its rows belong to
        assert b.column(marks).flatten().long().tolist() == list(range(b.first, b.first + b.rows))


def test_adaterm_state_round_trip_through_state_dict() -> None:
    params = [p.requires_grad_() for p in _tensors(2)]
    opt = AdaTerm(params)
    for p in params:
        p.grad = torch.ones_like(p)
    opt.step()
    saved = opt.state_dict()
    copy = [p.detach().clone().requires_grad_() for p in params]
    other = AdaTerm(copy)
    other.load_state_dict(saved)
    for p, q in zip(params, copy):
        p.grad, q.grad = torch.full_like(p, -2.0), torch.full_like(q, -2.0)
    opt.step()
    other.step()
    assert all(torch.equal(p, q) for p, q in zip(params, copy))


def test_tsoft_on_all_tensors_equals_tsoft_on_each_alone() -> None:
    online = _tensors(3)
    target_all = [t + 0.1 for t in online]
    target_one = [t.clone() for t in target_all]
    together = TSoftTarget(online, target_all, tau=0.05)
    singles = [TSoftTarget([o], [t], tau=0.05) for o, t in zip(online, target_one)]
    gen = torch.Generator().manual_seed(4)
    for it in range(5):
        for o in online:
            o.add_(torch.randn(o.shape, generator=gen) * (20.0 if it == 2 else 0.05))
        active = torch.tensor([True, it != 1, True])
        together.update(active)
        for single in singles:
            single.update(active)
        assert all(torch.equal(a, b) for a, b in zip(target_all, target_one))
    mine = together.state_dict()
    for i, single in enumerate(singles):
        theirs = single.state_dict()
        assert torch.equal(mine["sigma2"][i], theirs["sigma2"][0]) and torch.equal(mine["W"][i], theirs["W"][0])


def test_one_block_layout_gathers_each_elements_slice() -> None:
    """The accelerators' layout: one block over every tensor, a statistic's entry repeated over its slice's elements."""
    tensors = _tensors(0)
    layout = flat.FlatLayout(tensors, one_block=True)
    [block] = layout.blocks()
    assert (block.lo, block.hi, block.rows, block.cols) == (0, layout.size, 1, layout.size)
    marks = torch.arange(layout.slices, dtype=torch.float32)
    # slice lengths by hand: (3, 2, 5, 7) six of 35; (3, 2, 1, 7) six of 7; (3,) three of 1; (3, 4, 6) three of 24;
    # (3, 2, 9, 7) six of 63
    lengths = [35] * 6 + [7] * 6 + [1] * 3 + [24] * 3 + [63] * 6
    expected = [float(i) for i, n in enumerate(lengths) for _ in range(n)]
    assert block.column(marks).flatten().tolist() == expected


def test_adaterm_in_one_block_equals_adaterm_in_cache_sized_blocks(monkeypatch) -> None:
    """The same steps bit for bit whichever layout runs them; masks, an outlier and a missing gradient included."""
    from slackrl.algo.optim import adaterm

    monkeypatch.setattr(flat, "CHUNK", 40)
    blocked = [p.clone().requires_grad_() for p in _tensors(3)]
    whole = [p.clone().requires_grad_() for p in _tensors(3)]
    opt_blocked, opt_whole = AdaTerm(blocked), AdaTerm(whole)
    opt_blocked._flat_state(0)  # the layouts are made on first use: this one in 40-element blocks, the other in one
    monkeypatch.setattr(adaterm, "FlatLayout", lambda tensors: flat.FlatLayout(tensors, one_block=True))
    opt_whole._flat_state(0)
    gen = torch.Generator().manual_seed(4)
    for it in range(6):
        active = torch.tensor([it != 1, True, it % 2 == 1])
        for i, (a, b) in enumerate(zip(blocked, whole)):
            g = torch.randn(a.shape, generator=gen) * (30.0 if it == 2 else 1.0)
            a.grad, b.grad = (None, None) if (i == 3 and it == 4) else (g.clone(), g.clone())
        opt_blocked.step(active)
        opt_whole.step(active)
    assert len(opt_whole._flat[0].layout.blocks()) == 1 and len(opt_blocked._flat[0].layout.blocks()) > 5
    for a, b in zip(blocked, whole):
        assert torch.equal(a, b)
        for key in ("exp_avg", "exp_var", "dof", "step"):
            assert torch.equal(opt_blocked.state[a][key], opt_whole.state[b][key]), key


def test_adaterm_step_counts_written_from_outside_are_read_again() -> None:
    """Checkpoint code writes single members' step counts into the flat state; a step afterwards must use them, also
    when they leave the tensors' counts unequal (each tensor's 1 − βᵗ from its own count, as AdaTerm alone gets)."""
    together = [p.clone().requires_grad_() for p in _tensors(5)]
    alone = [p.clone().requires_grad_() for p in _tensors(5)]
    opt, singles = AdaTerm(together), [AdaTerm([p]) for p in alone]
    gen = torch.Generator().manual_seed(6)

    def step_both() -> None:
        for a, b in zip(together, alone):
            a.grad = torch.randn(a.shape, generator=gen)
            b.grad = a.grad.clone()
        opt.step()
        for single in singles:
            single.step()

    step_both()
    step_both()  # every tensor at 2 steps: the shared count
    for state in (opt.state[together[3]], singles[3].state[alone[3]]):
        state["step"][1] = 7.0  # member 1 of one tensor restored at another count
    step_both()
    assert opt.state[together[3]]["step"].tolist() == [3.0, 8.0, 3.0]
    for a, b in zip(together, alone):
        assert torch.equal(a, b)
    # the written count did change that member's step (else the check above would prove nothing)
    assert not torch.equal(together[3][1], _stepped_without_override())


def _stepped_without_override() -> torch.Tensor:
    """Member 1 of tensor 3 after the same three steps with no count written from outside."""
    params = [p.clone().requires_grad_() for p in _tensors(5)]
    opt = AdaTerm(params)
    gen = torch.Generator().manual_seed(6)
    for _ in range(3):
        for p in params:
            p.grad = torch.randn(p.shape, generator=gen)  # the same draws as the test above
        opt.step()
    return params[3][1]
