"""L2C2, the locally Lipschitz continuous constraint (Kobayashi, IROS 2022, arXiv 2202.07152; [29] of the slack
paper), as penalties on the policy and critic losses, member-batched.

L2C2 asks the policy and the value functions to change little between a state s and states s̄ near it, where
"near" is a box spanned by the transition itself (the "spatio-temporal locally compact space" of [29]'s abstract):
s̄ = s + (s' − s) ⊙ u with u drawn uniformly, element-wise. The closer s̄ is to s, the larger the penalty weight:
a Lipschitz bound d(f(s), f(s̄)) ≤ K ‖s̄ − s‖ turned into a penalty whose weight falls with the distance.

This is a reconstruction: only [29]'s abstract could be read where this was written. The evidence for each part
(collected with its sources in the project's research notes on Kobayashi's papers):

- the neighbourhood (σ, the box width σ + (σ − 1)ε) and the weight λ(u) with its ε = σλ_min/(λ_max − σλ_min):
  two independent re-implementations of [29] that cite its v1 equations (12), (14)–(16);
- the policy distance, the squared Hellinger distance between π(·|s) and π(·|s̄): both re-implementations, and
  the author's later paper (Kobayashi & Yamanaka, arXiv 2606.13169), which says v1 used Hellinger and replaces it
  by a KL estimate. The KL is kept as an option (``policy_distance = "kl"``) to compare with;
- the critics' distance (½ the squared difference of the values, times ``critic_scale``): the form is not
  reachable in v1; the re-implementations scale the policy weight by β = 0.1, the default here;
- the defaults (TrainConfig.l2c2_*): a third-party SAC re-implementation; not confirmed in [29].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from slackrl.algo.nets import member_draws


@dataclass(frozen=True)
class L2C2:
    r"""The neighbourhood and the weights of L2C2.

    With scale σ and weight bounds λ_max > σ λ_min > 0::

        ε      = σ λ_min / (λ_max − σ λ_min)
        width  = σ + (σ − 1) ε                    u ~ U(−width, width)^{obs_dim}
        s̄      = s + (s' − s) ⊙ u
        λ(u)   = λ_max ε / (‖u‖_∞ + ε)            λ(0) = λ_max, λ at the box's edge (‖u‖_∞ = width) = λ_min

    The policy penalty is λ(u) · d(π(·|s), π(·|s̄)) with d the squared Hellinger distance H² = 1 − ∫ √(p q)
    (``policy_distance = "hellinger"``, [29] v1's) or KL(π(·|s) ‖ π(·|s̄)) (``"kl"``): both in closed form for the
    diagonal Gaussians before squashing, which the squash, a bijection, leaves unchanged (either is invariant under
    a smooth invertible map of the variable), and exactly for the categoricals of discrete actions. Each critic's is
    ``critic_scale`` · λ(u) · ½ (Q_i(s, a) − Q_i(s̄, a))² with the stored action a (for discrete actions Q_i(s, ·)
    read at the stored action's index). Both sides of each difference carry gradient. σ = 1 makes the box reach
    from s − (s' − s) to s'.
    """

    sigma: float = 1.0
    lambda_max: float = 1.0
    lambda_min: float = 0.1
    critic_scale: float = 0.1
    policy_distance: Literal["hellinger", "kl"] = "hellinger"

    def __post_init__(self) -> None:
        if not (self.sigma > 0 and self.lambda_min > 0 and self.lambda_max > self.sigma * self.lambda_min):
            raise ValueError(f"L2C2 needs sigma > 0, lambda_min > 0 and lambda_max > sigma * lambda_min: {self}")
        if not (self.critic_scale >= 0 and math.isfinite(self.critic_scale)):
            raise ValueError(f"L2C2 critic_scale must be >= 0: {self.critic_scale}")
        if self.policy_distance not in ("hellinger", "kl"):
            raise ValueError(f"L2C2 policy_distance must be 'hellinger' or 'kl': {self.policy_distance!r}")

    @property
    def epsilon(self) -> float:
        return self.sigma * self.lambda_min / (self.lambda_max - self.sigma * self.lambda_min)

    @property
    def width(self) -> float:
        return self.sigma + (self.sigma - 1.0) * self.epsilon

    def draw(self, gens: Sequence[torch.Generator], active: np.ndarray, batch: int, obs_dim: int,
             device: torch.device) -> torch.Tensor:
        """u ~ U(−width, width) of shape (M, batch, obs_dim), member m's from gens[m] only where active[m]."""
        def draw(gen: torch.Generator) -> torch.Tensor:
            return (2.0 * torch.rand(batch, obs_dim, generator=gen, device=gen.device) - 1.0) * self.width

        return member_draws(gens, active, (batch, obs_dim), draw, device)

    @staticmethod
    def neighbours(obs: torch.Tensor, next_obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """s̄ = s + (s' − s) ⊙ u."""
        return obs + (next_obs - obs) * u

    def weight(self, u: torch.Tensor) -> torch.Tensor:
        """λ(u) = λ_max ε / (‖u‖_∞ + ε), shape (M, B)."""
        eps = self.epsilon
        return self.lambda_max * eps / (u.abs().amax(dim=-1) + eps)

    def policy_penalty(self, weight: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor, mean_bar: torch.Tensor,
                       log_std_bar: torch.Tensor) -> torch.Tensor:
        """Per member (M,): the batch mean of λ · d(N(μ, σ²), N(μ̄, σ̄²)) of the diagonal Gaussians."""
        distance = gaussian_hellinger2 if self.policy_distance == "hellinger" else gaussian_kl
        return (weight * distance(mean, log_std, mean_bar, log_std_bar)).mean(-1)

    def categorical_policy_penalty(self, weight: torch.Tensor, log_probs: torch.Tensor,
                                   log_probs_bar: torch.Tensor) -> torch.Tensor:
        """Per member (M,): the batch mean of λ · d(π(·|s), π(·|s̄)) of categorical policies, from ln π (M, B, |A|)."""
        distance = categorical_hellinger2 if self.policy_distance == "hellinger" else categorical_kl
        return (weight * distance(log_probs, log_probs_bar)).mean(-1)

    def critic_penalty(self, weight: torch.Tensor, q: torch.Tensor, q_bar: torch.Tensor) -> torch.Tensor:
        """Per member (M,): ``critic_scale`` · batch mean of λ · ½ (Q_i(s, a) − Q_i(s̄, a))², summed over the critics.

        ``q`` and ``q_bar`` are (M, C, B), as the critics return them.
        """
        return self.critic_scale * (weight[:, None] * 0.5 * (q - q_bar).square()).mean(-1).sum(1)


def gaussian_kl(mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor,
                log_std_q: torch.Tensor) -> torch.Tensor:
    """KL(N(μ_p, σ_p²) ‖ N(μ_q, σ_q²)) of diagonal Gaussians, summed over the last axis."""
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    gap = (mean_p - mean_q) * torch.exp(-log_std_q)
    return (log_std_q - log_std_p + 0.5 * (var_ratio + gap.square() - 1.0)).sum(-1)


def categorical_kl(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """KL(p ‖ q) = Σ_a p(a) (ln p(a) − ln q(a)) of categoricals given by their log-probabilities, over the last axis."""
    return (log_p.exp() * (log_p - log_q)).sum(-1)


def gaussian_hellinger2(mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor,
                        log_std_q: torch.Tensor) -> torch.Tensor:
    """Squared Hellinger distance 1 − ∫ √(p q) of diagonal Gaussians (the joint over the last axis).

    The Bhattacharyya coefficient factorises over dimensions: per dimension
    √(2σ_p σ_q / (σ_p² + σ_q²)) · exp(−(μ_p − μ_q)² / (4 (σ_p² + σ_q²))); it is summed in log space and
    H² = −expm1(ln BC), which keeps small distances accurate.
    """
    log_var_sum = torch.logaddexp(2.0 * log_std_p, 2.0 * log_std_q)  # ln(σ_p² + σ_q²)
    log_bc = 0.5 * (math.log(2.0) + log_std_p + log_std_q - log_var_sum) - 0.25 * (mean_p - mean_q).square() * torch.exp(-log_var_sum)
    return -torch.expm1(log_bc.sum(-1))


def categorical_hellinger2(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """Squared Hellinger distance 1 − Σ_a √(p(a) q(a)) of categoricals given by their log-probabilities."""
    return 1.0 - torch.exp(0.5 * (log_p + log_q)).sum(-1)
