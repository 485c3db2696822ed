"""precision = "bf16": bf16 matmuls from cached copies of the float32 master weights, equal to autocast's, and
the copies follow every change of the weights (optimiser steps, target updates, checkpoint loads)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from slackrl.algo.buffer import Batch
from slackrl.algo.learner import Learner
from slackrl.algo.nets import BatchedLinear, member_generators
from slackrl.algo.optim.adam import BatchedAdam
from slackrl.algo.optim.adaterm import AdaTerm
from slackrl.algo.targets.polyak import PolyakTarget
from slackrl.config import TrainConfig

BF16 = torch.bfloat16


def layer(seed: int = 0) -> BatchedLinear:
    lin = BatchedLinear(3, 2, 7, 5)
    lin.reset_parameters(member_generators([seed, seed + 1, seed + 2], 0))
    return lin


def fresh_bf16_output(lin: BatchedLinear, x: torch.Tensor) -> torch.Tensor:
    """What autocast computes: the weights as they are now, cast to bf16."""
    with torch.no_grad(), torch.autocast("cpu", dtype=BF16):
        return torch.baddbmm(lin.bias.view(6, 1, 5), x, lin.weight.view(6, 7, 5))


def test_bf16_layer_equals_autocast_forward_and_backward():
    x = torch.randn(6, 4, 7)
    reference, cached = layer(), layer()
    x_ref, x_new = x.clone().requires_grad_(), x.clone().requires_grad_()
    with torch.autocast("cpu", dtype=BF16):
        y_ref = reference(x_ref)
    cached.compute_dtype = BF16
    y_new = cached(x_new)
    assert y_new.dtype == BF16 and torch.equal(y_new, y_ref)
    grad_out = torch.randn(6, 4, 5)
    (y_ref.float() * grad_out).sum().backward()
    (y_new.float() * grad_out).sum().backward()
    for a, b in [(reference.weight.grad, cached.weight.grad), (reference.bias.grad, cached.bias.grad), (x_ref.grad, x_new.grad)]:
        assert a.dtype == b.dtype == torch.float32 and torch.equal(a, b)


def adam_step(lin: BatchedLinear) -> None:
    opt = BatchedAdam(lin.parameters(), lr=0.1)
    for p in lin.parameters():
        p.grad = torch.randn_like(p)
    opt.step()


def adaterm_step(lin: BatchedLinear) -> None:
    opt = AdaTerm(list(lin.parameters()), lr=0.1)
    for _ in range(5):  # its first steps are tiny (below bf16's resolution)
        for p in lin.parameters():
            p.grad = torch.randn_like(p)
        opt.step()


def polyak_step(lin: BatchedLinear) -> None:
    online = layer(seed=10)
    PolyakTarget(list(online.parameters()), list(lin.parameters()), tau=0.5).update()


def masked_polyak_step(lin: BatchedLinear) -> None:
    online = layer(seed=10)
    PolyakTarget(list(online.parameters()), list(lin.parameters()), tau=0.5).update(active=torch.tensor([True, False, True]))


def load_other(lin: BatchedLinear) -> None:
    lin.load_state_dict(layer(seed=20).state_dict())


@pytest.mark.parametrize("change", [adam_step, adaterm_step, polyak_step, masked_polyak_step, load_other])
def test_bf16_copies_follow_every_change_of_the_weights(change):
    x = torch.randn(6, 4, 7)
    lin = layer()
    lin.compute_dtype = BF16
    with torch.no_grad():
        assert torch.equal(lin(x), fresh_bf16_output(lin, x))
    weights = [p.detach().clone() for p in lin.parameters()]
    change(lin)
    assert not all(torch.equal(a, b) for a, b in zip(weights, lin.parameters()))
    with torch.no_grad():
        assert torch.equal(lin(x), fresh_bf16_output(lin, x))
    assert torch.equal(lin(x), fresh_bf16_output(lin, x))  # and with autograd on


def test_bf16_learner_update_is_finite_and_close_to_fp32():
    """The first update from one initialisation: bf16 losses within a few percent of fp32's, α moves the same way."""
    M, B = 2, 64
    g = torch.Generator().manual_seed(0)
    batch = Batch(obs=torch.randn(M, B, 5, generator=g), act=torch.rand(M, B, 2, generator=g) * 2 - 1,
                 rew=torch.randn(M, B, generator=g), next_obs=torch.randn(M, B, 5, generator=g), term=torch.zeros(M, B))
    active = np.ones(M, dtype=bool)
    out, alphas = {}, {}
    for precision in ("fp32", "bf16"):
        config = dataclasses.replace(TrainConfig(), hidden=(64, 64), batch_size=B, precision=precision)
        learner = Learner(config, 5, 2, [0, 1], ["sac", "slack"])
        actions, log_pi = learner.act(batch.obs[:, 0].numpy(), active)
        assert actions.dtype == np.float32 and np.all(np.abs(actions) < 1) and np.isfinite(log_pi).all()
        out[precision] = learner.update(batch, active)
        alphas[precision] = learner.alpha()
    for name in ("critic_loss", "actor_loss", "alpha_loss"):
        fp32, bf16 = getattr(out["fp32"], name), getattr(out["bf16"], name)
        assert torch.isfinite(bf16).all()
        torch.testing.assert_close(bf16, fp32, rtol=0.05, atol=0.05)
    assert np.array_equal(np.sign(alphas["bf16"] - 1.0), np.sign(alphas["fp32"] - 1.0))
