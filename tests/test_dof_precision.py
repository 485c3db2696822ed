"""The degrees of freedom ν of AdaTerm and of the AT-/CAT-soft target rule adapt in the dtype training runs in.

From ν = k + ε ≈ 1 a step moves ν by ~10⁻⁸–10⁻⁴, much of it below float32's spacing near 1 (1.2·10⁻⁷): kept in
the parameters' float32, ν froze at its first value. The reference for each float32 run is the same run in float64,
where every step resolves; ν's own recursion is checked by hand in test_adaterm.py and test_catsoft.py.
"""

from __future__ import annotations

import math

import pytest
import torch

from slackrl.algo.optim.adaterm import AdaTerm
from slackrl.algo.targets.catsoft import ATSoftTarget
from slackrl.config import build_config
from slackrl.experiments import Budget
from slackrl.records import ListSink
from slackrl.train.trainer import GroupSpec, MemberSpec, train_group

START = 1.0 + 1e-5
"""ν's start k + ε at the reference defaults."""


def _random_walk(dtype: torch.dtype, steps: int, beta_dof: float = 0.9) -> tuple[ATSoftTarget, torch.Tensor]:
    """AT-soft (τ = 0.05) on 16 weights whose online copy takes a Gaussian random walk (the same draws per dtype)."""
    gen = torch.Generator().manual_seed(0)
    online = torch.zeros(1, 16, dtype=dtype)
    rule = ATSoftTarget([online], [online.clone()], tau=0.05, beta_dof=beta_dof)
    for _ in range(steps):
        online += (0.01 * torch.randn(1, 16, generator=gen, dtype=torch.float64)).to(dtype)
        rule.update()
    return rule, online


def test_at_soft_nu_adapts_in_float32_as_in_float64() -> None:
    reference = _random_walk(torch.float64, 6000)[0].degrees_of_freedom()[0]
    rule = _random_walk(torch.float32, 6000)[0]
    nu = rule.degrees_of_freedom()[0]
    assert reference > 1.2  # the walk's deviations are like the past ones: the robustness relaxes
    assert nu == pytest.approx(reference, rel=0.01)
    assert rule.target[0].dtype == torch.float32 and rule.dof[0].dtype == torch.float64


def test_an_outlier_still_lowers_nu_in_float32() -> None:
    rule, online = _random_walk(torch.float32, 6000)
    before = rule.degrees_of_freedom()[0]
    online += 50.0
    rule.update()
    after = rule.degrees_of_freedom()[0]
    assert after < before - 1e-3, (before, after)  # far beyond float32's resolution


def test_at_soft_with_beta_dof_one_keeps_nu_at_its_start() -> None:
    rule = _random_walk(torch.float32, 300, beta_dof=1.0)[0]
    assert rule.degrees_of_freedom()[0] == pytest.approx(START, abs=1e-12)


def _adaterm_on_noise(dtype: torch.dtype, steps: int) -> AdaTerm:
    """AdaTerm at its defaults fed N(0, 1) gradients of a 64-weight tensor (the same draws per dtype)."""
    gen = torch.Generator().manual_seed(0)
    weights = torch.zeros(1, 64, dtype=dtype, requires_grad=True)
    opt = AdaTerm([weights])
    for _ in range(steps):
        weights.grad = torch.randn(1, 64, generator=gen, dtype=torch.float64).to(dtype)
        opt.step()
    return opt


def test_adaterm_nu_adapts_in_float32_as_in_float64() -> None:
    reference = _adaterm_on_noise(torch.float64, 5000).dof_statistics()[0].item()
    opt = _adaterm_on_noise(torch.float32, 5000)
    (nu,) = opt.dof_statistics()
    assert reference > START + 0.03
    assert nu.item() == pytest.approx(reference, rel=0.01)
    assert nu.dtype == torch.float64 and opt.state[opt.param_groups[0]["params"][0]]["exp_avg"].dtype == torch.float32


def test_training_records_each_members_nu(tmp_path) -> None:
    """A paper-preset run records the optimiser's and the target rule's ν per episode, and they move; a run with Adam
    and Polyak averaging records neither."""
    small = {"hidden": [16], "batch_size": 16, "learning_starts": 100, "checkpoint_every": 0, "precision": "fp32"}
    records = {}
    for preset, steps in (("paper", 400), ("sb3", 200)):
        sink = ListSink()
        spec = GroupSpec("Pendulum-v1", build_config(preset, small), Budget("steps", steps),
                         (MemberSpec(1, "sac", 0), MemberSpec(2, "slack", 1)), str(tmp_path / preset))
        train_group(spec, sink)
        records[preset] = [r.payload for r in sink.of_kind("episode")]
    paper = records["paper"]
    assert len(paper) == 4  # 2 episodes of 200 steps per member
    for row in paper:
        assert math.isfinite(row["nu_target"]) and row["nu_target"] >= START
    last = paper[-1]
    assert last["nu_optimizer"] > START + 1e-6 and last["nu_target"] > START + 1e-6  # beyond float32's resolution
    assert records["sb3"] and all("nu_optimizer" not in row and "nu_target" not in row for row in records["sb3"])
