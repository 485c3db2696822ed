"""t-soft target update (Kobayashi & Ilboudo, Neural Networks 2021, arXiv 2008.10861), member-batched."""

from __future__ import annotations

from typing import Any, Sequence

import torch

from slackrl.algo.optim.base import member_view, stat_mean, stat_shape, stat_view
from slackrl.algo.targets import load_statistics


class TSoftTarget:
    r"""Student-t robust replacement of Polyak averaging, per member and per parameter tensor (per critic).

    The soft update θ̄ ← (1 − τ) θ̄ + τ θ is the exponential-forgetting MLE of a normal mean; t-soft is the
    same estimator for a Student-t, so each new θ gets the weight w of a t-distribution. For one member's
    slice of a parameter tensor with d elements, target θ̄, online θ, element-wise scale σ² and weight sum W::

        Δ   = (θ − θ̄)²                                 element-wise
        D   = (1/d) Σ_i Δ_i / σ²_i                      dimension-normalised Mahalanobis distance
        w   = (ν + 1) / (ν + D)
        τ_t = w / (W + w)
        θ̄  ← (1 − τ_t) θ̄ + τ_t θ
        τ_σ = τ ν w / (ν + 1)                           (= τ ν / (ν + D) ≤ τ)
        σ² ← max(eps, (1 − τ_σ) σ² + τ_σ Δ)
        W  ← (1 − τ)(W + w)

    started from W = (1 − τ)/τ, the fixed point of the last line for w ≡ 1, and σ² = ``sigma2_init``.
    As ν → ∞, w → 1, τ_t → τ, and the update is exactly Polyak averaging. A step whose deviation is large
    compared with the past ones (D ≫ 1) gets w ≈ 0 and barely moves the target; consistent small steps get
    w up to (ν + 1)/ν and move it faster than Polyak.

    Defaults: ``nu = 1`` (heavy tails, Cauchy-like; ν is the DoF per dimension because D is normalised by d,
    the convention AdaTerm's ``k_dof = 1`` shares). ``tau`` is required, as for ``PolyakTarget``: it is the
    soft-update rate being replaced, e.g. SAC's 0.005. The paper's own hyper-parameter table could not be
    consulted when this was written; check these values against it before quoting them as the paper's.
    ``sigma2_init`` and the floor ``eps`` (which keeps D finite once a target has caught up exactly with a
    frozen online tensor) are numerical choices of this implementation.

    State (``sigma2`` like each target tensor, ``W`` of the statistic shape per tensor: (M, C) for the C
    critics' (M, C, rows, cols) tensors, so each critic's slices are separate tensors, see
    :func:`~slackrl.algo.optim.base.stat_axes`) keeps the leading member axis; members where ``active`` is False
    do not change at all.
    """

    def __init__(
        self,
        online: Sequence[torch.Tensor],
        target: Sequence[torch.Tensor],
        tau: float,
        nu: float = 1.0,
        *,
        sigma2_init: float = 1e-2,
        eps: float = 1e-12,
    ) -> None:
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1]: {tau}")
        if nu <= 0.0:
            raise ValueError(f"nu must be positive: {nu}")
        self.online = list(online)
        self.target = list(target)
        if len(self.online) != len(self.target):
            raise ValueError("online and target must hold the same number of tensors")
        self.tau = tau
        self.nu = nu
        self.eps = eps
        self.sigma2 = [torch.full_like(t, max(sigma2_init, eps)) for t in self.target]
        self.weight_sum = [
            torch.full(stat_shape(t), (1.0 - tau) / tau, dtype=t.dtype, device=t.device) for t in self.target
        ]

    @torch.no_grad()
    def update(self, active: torch.Tensor | None = None) -> None:
        """Move each target towards its online tensor for the members where ``active`` is True (all if None)."""
        nu, tau = self.nu, self.tau
        for theta, theta_bar, sigma2, weight_sum in zip(self.online, self.target, self.sigma2, self.weight_sum):
            delta = (theta - theta_bar).square()
            w = (nu + 1.0) / (nu + stat_mean(delta / sigma2))
            tau_t = stat_view(w / (weight_sum + w), theta_bar)
            tau_sigma = stat_view(tau * nu * w / (nu + 1.0), theta_bar)
            new_bar = theta_bar + tau_t * (theta - theta_bar)
            new_sigma2 = ((1.0 - tau_sigma) * sigma2 + tau_sigma * delta).clamp(min=self.eps)
            new_sum = (1.0 - tau) * (weight_sum + w)
            if active is None:
                theta_bar.copy_(new_bar)
                sigma2.copy_(new_sigma2)
                weight_sum.copy_(new_sum)
            else:
                keep = member_view(active, theta_bar)
                theta_bar.copy_(torch.where(keep, new_bar, theta_bar))
                sigma2.copy_(torch.where(keep, new_sigma2, sigma2))
                weight_sum.copy_(torch.where(stat_view(active, weight_sum), new_sum, weight_sum))

    def state_dict(self) -> dict[str, Any]:
        """Copies of the per-tensor scales ``sigma2`` and weight sums ``W`` (each with leading axis M)."""
        return {"sigma2": [s.clone() for s in self.sigma2], "W": [w.clone() for w in self.weight_sum]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_statistics(state, (("sigma2", self.sigma2), ("W", self.weight_sum)))
