"""Member-batched networks: every weight has a leading member axis M, so M runs share one forward pass.

A batched linear layer holds W of shape (M, C, in, out) and b of shape (M, C, 1, out), C copies per member
(C critics, 2 by default: SAC's twins). Inputs are (M, C, B, in); each layer is one ``torch.baddbmm`` over M·C matrices.
Each member's weights are initialised from that member's own seed, so a member's network does not
depend on which group it trains in.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from slackrl.algo.squash import Squash


def member_generators(seeds: Sequence[int], stream: int) -> list[torch.Generator]:
    """One CPU generator per member for a named ``stream`` (e.g. one per network), derived from its seed."""
    gens = []
    for seed in seeds:
        state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(2, dtype=np.uint64)
        gens.append(torch.Generator().manual_seed(int(state[0] >> np.uint64(1))))
    return gens


def member_draws(gens: Sequence[torch.Generator], active: np.ndarray, shape: tuple[int, ...],
                 draw: Callable[[torch.Generator], torch.Tensor], device: torch.device) -> torch.Tensor:
    """(M, *shape) on ``device``: ``draw(gens[m])`` (a tensor of ``shape``) for each member m where ``active[m]``,
    zeros elsewhere, so no inactive member's stream moves. With every member active, one stack of the draws."""
    if active.all():
        return torch.stack([draw(g) for g in gens]).to(device)
    out = torch.zeros(len(gens), *shape, device=device)
    for m in np.flatnonzero(active):
        out[m] = draw(gens[int(m)]).to(device)
    return out


class _UseLowPrecisionCopy(torch.autograd.Function):
    """Forward: a ready low-precision copy of ``weight``; backward: the gradient, cast back, to ``weight`` itself
    (what autocast's cast does, without casting the weight again on every forward pass)."""

    @staticmethod
    def forward(ctx: Any, weight: torch.Tensor, copy: torch.Tensor) -> torch.Tensor:
        ctx.dtype = weight.dtype
        return copy.view_as(copy)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return grad.to(ctx.dtype), None


class BatchedLinear(nn.Module):
    """y = x W + b for each of M × C independent layers, computed in ``compute_dtype``.

    With ``compute_dtype = torch.bfloat16`` (precision "bf16") the matmul runs in bf16 while the float32 weights
    stay the master copy, as under autocast; but the bf16 copies are made once per change of the weights (an
    optimiser step, a target update: the tensors' version counters tell) rather than on every forward pass.
    An update reads the actor's weights three times and the critics' twice between steps. Code that writes the
    weights behind autograd's back (a fused kernel) must bump their version, as BatchedAdam does.
    """

    def __init__(self, members: int, copies: int, fan_in: int, fan_out: int) -> None:
        super().__init__()
        self.members, self.copies, self.fan_in, self.fan_out = members, copies, fan_in, fan_out
        self.weight = nn.Parameter(torch.empty(members, copies, fan_in, fan_out))
        self.bias = nn.Parameter(torch.empty(members, copies, 1, fan_out))
        self.compute_dtype = torch.float32
        self._copies: tuple[tuple[Any, ...], torch.Tensor, torch.Tensor] | None = None

    @torch.no_grad()
    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        """torch.nn.Linear's default init, U(−1/√in, 1/√in), drawn per member from ``gens[m]``."""
        bound = 1.0 / math.sqrt(self.fan_in)
        for m, gen in enumerate(gens):
            w = torch.rand(self.copies, self.fan_in, self.fan_out, generator=gen) * 2 * bound - bound
            b = torch.rand(self.copies, 1, self.fan_out, generator=gen) * 2 * bound - bound
            self.weight[m].copy_(w)
            self.bias[m].copy_(b)

    def _parameters_in(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight and bias as ``dtype``: the parameters themselves, or their cached copies."""
        if dtype == self.weight.dtype:
            return self.weight, self.bias
        if torch.compiler.is_compiling():  # in a compiled graph the cast fuses into its consumer: no cache to keep
            return self.weight.to(dtype), self.bias.to(dtype)
        key = (dtype, self.weight.device, self.weight._version, self.bias._version)
        if self._copies is None or self._copies[0] != key:
            self._copies = (key, self.weight.detach().to(dtype), self.bias.detach().to(dtype))
        _, weight, bias = self._copies
        if torch.is_grad_enabled() and self.weight.requires_grad:
            return (_UseLowPrecisionCopy.apply(self.weight, weight),  # type: ignore[no-untyped-call]
                    _UseLowPrecisionCopy.apply(self.bias, bias))  # type: ignore[no-untyped-call]
        return weight, bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x of shape (M·C, B, in), member-major, → a fresh (M·C, B, out) tensor in ``compute_dtype`` (not a
        view, so the in-place ReLU after it needs no autograd copy)."""
        mc = self.members * self.copies
        weight, bias = self._parameters_in(self.compute_dtype)
        x = x.to(self.compute_dtype)
        return torch.baddbmm(bias.view(mc, 1, self.fan_out), x, weight.view(mc, self.fan_in, self.fan_out))


def set_compute_dtype(module: nn.Module, dtype: torch.dtype) -> None:
    """Run every batched linear layer inside ``module`` in ``dtype`` (float32 or bfloat16)."""
    for layer in module.modules():
        if isinstance(layer, BatchedLinear):
            layer.compute_dtype = dtype


def _inverse_rms(x: torch.Tensor, eps: float) -> torch.Tensor:
    """r = (mean(x²) + eps)^(−1/2) over the last axis, kept as a (…, 1) column (F.rms_norm's numbers)."""
    return x.square().mean(-1, keepdim=True).add_(eps).rsqrt_()


def _rstd_slope(dot: torch.Tensor, rstd: torch.Tensor, dim: int) -> torch.Tensor:
    """−r³ · dot / D, in place on ``dot`` (Σ_d g ⊙ x per row): the coefficient of x in RMSNorm's input gradient."""
    return dot.mul_(rstd.pow(3)).div_(-dim)


class _RMSNormCPU(torch.autograd.Function):
    """x̂ = x · r, r = (mean(x²) + eps)^(−1/2) over the last axis, with a three-pass backward.

    Torch has no CPU kernel for RMSNorm's backward and differentiates its composite formula instead (pow, mean,
    rsqrt and each one's backward: about twice this one's time on a (12, 256, 256) activation). Here, with
    g = ∂L/∂x̂ and r's derivative −r³ x / D:  ∂L/∂x = r g − x · r³ mean(g ⊙ x).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, eps: float) -> torch.Tensor:
        rstd = _inverse_rms(x, eps)
        ctx.save_for_backward(x, rstd)
        return x * rstd

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        x, rstd = ctx.saved_tensors
        coef = _rstd_slope(torch.linalg.vecdot(grad, x, dim=-1).unsqueeze(-1), rstd, x.shape[-1])
        return torch.addcmul(grad * rstd, x, coef), None


class _RMSNormReLUCPU(torch.autograd.Function):
    """h = relu(x̂ ⊙ gain), x̂ = x · r as in :class:`_RMSNormCPU`, gain (N, 1, D) per row block, in one function.

    The same numbers forward as ``relu(rms_normalise(x) * gain)``, with one activation fewer kept for backward
    (x and h, not also x̂) and fewer passes over it: with gy = ∂L/∂h where h > 0 and t = gy ⊙ x,
    ∂L/∂gain = Σ_b r t and ∂L/∂x = r (gain ⊙ gy) − x · r³ mean(gain ⊙ t), both reductions as batched matmuls.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, gain: torch.Tensor, eps: float) -> torch.Tensor:
        rstd = _inverse_rms(x, eps)
        h = torch.mul(x, rstd).mul_(gain).relu_()
        ctx.save_for_backward(x, rstd, gain, h)
        return h

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        x, rstd, gain, h = ctx.saved_tensors
        gy = torch.ops.aten.threshold_backward(grad, h, 0.0)  # ReLU's own backward: grad where h > 0
        t = gy * x
        grad_gain = torch.bmm(rstd.transpose(1, 2), t)
        coef = _rstd_slope(torch.bmm(t, gain.transpose(1, 2)), rstd, x.shape[-1])
        return gy.mul_(gain).mul_(rstd).addcmul_(x, coef), grad_gain, None


def rms_normalise(x: torch.Tensor, eps: float) -> torch.Tensor:
    """x · rsqrt(mean(x²) + eps) over the last axis, without a gain (differentiable)."""
    if x.device.type == "cpu":
        out: torch.Tensor = _RMSNormCPU.apply(x, eps)  # type: ignore[no-untyped-call]
        return out
    return torch.nn.functional.rms_norm(x, x.shape[-1:], eps=eps)  # CUDA has a fused backward of its own


class BatchedRMSNorm(nn.Module):
    """RMSNorm (Zhang & Sennrich 2019) over the last axis, with a per-member, per-copy gain."""

    def __init__(self, members: int, copies: int, dim: int, eps: float | None = None) -> None:
        super().__init__()
        self.eps = eps if eps is not None else torch.finfo(torch.float32).eps
        self.weight = nn.Parameter(torch.ones(members, copies, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x of shape (M·C, B, dim)."""
        gain = self.weight.view(x.shape[0], 1, -1)
        return rms_normalise(x.float(), self.eps).to(x.dtype) * gain

    def relu(self, x: torch.Tensor) -> torch.Tensor:
        """relu(self(x)), as float32; on a CPU one fused function, bf16 activations upcast first (so x̂ ⊙ gain is
        not rounded to bf16 on the way: the next layer rounds its input once)."""
        if x.device.type == "cpu" and x.dtype in (torch.float32, torch.bfloat16) and self.weight.dtype == torch.float32:
            out: torch.Tensor = _RMSNormReLUCPU.apply(  # type: ignore[no-untyped-call]
                x.float(), self.weight.view(x.shape[0], 1, -1), self.eps)
            return out
        return torch.relu_(self(x))


class BatchedLayerNorm(nn.Module):
    """LayerNorm over the last axis with a per-member, per-copy gain and bias."""

    def __init__(self, members: int, copies: int, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(members, copies, 1, dim))
        self.bias = nn.Parameter(torch.zeros(members, copies, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x of shape (M·C, B, dim)."""
        y = torch.nn.functional.layer_norm(x.float(), x.shape[-1:], eps=self.eps).to(x.dtype)
        return y * self.weight.view(x.shape[0], 1, -1) + self.bias.view(x.shape[0], 1, -1)


def make_norm(kind: str, members: int, copies: int, dim: int) -> nn.Module:
    """The hidden-layer normalisation named by TrainConfig.norm."""
    if kind == "none":
        return nn.Identity()
    if kind == "rmsnorm":
        return BatchedRMSNorm(members, copies, dim)
    if kind == "layernorm":
        return BatchedLayerNorm(members, copies, dim)
    raise ValueError(f"unknown norm {kind!r}")


def normalised_relu(norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """relu(norm(x)), the ReLU in place (a fresh output would push the activations out of cache)."""
    if isinstance(norm, BatchedRMSNorm):
        return norm.relu(x)
    return torch.relu_(norm(x))


class BatchedMLP(nn.Module):
    """Linear → norm → ReLU for each hidden width, then a linear output layer."""

    def __init__(self, members: int, copies: int, fan_in: int, hidden: Sequence[int], fan_out: int, norm: str) -> None:
        super().__init__()
        widths = [fan_in, *hidden]
        self.hidden = nn.ModuleList(BatchedLinear(members, copies, a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.norms = nn.ModuleList(make_norm(norm, members, copies, w) for w in hidden)
        self.out = BatchedLinear(members, copies, widths[-1], fan_out)

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        for layer in [*self.hidden, self.out]:
            layer.reset_parameters(gens)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, C, B, in) → (M, C, B, out); the layers see (M·C, B, ·)."""
        m, c, batch, _ = x.shape
        h = x.reshape(m * c, batch, x.shape[-1])
        for layer, norm in zip(self.hidden, self.norms):
            h = normalised_relu(norm, layer(h))
        out: torch.Tensor = self.out(h)
        return out.view(m, c, batch, -1)


class Actor(nn.Module):
    """Squashed Gaussian policy: s → (μ, log σ); u ~ N(μ, σ²); a = squash(u)."""

    def __init__(
        self, members: int, obs_dim: int, act_dim: int, hidden: Sequence[int], norm: str, squash: Squash,
        log_std_min: float = -20.0, log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.net = BatchedMLP(members, 1, obs_dim, hidden, 2 * act_dim, norm)
        self.squash = squash
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        self.net.reset_parameters(gens)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """μ and log σ, each (M, B, |A|), for observations (M, B, obs_dim)."""
        out = self.net(obs.unsqueeze(1)).squeeze(1).float()
        mean, log_std = out.split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised a = squash(μ + σ ε) and ln π(a|s) = ln N(u) − Σ ln|da/du|, given ε ~ N(0, I)."""
        return self.sample_from(*self.distribution(obs), noise)

    def sample_from(self, mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sample` from an already computed μ and log σ."""
        u = mean + log_std.exp() * noise
        log_normal = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_pi = log_normal - self.squash.log_abs_det(u).sum(-1)
        return self.squash(u), log_pi

    def log_prob(self, mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) of the action a = squash(u), given its pre-squash value u: ln N(u; μ, σ²) − Σ ln|da/du|."""
        z = (u - mean) * torch.exp(-log_std)
        log_normal = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return log_normal - self.squash.log_abs_det(u).sum(-1)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The test action a = squash(μ(s))."""
        mean, _ = self.distribution(obs)
        return self.squash(mean)


class Critics(nn.Module):
    """Q_1 … Q_C (C = ``copies``; SAC's twins Q1, Q2 by default) as the copies of one batched MLP: (s, a) → (M, C, B)."""

    def __init__(self, members: int, obs_dim: int, act_dim: int, hidden: Sequence[int], norm: str, copies: int = 2) -> None:
        super().__init__()
        self.copies = copies
        self.net = BatchedMLP(members, copies, obs_dim + act_dim, hidden, 1, norm)

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        self.net.reset_parameters(gens)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1).unsqueeze(1).expand(-1, self.copies, -1, -1)
        q: torch.Tensor = self.net(x)
        return q.squeeze(-1).float()


class DeltaNet(nn.Module):
    """The slack network z(s); Δ(s) = Δ̄ · b(z(s)) with b the squash family's map onto [0, 1]."""

    def __init__(self, members: int, obs_dim: int, hidden: Sequence[int], norm: str, squash: Squash) -> None:
        super().__init__()
        self.net = BatchedMLP(members, 1, obs_dim, hidden, 1, norm)
        self.squash = squash

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        self.net.reset_parameters(gens)

    def forward(self, obs: torch.Tensor, delta_bar: torch.Tensor) -> torch.Tensor:
        """Δ(s) of shape (M, B) for obs (M, B, obs_dim) and per-member bounds Δ̄ (M,)."""
        z = self.net(obs.unsqueeze(1)).squeeze(1).squeeze(-1).float()
        return delta_bar[:, None] * self.squash.unit_interval(z)
