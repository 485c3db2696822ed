"""SAC for discrete actions (Christodoulou 2019, "Soft Actor-Critic for Discrete Action Settings", arXiv 1910.07207),
member-batched like the continuous learner, with the same temperature strategies (SAC's and the slack's).

With |A| actions the actor outputs a categorical π(·|s) and each critic Q(s, ·) one value per action, so every
expectation over actions is an exact sum instead of a reparameterised sample:

- target (eq. 5):  y = r + γ (1 − terminated) Σ_a π(a|s') [min_i Q̄_i(s', a) − α ln π(a|s')]
- critics:         ½ (y − Q_i(s, a))², a the stored action
- actor (eq. 6):   Σ_a π(a|s) [α ln π(a|s) − min_i Q_i(s, a)]
- α and Δ (eqs. 8, 10, 12): as for continuous actions, with ln π(a|s) replaced by its expectation over the
  actions, Σ_a π(a|s) ln π(a|s) = −H(π(·|s)); Δ̄ = ln |A| − H* (eq. 11's discrete form).

The choices that discrete actions need (``TrainConfig``):

- H* = ``target_entropy_fraction`` · ln |A| (default 0.5) when ``target_entropy`` is unset: a fraction of the
  uniform policy's entropy. SAC-Discrete's 0.98 leaves the slack Δ̄ = 0.02 ln |A|, almost no room; 0.5 puts H*
  midway between a deterministic and the uniform policy.
- ε = ``epsilon_scale`` · ln |A|: ln |A| is the width of the entropy's range, as |A| sets the continuous scale.

What the continuous learner has and this one shares or reads in its own way:

- Target rules (``target_update``: polyak, tsoft, at-soft, cat-soft) act on the critics' parameters, never on
  actions: they apply unchanged, with their statistics per (member, critic) as for Q(s, a), since Q1(s, ·) and
  Q2(s, ·) are the two copies of one batched network.
- L2C2 (``l2c2``) applies with the same neighbourhood s̄ and weights λ(u); its policy distance (squared Hellinger or KL,
  ``l2c2_policy_distance``) is computed exactly for the categoricals π(·|s) and π(·|s̄), its critic distance ½ (Q_i(s, a) − Q_i(s̄, a))² at the stored action.
- ``log_std_min`` / ``log_std_max`` (the Gaussian's clamp) and the perturbed tests' ``perturb_squash`` and
  ``perturb_amplitude`` (Gaussian noise) do not exist for a categorical policy: set for a discrete task they are
  rejected with the field's name. ``squash`` still applies: it also picks the map that bounds Δ.

Shapes: M members, B batch, |A| actions. A stored action is its index, one float per transition.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from slackrl.algo.buffer import Batch
from slackrl.algo.learner import Learner, td_target, with_entropy_bonuses
from slackrl.algo.nets import BatchedMLP, member_draws
from slackrl.algo.squash import Squash


def expected_log_pi(log_probs: torch.Tensor) -> torch.Tensor:
    """Σ_a π(a|s) ln π(a|s) = −H(π(·|s)) over the last axis, from ln π (…, |A|)."""
    return (log_probs.exp() * log_probs).sum(-1)


def soft_value(log_probs: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Σ_a π(a|s) [Q(s, a) − α ln π(a|s)] per member and sample (M, B), for ln π and Q of shape (M, B, |A|)."""
    return (log_probs.exp() * (q - alpha[:, None, None] * log_probs)).sum(-1)


def actor_loss(log_probs: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Eq. (6) in expectation: the batch mean of Σ_a π(a|s) [α ln π(a|s) − Q(s, a)], per member (M,)."""
    return -soft_value(log_probs, q, alpha).mean(-1)


def sample_categorical(log_probs: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Action indices drawn by inverting the CDF of π at ``uniform`` ∈ [0, 1) (same shape without the action axis)."""
    cdf = log_probs.exp().cumsum(-1)
    index = (cdf < uniform.unsqueeze(-1)).sum(-1)
    return index.clamp(max=log_probs.shape[-1] - 1)  # a u above a CDF that rounds to just under 1


def stored_action_values(q: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Q_i(s, a) of the stored actions, (M, C, B), from the C critics' Q_i(s, ·) (M, C, B, |A|) and the action
    indices (M, B, 1)."""
    index = act.long().unsqueeze(1).expand(-1, q.shape[1], -1, -1)  # (M, C, B, 1)
    return q.gather(-1, index).squeeze(-1)


class CategoricalActor(nn.Module):
    """π(·|s) = softmax(logits(s)) over |A| actions; the test action is the most probable one."""

    def __init__(self, members: int, obs_dim: int, n_actions: int, hidden: Sequence[int], norm: str) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.net = BatchedMLP(members, 1, obs_dim, hidden, n_actions, norm)

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        self.net.reset_parameters(gens)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) for every action, (M, B, |A|), for observations (M, B, obs_dim)."""
        logits = self.net(obs.unsqueeze(1)).squeeze(1).float()
        return torch.log_softmax(logits, dim=-1)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The test action argmax_a π(a|s), (M, B)."""
        logits: torch.Tensor = self.net(obs.unsqueeze(1))
        return logits.squeeze(1).float().argmax(-1)


class QCritics(nn.Module):
    """Q_1(s, ·) … Q_C(s, ·) (C = ``copies``, SAC's twins by default) as the copies of one batched MLP with |A|
    outputs: s → (M, C, B, |A|)."""

    def __init__(self, members: int, obs_dim: int, n_actions: int, hidden: Sequence[int], norm: str,
                 copies: int = 2) -> None:
        super().__init__()
        self.copies = copies
        self.net = BatchedMLP(members, copies, obs_dim, hidden, n_actions, norm)

    def reset_parameters(self, gens: Sequence[torch.Generator]) -> None:
        self.net.reset_parameters(gens)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q: torch.Tensor = self.net(obs.unsqueeze(1).expand(-1, self.copies, -1, -1))
        return q.float()


class DiscreteLearner(Learner):
    """The member-batched learner for |A| discrete actions: everything but the networks and the update is shared
    with :class:`~slackrl.algo.learner.Learner` (optimisers, target rule, temperature, random streams)."""

    discrete = True
    l2c2_draw = 0
    """L2C2's u is the update's only draw (:meth:`_update_draws`)."""

    def _networks(self, obs_dim: int, act_dim: int, squash: Squash) -> tuple[Any, Any, Any]:
        """The categorical actor and the ``critics`` Q(s, ·) with their target copy (``squash`` is Δ's only)."""
        cfg, M = self.config, self.members
        return (CategoricalActor(M, obs_dim, act_dim, cfg.hidden, cfg.norm),
                QCritics(M, obs_dim, act_dim, cfg.hidden, cfg.norm, cfg.critics),
                QCritics(M, obs_dim, act_dim, cfg.hidden, cfg.norm, cfg.critics))

    @property
    def action_width(self) -> int:
        """Numbers per stored action: one, the action's index."""
        return 1

    def _uniform(self, gens: Sequence[torch.Generator], active: np.ndarray, batch: int) -> torch.Tensor:
        """u ~ U[0, 1) of shape (M, batch), member m's drawn from gens[m] only where active[m]."""
        return member_draws(gens, active, (batch,), lambda g: torch.rand(batch, generator=g, device=g.device),
                            self.device)

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sampled action indices (M, 1) and Σ_a π ln π of each state (M,) for obs (M, obs_dim)."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).unsqueeze(1)
        log_probs = self.actor.log_probs(obs_t)
        action = sample_categorical(log_probs, self._uniform(self.rollout_gens, explore, 1))
        return action.float().cpu().numpy(), expected_log_pi(log_probs).squeeze(1).cpu().numpy()

    def uniform_actions(self, members: np.ndarray) -> np.ndarray:
        """Uniformly random action indices (M, 1) for the listed members, from each member's own generator."""
        out = np.zeros((self.members, 1), dtype=np.float32)
        for m in members:
            out[m] = self.uniform_rngs[m].integers(self.act_dim)
        return out

    def _update_draws(self, active: np.ndarray, batch: int) -> tuple[torch.Tensor, ...]:
        """The update's random numbers: L2C2's u (when on); the exact sums over actions need no others."""
        return () if self.l2c2 is None else (self.l2c2.draw(self.update_gens, active, batch, self.obs_dim, self.device),)

    @torch.no_grad()
    def soft_target(self, batch: Batch, alpha: torch.Tensor, draws: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The critics' TD target (M, B): y = r + γ (1 − terminated) Σ_a π(a|s') [min_i Q̄_i(s', a) − α ln π(a|s')],
        exact over the actions; an n-step batch's r also carries the exact entropy bonuses in between."""
        rew = batch.rew
        next_log_probs = self.actor.log_probs(batch.next_obs)
        next_q = self.critic_target(batch.next_obs).min(dim=1).values
        if batch.between is not None:
            between_log_pi = expected_log_pi(self.actor.log_probs(batch.between.obs.flatten(1, 2)))
            rew = with_entropy_bonuses(rew, batch.between, between_log_pi, alpha)
        return td_target(rew, batch.term, (next_log_probs.exp() * next_q).sum(-1), expected_log_pi(next_log_probs),
                         alpha, batch.bootstrap_discount(self.config.gamma))

    def critic_at_stored(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Each member's critics at the stored actions: Q_i(s, ·) read at a's index, (M, C, B)."""
        return stored_action_values(self.critic(obs), act)

    def actor_loss(self, obs: torch.Tensor, obs_bar: torch.Tensor | None, l2c2_weight: torch.Tensor | None,
                   alpha: torch.Tensor, draws: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Σ_a π(a|s) [α ln π(a|s) − min_i Q_i(s, a)] per member with the updated critics, which get no gradient (plus
        L2C2's penalty), and the exact Σ_a π ln π (M, B) of each state, what the temperature step reads."""
        if self.l2c2 is None:
            log_probs = self.actor.log_probs(obs)
        else:
            assert obs_bar is not None and l2c2_weight is not None  # the critic loss made them with L2C2 on
            log_probs, log_probs_bar = self.actor.log_probs(torch.cat([obs, obs_bar], 1)).chunk(2, dim=1)
        with torch.no_grad():
            q_pi = self.critic(obs).min(dim=1).values
        loss = actor_loss(log_probs, q_pi, alpha)
        if self.l2c2 is not None:
            assert l2c2_weight is not None
            loss = loss + self.l2c2.categorical_policy_penalty(l2c2_weight, log_probs, log_probs_bar)
        return loss, expected_log_pi(log_probs.detach())
