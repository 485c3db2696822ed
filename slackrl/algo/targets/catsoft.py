"""AT-soft and CAT-soft target updates (Kobayashi, arXiv 2202.12504 [23] of the slack paper), member-batched.

What [23] is, from its abstract: t-soft (Kobayashi & Ilboudo 2021, ``tsoft.py``) whose robustness, the degrees of
freedom ν, adapts by AdaTerm's rule instead of being a hyperparameter ("adaptive t-soft", AT-soft), plus a
*consolidation* that brings the main network back toward the target so that the target still matches it
asymptotically (CAT-soft). The equations below are AdaTerm's moment and DoF recursions (Ilboudo, Kobayashi &
Matsubara, arXiv 2201.06714, the ones in ``optim/adaterm.py``) with the target as the location estimate and the
online weights as the observation. Only [23]'s abstract could be read where this was written: its own equation
numbers, its consolidation term and its constants could not be checked, so every constant here is named below as
the project's choice and the consolidation is the project's reading of the abstract. Check them against [23]
before quoting them as the paper's.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Sequence

import numpy as np
import torch

from slackrl.algo.compiled import scratch_copy
from slackrl.algo.optim.adaterm import dof_step, robust_weight
from slackrl.algo.optim.base import member_medians, stat_mean, stat_shape
from slackrl.algo.targets import load_statistics


class ATSoftTarget:
    r"""AT-soft (``consolidation = 0``) and CAT-soft (``consolidation > 0``) for member-batched parameters.

    For one (member, critic) slice of one parameter tensor with d elements — target θ̄, online θ, element-wise
    scale σ², degrees of freedom ν — one update is (every right-hand side uses the previous state)::

        Δ   = θ − θ̄,   s = Δ²                           element-wise
        D   = (1/d) Σ_i s_i / σ²_i                       dimension-normalised Mahalanobis distance
        w   = (ν + 1)/(ν + D),   w_max = (ν + 1)/ν
        κ   = w / w_max ∈ (0, 1]                         how much of a normal step this deviation earns
        θ̄  ← θ̄ + τ κ Δ                                  AdaTerm's first moment with β₁ = 1 − τ
        σ² ← σ² + τ κ (s + max(ε², (s − D σ²)/ν) − σ²)   AdaTerm's second moment, same rate
        ν  ← AdaTerm's DoF step from w (k, β_ν)          ``optim.adaterm.dof_step``
        θ  ← θ − λ τ (1 − κ) Δ                           consolidation (CAT-soft; λ = ``consolidation``)

    A deviation like the past ones (D ≈ 1, κ near 1) moves the target almost as Polyak averaging would; an outlier
    (D ≫ 1, κ ≈ 0) leaves the target where it is and, with consolidation, pulls the main network back by the part
    of the step the target refused. With λ = 1 the gap θ − θ̄ shrinks by exactly τ per update whatever κ is, as
    under Polyak averaging, so the target matches the main network asymptotically. As ν → ∞, κ → 1 and both rules
    are Polyak averaging.

    Constants (all the project's choice; see the module docstring): τ is the soft-update rate being replaced
    (required, e.g. SAC's 0.005); σ² and D use the same rate τκ (t-soft's σ² rate has that form too);
    ``k_dof = 1``, ``beta_dof = 0.9`` and ``eps = 1e-5`` are AdaTerm's reference defaults (ν starts at k + ε, the
    variance floor is ε²). σ² starts at ``sigma2_init = 1e-2``, t-soft's start in ``tsoft.py``: large against the
    deviations of a target that has just been copied, so the first updates count as normal ones (D ≪ 1, κ near 1)
    while σ² comes down to the deviations' own scale. Starting it at the first deviation instead (one optimiser
    step, ~1e-6 per weight) froze the target: the gap θ − θ̄ then grows for ~1/τ updates while σ² can only follow
    at rate τκ, so D reached 10⁵–10⁶ and κ stayed below 0.01 for ~2000 updates of Pendulum, and consolidation
    dragged the critics back to the frozen target; neither AT-soft nor CAT-soft then learned it in 6000 steps.

    **How AT-soft with ν fixed (``beta_dof = 1``) differs from t-soft** (``tsoft.py``, same ν, τ and σ² start):

    - the rate: AT-soft moves θ̄ by τκ = τ w/w_max, AdaTerm's normalised weight (τ at most, τ for D → 0);
      t-soft by w/(W + w) with the weight sum W ← (1 − τ)(W + w), which is τ for w ≡ 1 and up to τ(ν + 1)/ν for
      D → 0 (2τ at ν = 1). From a fresh copy (D ≈ 0) t-soft's first step is about twice AT-soft's;
    - σ²: AT-soft's recursion is AdaTerm's (rate τκ, the extra max(ε², (s − Dσ²)/ν) term), t-soft's is
      (1 − τ_σ)σ² + τ_σ s with τ_σ = τνw/(ν + 1), floored at its ``eps``.

    So AT-soft is "t-soft with AdaTerm's update rule" ([23]'s abstract), not t-soft plus a moving ν; the ablation
    steps through them one change at a time: t-soft → AT-soft with ν fixed (the rule's form) → AT-soft (ν adapts)
    → CAT-soft (consolidation).

    ν and the per-slice chain that moves it (w, w_max, the DoF rate) are float64 whatever the parameters' dtype, as
    in ``optim/adaterm.py``: from ν ≈ 1 its steps are below float32's resolution.

    Statistics are per (member, copy) for the batched layers' (M, C, rows, cols) tensors — Q1 and Q2 are separate
    tensors — and per member otherwise (:func:`~slackrl.algo.optim.base.stat_axes`); members where ``active`` is
    False do not change, nor do their main networks. The update runs on all tensors at once (``torch._foreach_*``
    and one flat vector of the per-slice statistics), not tensor by tensor.
    """

    def __init__(
        self,
        online: Sequence[torch.Tensor],
        target: Sequence[torch.Tensor],
        tau: float,
        consolidation: float = 0.0,
        *,
        k_dof: float = 1.0,
        beta_dof: float = 0.9,
        eps: float = 1e-5,
        sigma2_init: float = 1e-2,
    ) -> None:
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1]: {tau}")
        if not (consolidation >= 0.0 and math.isfinite(consolidation)):
            raise ValueError(f"consolidation must be a finite number >= 0: {consolidation}")
        if not 0.0 < k_dof < math.inf:
            raise ValueError(f"k_dof must be positive and finite: {k_dof}")
        if not 0.0 <= beta_dof <= 1.0:
            raise ValueError(f"invalid beta_dof: {beta_dof}")
        if eps <= 0.0:
            raise ValueError(f"invalid eps: {eps}")
        if not 0.0 < sigma2_init < math.inf:
            raise ValueError(f"sigma2_init must be positive and finite: {sigma2_init}")
        self.online = list(online)
        self.target = list(target)
        if len(self.online) != len(self.target) or not self.target:
            raise ValueError("online and target must hold the same (non-zero) number of tensors")
        self.tau, self.consolidation = float(tau), float(consolidation)
        self.k_dof, self.beta_dof, self.eps = float(k_dof), float(beta_dof), float(eps)
        ref = self.target[0]
        self.sigma2 = [torch.full_like(t, max(sigma2_init, eps**2)) for t in self.target]
        shapes = [stat_shape(t) for t in self.target]
        sizes = [math.prod(s) for s in shapes]
        self._flat_dof = torch.full((sum(sizes),), k_dof + eps, dtype=torch.float64, device=ref.device)
        offsets = [0]
        for n in sizes:
            offsets.append(offsets[-1] + n)
        self._slices = [(a, b, shape, t.dim()) for a, b, shape, t in zip(offsets, offsets[1:], shapes, self.target)]
        self.dof = [self._flat_dof[a:b].view(shape) for a, b, shape, _ in self._slices]
        members = torch.arange(ref.shape[0], device=ref.device)
        self._whole: Callable[..., None] | None = None
        self._member_of = torch.cat([members.view(-1, *([1] * (len(s) - 1))).expand(s).reshape(-1) for s in shapes])

    def _views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Per-tensor views of a flat per-slice vector, shaped to broadcast against each tensor."""
        return [flat[a:b].view(*shape, *([1] * (dim - len(shape)))) for a, b, shape, dim in self._slices]

    @torch.no_grad()
    def update(self, active: torch.Tensor | None = None) -> None:
        """One update of every target (and, with consolidation, online) tensor for the members where ``active``."""
        on = None if active is None else torch.as_tensor(active, device=self._flat_dof.device)[self._member_of]
        if on is None and self._whole is not None:  # the steady state, fused
            self._whole(self.online, self.target, self.sigma2, self._flat_dof)
            return
        self._step(self.online, self.target, self.sigma2, self._flat_dof, on)

    def whole_step(self) -> Callable[..., None]:
        """The unmasked update as a function of whole tensors (online, target, σ², ν), for ``torch.compile``."""
        return functools.partial(self._step, on=None)

    def use_whole_step(self, step: Callable[..., None]) -> None:
        """Run ``step`` (:meth:`whole_step`, compiled) whenever every member updates."""
        self._whole = step

    @torch.no_grad()
    def rehearse_whole_step(self) -> None:
        """Run the whole-tensor step in use (if any) once on copies of its tensors: compiles it, changes nothing."""
        if self._whole is not None:
            self._whole(*([scratch_copy(t) for t in tensors] for tensors in (self.online, self.target, self.sigma2)),
                        scratch_copy(self._flat_dof))

    def _step(self, online: list[torch.Tensor], target: list[torch.Tensor], sigma2: list[torch.Tensor],
              nu: torch.Tensor, on: torch.Tensor | None) -> None:
        """The update of the class docstring on all tensors at once; ``on``: per slice, whether its member moves."""
        diff = torch._foreach_sub(online, target)
        sq = torch._foreach_mul(diff, diff)
        dist = torch.cat([stat_mean(r).reshape(-1) for r in torch._foreach_div(sq, sigma2)])
        w, w_max = robust_weight(nu, dist.to(nu.dtype))  # per slice, in ν's float64
        kappa = w / w_max
        new_nu = dof_step(nu, w, w_max, self.k_dof, self.eps, self.beta_dof)
        dtype = dist.dtype
        kappa, nu_now = kappa.to(dtype), nu.to(dtype)
        rate = self.tau * kappa
        if on is not None:
            rate = torch.where(on, rate, torch.zeros((), dtype=rate.dtype, device=rate.device))
            new_nu = torch.where(on, new_nu, nu)
        rates = self._views(rate)

        # σ² ← σ² + τκ (s + max(ε², (s − D σ²)/ν) − σ²), with the previous D and ν
        spread = torch._foreach_addcmul(sq, sigma2, self._views(dist), value=-1.0)
        torch._foreach_div_(spread, self._views(nu_now))
        torch._foreach_clamp_min_(spread, self.eps**2)
        torch._foreach_add_(spread, sq)
        torch._foreach_sub_(spread, sigma2)
        torch._foreach_addcmul_(sigma2, spread, rates)
        torch._foreach_addcmul_(target, diff, rates)  # θ̄ ← θ̄ + τκΔ
        if self.consolidation > 0.0:
            pull = self.consolidation * self.tau * (1.0 - kappa)
            if on is not None:
                pull = torch.where(on, pull, torch.zeros((), dtype=pull.dtype, device=pull.device))
            torch._foreach_addcmul_(online, diff, self._views(pull), value=-1.0)  # θ ← θ − λτ(1 − κ)Δ
        nu.copy_(new_nu)

    def degrees_of_freedom(self) -> np.ndarray:
        """Per member, the median ν over its critics' parameter tensors."""
        return member_medians(self.dof)

    def state_dict(self) -> dict[str, Any]:
        """Copies of σ² (like each target tensor) and ν (statistic shape), member axis first."""
        return {"sigma2": [s.clone() for s in self.sigma2], "dof": [d.clone() for d in self.dof]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_statistics(state, (("sigma2", self.sigma2), ("dof", self.dof)))
