"""AT-soft and CAT-soft: a hand-computed step, a float64 reference, ν on an outlier, consolidation, the Polyak limit, per-critic and
per-member independence, the active mask, the state round trip."""

from __future__ import annotations

import pytest
import torch

from slackrl.algo.targets.catsoft import ATSoftTarget
from slackrl.algo.targets.polyak import PolyakTarget


@pytest.mark.parametrize("lam", [0.0, 1.0, 0.5])
def test_one_update_matches_the_hand_computed_step(lam: float) -> None:
    """θ = (1, −2, 0.5), θ̄ = (0, −1, 0.5), σ² = 1, ν = k + ε = 1.1, τ = ε = 0.1, worked out by hand:
    Δ = (1, −1, 0), s = (1, 1, 0), D = 2/3; w = 2.1/(1.1 + 2/3) = 63/53, w_max = 2.1/1.1 = 21/11, κ = 33/53."""
    tau, eps = 0.1, 0.1
    online = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    target = torch.tensor([[0.0, -1.0, 0.5]], dtype=torch.float64)
    rule = ATSoftTarget([online], [target], tau=tau, consolidation=lam, eps=eps, sigma2_init=1.0)
    rule.update()
    kappa = 33 / 53
    kw = dict(rtol=1e-12, atol=1e-15)
    # θ̄ ← θ̄ + τκΔ: the target moves by 0.1 · 33/53 = 3.3/53 toward θ where they differ
    torch.testing.assert_close(target[0], torch.tensor([3.3 / 53, -1 - 3.3 / 53, 0.5], dtype=torch.float64), **kw)
    # θ ← θ − λτ(1 − κ)Δ = θ − λ · 0.1 · 20/53 · Δ
    torch.testing.assert_close(online[0], torch.tensor([1 - 2 * lam / 53, -2 + 2 * lam / 53, 0.5], dtype=torch.float64),
                               **kw)
    # σ² ← σ² + τκ(s + max(ε², (s − Dσ²)/ν) − σ²): (s − D)/ν = (1/3)/1.1 = 1/3.3 for the first two elements, so
    # σ² = 1 + 0.1 · 33/53 / 3.3 = 1 + 1/53; the third's floor ε² = 0.01 gives 1 + 0.1 · 33/53 · (0.01 − 1)
    state = rule.state_dict()
    torch.testing.assert_close(state["sigma2"][0][0], torch.tensor(
        [1 + 1 / 53, 1 + 1 / 53, 1 - 0.1 * kappa * 0.99], dtype=torch.float64), **kw)
    # ν: w_dof = w − ln w = 1.0158364, τ_dof = w_dof / max(w_max − ln w_max, −ln tiny₃₂ = 126 ln 2) · (1 − β_ν)
    # = 0.0011631287, ν's target (k + ε) + (1 − k/ν)(ν + (ν + 2)/(ν + 1))/w_dof = 1.3305481,
    # ν ← (1 − τ_dof) · 1.1 + τ_dof · 1.3305481 = 1.1002681570868966
    assert state["dof"][0].item() == pytest.approx(1.1002681570868966, rel=1e-12)


@pytest.mark.parametrize("lam", [0.0, 1.0])
def test_float32_weights_follow_the_float64_reference(lam: float) -> None:
    """Twenty updates of float32 weights track the same updates of float64 weights to float32's resolution."""
    gen = torch.Generator().manual_seed(3)
    start = torch.randn(2, 2, 3, 4, generator=gen, dtype=torch.float64)
    moves = [0.05 * torch.randn(2, 2, 3, 4, generator=gen, dtype=torch.float64) for _ in range(20)]
    runs = {}
    for dtype in (torch.float64, torch.float32):
        online, target = [start.to(dtype, copy=True)], [(start + 0.1).to(dtype)]
        rule = ATSoftTarget(online, target, tau=0.05, consolidation=lam)
        for move in moves:
            online[0].add_(move.to(dtype))
            rule.update()
        runs[dtype] = (online[0], target[0], rule.state_dict()["dof"][0])
    (on64, tg64, nu64), (on32, tg32, nu32) = runs[torch.float64], runs[torch.float32]
    assert tg32.dtype == torch.float32
    torch.testing.assert_close(tg32.double(), tg64, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(on32.double(), on64, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(nu32.double(), nu64, rtol=1e-5, atol=0.0)
    assert not torch.equal(tg64, start + 0.1)  # the target did move


def test_full_consolidation_closes_the_gap_at_rate_tau() -> None:
    """λ = 1: θ − θ̄ shrinks by exactly (1 − τ) per update, however the robust weight splits the move."""
    gen = torch.Generator().manual_seed(0)
    online = [torch.randn(2, 2, 3, 4, generator=gen, dtype=torch.float64)]
    target = [online[0] + torch.randn(2, 2, 3, 4, generator=gen, dtype=torch.float64)]
    rule = ATSoftTarget(online, target, tau=0.05, consolidation=1.0)
    for step in range(5):
        gap = online[0] - target[0]
        if step == 3:
            gap = gap + 100.0  # an outlier: the target refuses it, the main network comes back instead
            online[0].add_(100.0)
        rule.update()
        torch.testing.assert_close(online[0] - target[0], 0.95 * gap, rtol=1e-10, atol=1e-10)


def _drifting_run(steps: int, consolidation: float, jump: float | None = None, seed: int = 1):
    """A target that followed a slowly drifting online tensor for ``steps`` updates, then one jump of the online."""
    gen = torch.Generator().manual_seed(seed)
    online = [torch.randn(1, 16, generator=gen, dtype=torch.float64)]
    target = [online[0].clone()]
    rule = ATSoftTarget(online, target, tau=0.05, consolidation=consolidation)
    for _ in range(steps):
        online[0].add_(0.01 * torch.randn(1, 16, generator=gen, dtype=torch.float64))
        rule.update()
    before = dict(online=online[0].clone(), target=target[0].clone(), dof=rule.state_dict()["dof"][0].clone())
    if jump is not None:
        online[0].add_(jump)
        rule.update()
    return rule, online[0], target[0], before


def test_nu_grows_on_consistent_deviations_and_falls_on_an_outlier() -> None:
    rule, _, _, before = _drifting_run(300, consolidation=0.0, jump=None)
    # ν starts at k + ε; deviations like the past ones relax the robustness (AdaTerm's ν grows, slowly near k)
    assert before["dof"].item() > 2 * (1.0 + 1e-5) - 1.0
    rule, _, _, before = _drifting_run(300, consolidation=0.0, jump=50.0)
    assert rule.state_dict()["dof"][0].item() < before["dof"].item()  # an outlier makes it more robust


def test_outlier_barely_moves_the_target_and_consolidation_pulls_the_main_network_back() -> None:
    for consolidation in (0.0, 1.0):
        _, online, target, before = _drifting_run(300, consolidation=consolidation, jump=50.0)
        # Polyak would move the target by τ · 50 = 2.5; AT-soft and CAT-soft by a tiny fraction of that
        assert (target - before["target"]).abs().max().item() < 0.01 * 2.5
        pulled = before["online"] + 50.0 - online  # how far the main network came back toward θ̄
        if consolidation == 0.0:
            assert torch.equal(pulled, torch.zeros_like(pulled))  # AT-soft leaves the main network alone
        else:  # CAT-soft: back by λτ(1 − κ)Δ with κ ≈ 0, i.e. almost τΔ (Δ ≈ 50)
            gap = before["online"] + 50.0 - before["target"]
            assert ((pulled > 0.99 * 0.05 * gap) & (pulled <= 0.05 * gap)).all()


def test_huge_nu_is_polyak_averaging() -> None:
    gen = torch.Generator().manual_seed(2)
    online = [torch.randn(2, 2, 3, 3, generator=gen, dtype=torch.float64), torch.randn(2, 5, generator=gen, dtype=torch.float64)]
    target_a, target_p = [t.clone() for t in online], [t.clone() for t in online]
    rule = ATSoftTarget(online, target_a, tau=0.05, consolidation=1.0, k_dof=1e12, beta_dof=1.0)
    polyak = PolyakTarget(online, target_p, tau=0.05)
    for _ in range(30):
        for t in online:
            t.add_(0.05 * torch.randn(t.shape, generator=gen, dtype=torch.float64))
        rule.update()
        polyak.update()
    for a, b in zip(target_a, target_p):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def _twin_run(outlier: bool, consolidation: float, steps: int = 12):
    """Targets of one (M=2, C=2, 3, 4) twin tensor; with ``outlier``, critic 1 of member 0 jumps at step 5."""
    gen = torch.Generator().manual_seed(3)
    online = [torch.randn(2, 2, 3, 4, generator=gen), torch.randn(2, 2, 1, 4, generator=gen)]
    target = [t.clone() for t in online]
    rule = ATSoftTarget(online, target, tau=0.05, consolidation=consolidation)
    for step in range(steps):
        for t in online:
            t.add_(0.02 * torch.randn(t.shape, generator=gen))
            if outlier and step == 5:
                t[0, 0].add_(1e4)
        rule.update()
    return online, target, rule.state_dict()


@pytest.mark.parametrize("consolidation", [0.0, 1.0])
def test_outlier_in_critic_1_leaves_critic_2_as_if_alone(consolidation: float) -> None:
    online_w, target_w, state_w = _twin_run(True, consolidation)
    online_c, target_c, state_c = _twin_run(False, consolidation)
    # critic 2 (copy 1) of member 0, and both critics of member 1, are untouched by critic 1's outlier
    for a, b in zip(target_w + online_w, target_c + online_c):
        assert torch.equal(a[0, 1], b[0, 1]) and torch.equal(a[1], b[1])
    assert not torch.equal(target_w[0][0, 0], target_c[0][0, 0])
    for key in ("sigma2", "dof"):
        for a, b in zip(state_w[key], state_c[key]):
            assert torch.equal(a[0, 1], b[0, 1]) and torch.equal(a[1], b[1]), key
    # and critic 2 in the twin tensor steps exactly as a lone critic 2 (C = 1) with the same drift would
    gen = torch.Generator().manual_seed(3)
    full = [torch.randn(2, 2, 3, 4, generator=gen), torch.randn(2, 2, 1, 4, generator=gen)]
    lone_online = [t[:, 1:].clone() for t in full]
    lone_target = [t.clone() for t in lone_online]
    lone = ATSoftTarget(lone_online, lone_target, tau=0.05, consolidation=consolidation)
    for _ in range(12):
        for t, shape in zip(lone_online, [f.shape for f in full]):
            t.add_((0.02 * torch.randn(shape, generator=gen))[:, 1:])
        lone.update()
    for a, b in zip(target_w + online_w, lone_target + lone_online):
        assert torch.equal(a[:, 1:], b)


def test_inactive_member_and_its_main_network_do_not_change() -> None:
    gen = torch.Generator().manual_seed(4)
    online = [torch.randn(3, 2, 2, 5, generator=gen)]
    target = [online[0] + 0.1]
    rule = ATSoftTarget(online, target, tau=0.1, consolidation=1.0)
    rule.update()
    online[0].add_(torch.randn(3, 2, 2, 5, generator=gen))
    before_online, before_target = online[0][1].clone(), target[0][1].clone()
    snapshot = target[0].clone()
    before_state = {k: [v[1].clone() for v in vs] for k, vs in rule.state_dict().items()}
    for _ in range(3):
        rule.update(active=torch.tensor([True, False, True]))
    assert torch.equal(online[0][1], before_online) and torch.equal(target[0][1], before_target)
    for key, values in rule.state_dict().items():
        assert torch.equal(values[0][1], before_state[key][0]), key
    moved = [not torch.equal(target[0][m], snapshot[m]) for m in range(3)]
    assert moved == [True, False, True]  # the active members' targets did move


def test_member_in_group_equals_lone_member() -> None:
    gen = torch.Generator().manual_seed(5)
    init = [torch.randn(3, 2, 2, 3, generator=gen), torch.randn(3, 4, generator=gen)]
    drifts = [[torch.randn(t.shape, generator=gen) * s for t, s in zip(init, (0.01, 10.0))] for _ in range(15)]
    online = [t.clone() for t in init]
    target = [t.clone() for t in init]
    group = ATSoftTarget(online, target, tau=0.05, consolidation=1.0)
    for step in drifts:
        for t, d in zip(online, step):
            t.add_(d)
        group.update()
    for j in range(3):
        lone_online = [t[j : j + 1].clone() for t in init]
        lone_target = [t.clone() for t in lone_online]
        lone = ATSoftTarget(lone_online, lone_target, tau=0.05, consolidation=1.0)
        for step in drifts:
            for t, d in zip(lone_online, step):
                t.add_(d[j : j + 1])
            lone.update()
        for a, b in zip(target + online, lone_target + lone_online):
            assert torch.equal(a[j : j + 1], b), j


def test_state_round_trip_continues_identically() -> None:
    gen = torch.Generator().manual_seed(6)
    init = [torch.randn(2, 2, 3, 3, generator=gen)]
    drifts = [0.05 * torch.randn(2, 2, 3, 3, generator=gen) for _ in range(8)]

    def run(split: bool):
        online, target = [init[0].clone()], [init[0].clone()]
        rule = ATSoftTarget(online, target, tau=0.05, consolidation=1.0)
        for i, d in enumerate(drifts):
            if split and i == 4:
                saved = rule.state_dict()
                rule = ATSoftTarget(online, target, tau=0.05, consolidation=1.0)
                rule.load_state_dict(saved)
            online[0].add_(d)
            rule.update()
        return online[0], target[0]

    for a, b in zip(run(False), run(True)):
        assert torch.equal(a, b)


def test_rejects_bad_arguments() -> None:
    t = [torch.zeros(1, 2)]
    for kw in (dict(tau=0.0), dict(tau=0.1, consolidation=-1.0), dict(tau=0.1, k_dof=0.0), dict(tau=0.1, eps=0.0)):
        with pytest.raises(ValueError):
            ATSoftTarget(t, [x.clone() for x in t], **kw)


def test_a_members_cat_soft_state_survives_its_checkpoint() -> None:
    """A member's σ² and ν travel with its checkpoint into another group's slot."""
    import numpy as np

    from slackrl.config import build_config
    from slackrl.train.checkpoint import learner_member_state, load_learner_member_state
    from tests.helpers import run_updates

    config = build_config("paper", {"hidden": [8], "batch_size": 16, "l2c2": False, "target_update": "cat-soft"})
    learner, _ = run_updates(config, [31, 32], ["slack", "sac"], 4)
    saved = learner_member_state(learner, 1)
    fresh, _ = run_updates(config, [40, 41, 42], ["sac", "sac", "slack"], 1)
    load_learner_member_state(fresh, 2, saved)
    mine, theirs = learner.target_update.state_dict(), fresh.target_update.state_dict()
    for key in ("sigma2", "dof"):
        for a, b in zip(mine[key], theirs[key]):
            assert torch.equal(a[1], b[2]), key
    assert np.isfinite(mine["dof"][0][1].numpy()).all()
    assert not torch.equal(mine["dof"][0][1], torch.full_like(mine["dof"][0][1], 1.0 + 1e-5))  # ν did move
