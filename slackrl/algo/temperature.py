"""Temperature strategies: SAC's auto-tuned α (eq. 8) and the slack variant with Δ(s) (eqs. 9–12).

Both minimise, per member, L(α̃) = −α̃ · mean(ln π(a|s) + H* + Δ(s)) with ln π and Δ detached; SAC is the
special case Δ ≡ 0. The slack variant also trains the Δ network with the switching loss of eq. (12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch
from torch import nn

from slackrl.algo.nets import DeltaNet
from slackrl.algo.squash import Squash
from slackrl.errors import ConfigError


def delta_bar(act_dim: int, target_entropy: float, discrete: bool = False) -> float:
    """Upper bound of the slack (eq. 11): |A| ln 2 − H* (continuous) or ln |A| − H* (discrete)."""
    top = math.log(act_dim) if discrete else act_dim * math.log(2.0)
    return top - target_entropy


def check_delta_bar(act_dim: int, target_entropy: float | None, discrete: bool = False) -> float:
    """Δ̄ for H* (None: the default −|A|); ConfigError naming target_entropy when Δ̄ < 0."""
    h_star = -float(act_dim) if target_entropy is None else target_entropy
    bound = delta_bar(act_dim, h_star, discrete)
    if bound < 0:
        top = f"ln |A| = {math.log(act_dim):.3f}" if discrete else f"|A| ln 2 = {act_dim * math.log(2):.3f}"
        raise ConfigError(f"target_entropy = {target_entropy} gives Δ̄ = {bound:.3f} < 0; expected target_entropy ≤ {top}")
    return bound


def delta_loss(
    log_pi: torch.Tensor,
    delta: torch.Tensor,
    target_entropy: float | torch.Tensor,
    epsilon: float | torch.Tensor,
    alpha: torch.Tensor,
    switch: str = "error",
) -> torch.Tensor:
    """Per-sample Δ loss of eq. (12), with e = ln π + H* + Δ (ln π and α are treated as constants).

    ``switch='error'``: |e| where |e| > ε, else α Δ — the equilibrium of Fig. 1 at e = −ε.
    ``switch='delta'``: |e| where Δ > ε, else α Δ — the typeset condition of eq. (12).
    """
    error = log_pi.detach() + target_entropy + delta
    use_error = (error.abs() > epsilon) if switch == "error" else (delta > epsilon)
    return torch.where(use_error, error.abs(), alpha.detach() * delta)


@dataclass(frozen=True)
class DeltaLossCurve:
    """eq. (12)'s loss over a range of Δ at a fixed ln π and α, as NumPy arrays (what Fig. 1 draws)."""

    switch: str
    error: np.ndarray
    """e = ln π + H* + Δ at each point."""
    delta: np.ndarray
    loss: np.ndarray
    epsilon: float
    alpha: float
    log_pi: float
    act_dim: int


def delta_loss_curves(act_dim: int = 3, log_pi: float = 1.0, alpha: float = 0.2, points: int = 801,
                      epsilon_scale: float = 0.05) -> dict[str, DeltaLossCurve]:
    """:func:`delta_loss` itself, evaluated for Δ ∈ [0, Δ̄] with H* = −|A| and ε = ``epsilon_scale`` |A|, for both
    switch readings ('error' and 'delta'): the data of the paper's Fig. 1."""
    target_entropy = -float(act_dim)
    epsilon = epsilon_scale * act_dim
    delta = torch.linspace(0.0, delta_bar(act_dim, target_entropy), points, dtype=torch.float64)
    log_pi_t = torch.full_like(delta, log_pi)
    out = {}
    for switch in ("error", "delta"):
        loss = delta_loss(log_pi_t, delta, target_entropy, epsilon, torch.tensor(alpha, dtype=torch.float64), switch)
        out[switch] = DeltaLossCurve(switch, (log_pi_t + target_entropy + delta).numpy(), delta.numpy(), loss.numpy(),
                                     epsilon, alpha, log_pi, act_dim)
    return out


class TemperatureLosses(NamedTuple):
    """Per-member (M,) results of a temperature step.

    Members without a slack (SAC) have Δ ≡ 0 and no Δ loss: their ``delta`` and ``delta_loss`` are NaN, here and
    only here, so every reader (records, the database, the report) sees "not applicable" the same way."""

    objective: torch.Tensor
    """What the temperature optimiser minimises: the α loss plus, for slack members, the Δ loss."""
    alpha_loss: torch.Tensor
    delta_loss: torch.Tensor
    delta: torch.Tensor
    """Mean Δ(s) over the batch."""


class AutoTemperature(nn.Module):
    """SAC's temperature: minimise −α̃ · mean(ln π + H*) per member (eq. 8, as mirror descent on α̃ = ln α)."""

    def __init__(self, members: int, target_entropy: float, init_alpha: float = 1.0) -> None:
        super().__init__()
        self.target_entropy = float(target_entropy)
        self.log_alpha = nn.Parameter(torch.full((members,), math.log(init_alpha)))

    def alpha(self) -> torch.Tensor:
        """α per member, (M,), detached."""
        return self.log_alpha.detach().exp()

    def slack_mask(self) -> torch.Tensor:
        """Which members have a slack Δ(s), (M,) bool: none."""
        return torch.zeros(self.log_alpha.shape, dtype=torch.bool, device=self.log_alpha.device)

    def losses(self, obs: torch.Tensor, log_pi: torch.Tensor) -> TemperatureLosses:
        """The α loss of eq. (8) per member; ``obs`` is unused (SAC's target entropy does not depend on s)."""
        alpha_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy).mean(-1))
        nan = torch.full_like(alpha_loss, float("nan")).detach()
        return TemperatureLosses(alpha_loss, alpha_loss, nan, nan)


class SlackTemperature(AutoTemperature):
    """The slack variant: α drives −ln π towards H* + Δ(s), and Δ(s) ∈ [0, Δ̄] is learned by eq. (12).

    ``uses_slack[m]`` False makes member m plain SAC (Δ ≡ 0, no Δ loss), so one group can mix methods.
    ``discrete``: |A| counts actions and Δ̄ = ln |A| − H*; ``losses`` then takes the exact Σ_a π ln π per state.
    """

    delta_bar: torch.Tensor
    uses_slack: torch.Tensor

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        target_entropy: float,
        init_alpha: float,
        epsilon: float,
        switch: str,
        hidden: Sequence[int],
        norm: str,
        squash: Squash,
        uses_slack: torch.Tensor,
        discrete: bool = False,
    ) -> None:
        super().__init__(members, target_entropy, init_alpha)
        bound = check_delta_bar(act_dim, target_entropy, discrete)
        self.delta_net = DeltaNet(members, obs_dim, hidden, norm, squash)
        self.register_buffer("delta_bar", torch.full((members,), bound))
        self.register_buffer("uses_slack", uses_slack.clone().bool())
        self.epsilon = float(epsilon)
        self.switch = switch

    def slack_mask(self) -> torch.Tensor:
        """Which members have a slack Δ(s), (M,) bool (the others are SAC)."""
        return self.uses_slack

    def slack(self, obs: torch.Tensor) -> torch.Tensor:
        """Δ(s) per member and sample (M, B); zero for SAC members."""
        delta = self.delta_net(obs, self.delta_bar)
        return torch.where(self.uses_slack[:, None], delta, torch.zeros((), device=delta.device))

    def losses(self, obs: torch.Tensor, log_pi: torch.Tensor) -> TemperatureLosses:
        """The α loss of eq. (10) and the Δ loss of eq. (12), per member."""
        delta = self.slack(obs)
        target = log_pi.detach() + self.target_entropy + delta.detach()
        per_sample = delta_loss(log_pi, delta, self.target_entropy, self.epsilon, self.alpha()[:, None], self.switch)
        alpha_loss = -(self.log_alpha * target.mean(-1))
        objective = alpha_loss + torch.where(self.uses_slack, per_sample.mean(-1), torch.zeros((), device=delta.device))
        nan = torch.full((), float("nan"), device=delta.device)
        return TemperatureLosses(
            objective,
            alpha_loss,
            torch.where(self.uses_slack, per_sample.mean(-1), nan).detach(),
            torch.where(self.uses_slack, delta.detach().mean(-1), nan),
        )
