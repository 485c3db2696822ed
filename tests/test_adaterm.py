"""AdaTerm: hand-computed steps, member independence, the active mask, members-vs-lone-run, learning."""

from __future__ import annotations

import math

import pytest
import torch

from slackrl.algo.optim.adaterm import AdaTerm


def _assert_state(opt, p, theta, m, v, nu, t):
    st = opt.state[p]
    kw = dict(rtol=1e-12, atol=0.0)
    torch.testing.assert_close(p.detach()[0], torch.tensor(theta, dtype=torch.float64), **kw)
    torch.testing.assert_close(st["exp_avg"][0], torch.tensor(m, dtype=torch.float64), **kw)
    torch.testing.assert_close(st["exp_var"][0], torch.tensor(v, dtype=torch.float64), **kw)
    torch.testing.assert_close(st["dof"], torch.tensor([nu], dtype=torch.float64), **kw)
    assert st["step"].tolist() == [float(t)]


@pytest.mark.parametrize("whole_tensor_step", [False, True], ids=["eager", "whole-tensor"])
def test_two_steps_on_a_2_vector_match_the_equations_worked_by_hand(whole_tensor_step: bool) -> None:
    """Both formulations: the eager block-wise step and the whole-tensor one that ``compile = "on"`` fuses.

    eps = 0.1, lr = 0.1, β₁ = β₂ = β_ν = 0.9, k = 1; θ₀ = (1, −0.5), g₁ = (0.3, 0.1), g₂ = (−0.1, 0.2).

    The numbers were worked out from AdaTerm's update equations in 40-digit arithmetic, and the authors' public
    reference implementation (kbys-t/adaterm) computes the same to the last digit; tiny = 2⁻¹²⁶ bounds w_ν as there.
    """
    p = torch.tensor([[1.0, -0.5]], dtype=torch.float64, requires_grad=True)
    opt = AdaTerm([p], lr=0.1, eps=0.1)
    if whole_tensor_step:
        opt.use_whole_steps(opt.whole_steps())
    # step 1, from m = 0, v = ε² = 0.01, ν = k + ε = 1.1:
    #   s = (g − m)² = (0.09, 0.01); D = (0.09/0.01 + 0.01/0.01)/2 = 5
    #   w = 2.1/6.1 = 0.344262…; τ = w/w_max = 1.1/6.1 = 0.180327…; τ₁ = τ₂ = 0.0180327868852459
    #   Δs = max(ε², (s − D v)/ν) = max(0.01, (0.04, −0.04)/1.1) = (0.0363636…, 0.01)
    #   m = τ₁ g = (0.00540983606557377, 0.00180327868852459)
    #   v = (1 − τ₂) 0.01 + τ₂ (s + Δs) = (0.0120983606557377, 0.01018032786885246)
    #   w_ν = w − ln w = 1.410613721531855; τ_ν = w_ν/(−ln tiny) · 0.1 = 0.00161514715925709
    #   ν* = 1.1 + (1 − 1/1.1)(1.1 + 3.1/2.1)/w_ν = 1.266026411500383 → ν = 1.100268157086896
    #   θ = θ₀ − 0.1 (m/0.1)/√(v/0.1) = (0.9844467611506632, −0.5056517373062927)
    p.grad = torch.tensor([[0.3, 0.1]], dtype=torch.float64)
    opt.step()
    _assert_state(opt, p, [0.9844467611506632, -0.5056517373062927], [0.00540983606557377, 0.00180327868852459],
                  [0.0120983606557377, 0.01018032786885246], 1.100268157086896, 1)
    # step 2: s = (g₂ − m)² = (0.01111123353937114, 0.03928194033861865); D = 2.388510344654409
    #   w = 0.6020067356063502; τ₁ = τ₂ = 0.03153734628144879; Δs = (0.01, 0.0136022494293716)
    #   w_ν = 1.109493380627392; τ_ν = 0.001270365554071642; ν* = 1.311618045272595
    #   bias corrections 1 − 0.9² = 0.19 for both moments
    p.grad = torch.tensor([[-0.1, 0.2]], dtype=torch.float64)
    opt.step()
    _assert_state(opt, p, [0.9801471889099539, -0.5228612386114538], [0.002085489564103021, 0.008053877320372392],
                  [0.01238260274885953, 0.01152709434912074], 1.100536648704704, 2)


def test_first_step_at_the_default_eps_is_all_but_excluded() -> None:
    """Defaults (lr = 1e-3, eps = 1e-5): v starts at ε² = 1e-10, so any first gradient is an outlier.

    θ₀ = (1, −0.5), g = (0.3, 0.1): D = (0.09 + 0.01)/1e-10/2 = 5e8, τ = ν/(ν + D) = 2.00001999599992e-9, so
    m moves by τ₁ g only; Δs = (0.03999960000399996, 1e-10); w_ν = 19.33696648183906; ν* = 1.000011292851442.
    (Worked by hand from the update equations; the authors' reference implementation gives the same numbers.)
    """
    p = torch.tensor([[1.0, -0.5]], dtype=torch.float64, requires_grad=True)
    opt = AdaTerm([p])
    p.grad = torch.tensor([[0.3, 0.1]], dtype=torch.float64)
    opt.step()
    _assert_state(opt, p, [0.999999983096758, -0.5000000062623049], [6.00005998799976e-11, 2.00001999599992e-11],
                  [1.260001799279989e-10, 1.020000199959999e-10], 1.000010028624701, 1)


def test_first_step_literal_numbers() -> None:
    """eps = 0.1, lr = 0.1, g = (0.1, −0.2, 0.3): the first step worked out term by term."""
    eps, lr = 0.1, 0.1
    p = torch.tensor([[1.0, 2.0, -1.0]], dtype=torch.float64, requires_grad=True)
    opt = AdaTerm([p], lr=lr, eps=eps)
    p.grad = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    opt.step()
    # s = g² = (0.01, 0.04, 0.09); v₀ = 0.01 → D = (1 + 4 + 9)/3 = 14/3; ν₀ = 1.1
    # τ = w/w_max = ν₀/(ν₀ + D) = 1.1/5.7666… = 0.190751445086705; τ₁ = τ₂ = 0.0190751445086705
    # m = τ₁ g = (0.001907514450867052, −0.003815028901734104, 0.005722543352601156)
    # Δs = max(0.01, (s − D·0.01)/1.1) = (0.01, 0.01, (0.09 − 0.046667)/1.1 = 0.03939393939393939)
    # v = (1 − τ₂)·0.01 + τ₂ (s + Δs) = (0.01019075144508671, 0.01076300578034682, 0.01227745664739884)
    # θ = θ₀ − 0.1 (m/0.1)/√(v/0.1) = (0.9940246309654988, 2.011628696760756, −1.016331831360486)
    # ν: w = 2.1/5.7667 = 0.36416; w_ν = w − ln w = 1.374318717817229; its rate is normalised by
    # −ln(tiny) ≈ 87.34 (> w_max − ln w_max): τ_ν = 0.001573589522853805; ν* = 1.270411077985682
    _assert_state(opt, p, [0.9940246309654988, 2.011628696760756, -1.016331831360486],
                  [0.001907514450867052, -0.003815028901734104, 0.005722543352601156],
                  [0.01019075144508671, 0.01076300578034682, 0.01227745664739884], 1.100268157086896, 1)
    assert opt.state[p]["dof"].item() >= 1.0 + eps  # ν* ≥ k + ε, so ν never falls below its initial value k + ε


def _random_grads(steps: int, members: int, shape: tuple[int, ...], seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn((members, *shape), generator=gen) for _ in range(steps)]


def _run(init: torch.Tensor, grads: list[torch.Tensor], active: torch.Tensor | None = None, **kw):
    p = init.clone().requires_grad_(True)
    opt = AdaTerm([p], **kw)
    for g in grads:
        p.grad = g.clone()
        opt.step(active=active)
    return p.detach(), opt.state[p]


def test_member_unaffected_by_other_members_outliers() -> None:
    init = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(1))
    grads = _random_grads(15, 3, (4, 5))
    wild = []
    for i, g in enumerate(grads):
        g = g.clone()
        g[0] *= 1e15 if i % 3 == 0 else -7.0
        g[2] = 1e6 * torch.sign(g[2]) + (i % 2) * 1e12
        wild.append(g)
    p_a, st_a = _run(init, grads, lr=0.05)
    p_b, st_b = _run(init, wild, lr=0.05)
    assert torch.equal(p_a[1], p_b[1])
    for key in ("exp_avg", "exp_var", "dof", "step"):
        assert torch.equal(st_a[key][1], st_b[key][1]), key
    assert not torch.equal(p_a[0], p_b[0]) and not torch.equal(p_a[2], p_b[2])


def test_inactive_member_and_its_state_do_not_change() -> None:
    init = torch.randn(3, 6, generator=torch.Generator().manual_seed(2))
    grads = _random_grads(5, 3, (6,))
    p = init.clone().requires_grad_(True)
    opt = AdaTerm([p], lr=0.05)
    for g in grads[:3]:
        p.grad = g.clone()
        opt.step()
    before = {k: v.clone() for k, v in opt.state[p].items()}
    p_before = p.detach().clone()
    active = torch.tensor([True, False, True])
    for g in grads[3:]:
        p.grad = g.clone() * torch.tensor([[1.0], [1e9], [1.0]])  # wild gradient on the frozen member
        opt.step(active=active)
    assert torch.equal(p.detach()[1], p_before[1])
    for key, value in opt.state[p].items():
        assert torch.equal(value[1], before[key][1]), key
    assert opt.state[p]["step"].tolist() == [5.0, 3.0, 5.0]
    assert not torch.equal(p.detach()[0], p_before[0])


def test_masked_members_match_unmasked_members() -> None:
    init = torch.randn(3, 6, generator=torch.Generator().manual_seed(3))
    grads = _random_grads(6, 3, (6,))
    p_all, _ = _run(init, grads, lr=0.05)
    p_mask, _ = _run(init, grads, active=torch.tensor([True, False, True]), lr=0.05)
    assert torch.equal(p_all[[0, 2]], p_mask[[0, 2]])
    assert torch.equal(p_mask[1], init[1])


def test_member_in_group_equals_lone_run_over_20_steps() -> None:
    init = torch.randn(4, 7, 3, generator=torch.Generator().manual_seed(4))
    grads = _random_grads(20, 4, (7, 3), seed=5)
    grads = [g * torch.tensor([1.0, 1e3, 0.01, 1e-3]).view(4, 1, 1) for g in grads]  # very different scales
    p_group, st_group = _run(init, grads, lr=0.01)
    for j in range(4):
        p_lone, st_lone = _run(init[j : j + 1], [g[j : j + 1] for g in grads], lr=0.01)
        assert torch.equal(p_group[j : j + 1], p_lone), j  # bit for bit
        for key in ("exp_avg", "exp_var", "dof", "step"):
            assert torch.equal(st_group[key][j : j + 1], st_lone[key]), (j, key)


def _after_outlier(big: float) -> tuple[torch.Tensor, dict, dict, torch.Tensor]:
    gen = torch.Generator().manual_seed(6)
    p = torch.zeros(1, 8, requires_grad=True)
    opt = AdaTerm([p], lr=0.01)
    for _ in range(300):
        p.grad = 1.0 + 0.1 * torch.randn(1, 8, generator=gen)
        opt.step()
    before = {k: v.clone() for k, v in opt.state[p].items()}
    p_before = p.detach().clone()
    p.grad = torch.full((1, 8), big)
    opt.step()
    return p.detach() - p_before, before, opt.state[p], p_before


def test_outlier_gradient_has_bounded_influence() -> None:
    """A gradient 10⁴ or 10⁸ times the usual one: m ignores it, v grows by a bounded factor, the step stays normal."""
    step4, before, after4, _ = _after_outlier(1e4)
    step8, _, after8, _ = _after_outlier(1e8)
    torch.testing.assert_close(after4["exp_avg"], before["exp_avg"], rtol=1e-6, atol=0.0)
    ratio = after4["exp_var"] / before["exp_var"]
    assert ratio.min().item() >= 1.0 and ratio.max().item() < 1.25  # Adam's v would grow ~10⁴-fold
    torch.testing.assert_close(after8["exp_var"], after4["exp_var"], rtol=1e-5, atol=0.0)
    torch.testing.assert_close(step8, step4, rtol=1e-4, atol=0.0)
    # the outlier step moves θ like the previous, ordinary steps did: lr · m̂/σ̂ with m ≈ 1, σ ≈ 0.12
    assert 0.05 < step4.abs().max().item() < 0.1
    assert after4["dof"].item() <= before["dof"].item()


def test_minimises_noisy_linear_regression() -> None:
    gen = torch.Generator().manual_seed(7)
    true = torch.tensor([[1.5, -2.0, 0.5, 3.0], [-1.0, 0.0, 2.0, 1.0]])  # two members, two problems
    theta = torch.zeros(2, 4, requires_grad=True)
    opt = AdaTerm([theta], lr=0.05)
    for _ in range(400):
        x = torch.randn(2, 32, 4, generator=gen)
        y = torch.einsum("mbd,md->mb", x, true) + 0.1 * torch.randn(2, 32, generator=gen)
        pred = torch.einsum("mbd,md->mb", x, theta)
        loss = ((pred - y) ** 2).mean(dim=1).sum()  # sum over members of each member's mean loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert (theta.detach() - true).abs().max().item() < 0.15


def test_minimises_quadratic_with_closure() -> None:
    target = torch.tensor([[3.0, -1.0, 0.25]])
    theta = torch.zeros(1, 3, requires_grad=True)
    opt = AdaTerm([theta], lr=0.05)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = ((theta - target) ** 2).sum()
        loss.backward()
        return loss

    first = closure().item()
    for _ in range(500):
        loss = opt.step(closure=closure)
    assert loss is not None and loss.item() < 1e-3 * first


def test_state_dict_round_trip_continues_identically() -> None:
    init = torch.randn(2, 5, generator=torch.Generator().manual_seed(8))
    grads = _random_grads(10, 2, (5,), seed=9)
    p_ref, _ = _run(init, grads, lr=0.05)
    p = init.clone().requires_grad_(True)
    opt = AdaTerm([p], lr=0.05)
    for g in grads[:5]:
        p.grad = g.clone()
        opt.step()
    saved, p_saved = opt.state_dict(), p.detach().clone()
    q = p_saved.clone().requires_grad_(True)
    opt2 = AdaTerm([q], lr=0.05)
    opt2.load_state_dict(saved)
    assert opt2.state[q]["dof"].shape == (2,) and opt2.state[q]["step"].shape == (2,)
    for g in grads[5:]:
        q.grad = g.clone()
        opt2.step()
    assert torch.equal(q.detach(), p_ref)


def test_rejects_bad_hyperparameters() -> None:
    p = torch.zeros(1, 2, requires_grad=True)
    for kw in (dict(k_dof=0.0), dict(k_dof=math.inf), dict(beta_dof=1.5), dict(eps=0.0), dict(betas=(1.0, 0.9))):
        with pytest.raises(ValueError):
            AdaTerm([p], **kw)


def _twin_grads(steps: int, outlier: bool) -> list[torch.Tensor]:
    """Gradients of one (M=2, C=2, 3, 4) twin-critic tensor; with ``outlier``, critic 1 of member 0 goes wild."""
    grads = _random_grads(steps, 2, (2, 3, 4), seed=10)
    if outlier:
        for i, g in enumerate(grads):
            g[0, 0] *= 1e12 if i % 2 else -1e6
    return grads


def test_outlier_in_critic_1_leaves_critic_2_as_if_alone() -> None:
    """The twin critics share one (M, 2, rows, cols) tensor, but each keeps its own D, w and ν."""
    init = torch.randn(2, 2, 3, 4, generator=torch.Generator().manual_seed(11))
    p_wild, st_wild = _run(init, _twin_grads(12, outlier=True), lr=0.05)
    p_calm, st_calm = _run(init, _twin_grads(12, outlier=False), lr=0.05)
    assert st_wild["dof"].shape == (2, 2)
    p_lone, st_lone = _run(init[:, 1:], [g[:, 1:] for g in _twin_grads(12, outlier=True)], lr=0.05)
    assert torch.equal(p_wild[:, 1:], p_lone)  # critic 2 steps exactly as if it were alone
    for key in ("exp_avg", "exp_var", "dof"):
        assert torch.equal(st_wild[key][:, 1:], st_lone[key]), key
    assert torch.equal(p_wild[1], p_calm[1]) and torch.equal(p_wild[0, 1], p_calm[0, 1])
    assert not torch.equal(p_wild[0, 0], p_calm[0, 0])


def test_the_whole_tensor_step_is_the_eager_step_bit_for_bit_in_float32() -> None:
    """The step ``compile = "on"`` fuses, run uncompiled, against the eager one: batched-layer (M, C, rows, cols),
    per-member (M,) and short tensors, gradients with outliers every 9th step, 60 steps, every state tensor equal."""
    def params() -> list[torch.Tensor]:
        gen = torch.Generator().manual_seed(1)
        shapes = [(3, 2, 17, 9), (3,), (3, 1, 1, 5)]
        return [torch.randn(shape, generator=gen).requires_grad_() for shape in shapes]

    eager_params, whole_params = params(), params()
    eager, whole = AdaTerm(eager_params, lr=1e-3), AdaTerm(whole_params, lr=1e-3)
    whole.use_whole_steps(whole.whole_steps())
    gen = torch.Generator().manual_seed(2)
    for step in range(60):
        for p, q in zip(eager_params, whole_params):
            p.grad = torch.randn(p.shape, generator=gen) * (30.0 if step % 9 == 0 else 1.0)
            q.grad = p.grad.clone()
        eager.step()
        whole.step()
    assert all(torch.equal(p, q) for p, q in zip(eager_params, whole_params))
    for p, q in zip(eager_params, whole_params):
        assert all(torch.equal(eager.state[p][key], whole.state[q][key]) for key in eager.state[p])
    start = 1.0 + 1e-5  # ν's start, k + ε
    assert float(eager.state[eager_params[0]]["dof"].max()) > start + 5e-7  # ν moved: its float64 chain was exercised
