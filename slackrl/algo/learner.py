"""The member-batched SAC learner (one update for all members; slack or SAC by temperature strategy).

Shapes: M members, B batch, |A| action dims. Every loss is computed per member as that member's mean,
then summed over the active members, so each member's gradient equals the gradient of a lone run.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np
import torch

from slackrl.algo.buffer import Batch, StatesBetween
from slackrl.algo.colored_noise import ColoredRolloutNoise
from slackrl.algo.compiled import compile_functions, mark_step, resolve_compile
from slackrl.algo.l2c2 import L2C2
from slackrl.algo.nets import Actor, Critics, member_draws, member_generators, set_compute_dtype
from slackrl.algo.optim.adam import BatchedAdam
from slackrl.algo.optim.base import BatchedOptimizer, member_medians
from slackrl.algo.precision import resolve_precision
from slackrl.algo.squash import Squash, make_squash
from slackrl.algo.targets.polyak import PolyakTarget, TargetUpdate
from slackrl.algo.temperature import AutoTemperature, SlackTemperature, TemperatureLosses
from slackrl.config import TrainConfig

# Independent random streams per member (each network's init, rollout noise, update noise, replay indices).
STREAM_ACTOR, STREAM_CRITIC, STREAM_DELTA, STREAM_ROLLOUT, STREAM_UPDATE = range(5)


class UpdateStats(NamedTuple):
    """What one update reports, each (M,) and detached; ``delta`` and ``delta_loss`` are NaN for SAC members."""

    critic_loss: torch.Tensor
    actor_loss: torch.Tensor
    alpha_loss: torch.Tensor
    delta_loss: torch.Tensor
    delta: torch.Tensor
    """Mean Δ(s) over the batch."""
    log_pi: torch.Tensor
    """Mean ln π(a|s) of the actor's fresh samples."""



def make_optimizer(config: TrainConfig, params: Iterable[torch.Tensor]) -> BatchedOptimizer:
    """The member-batched optimiser named by TrainConfig.optimizer, at TrainConfig.lr."""
    params = list(params)
    if config.optimizer == "adam":
        return BatchedAdam(params, lr=config.lr)
    if config.optimizer == "adaterm":
        from slackrl.algo.optim.adaterm import AdaTerm

        return AdaTerm(params, lr=config.lr, beta_dof=config.adaterm_beta_dof)
    raise ValueError(f"unknown optimizer {config.optimizer!r}")


def make_target_update(config: TrainConfig, online: list[torch.Tensor], target: list[torch.Tensor]) -> TargetUpdate:
    """The target-network update named by TrainConfig.target_update."""
    if config.target_update == "polyak":
        return PolyakTarget(online, target, config.tau)
    if config.target_update == "tsoft":
        from slackrl.algo.targets.tsoft import TSoftTarget

        return TSoftTarget(online, target, config.tau, config.tsoft_nu)
    if config.target_update in ("at-soft", "cat-soft"):
        from slackrl.algo.targets.catsoft import ATSoftTarget

        consolidation = config.catsoft_consolidation if config.target_update == "cat-soft" else 0.0
        return ATSoftTarget(online, target, config.tau, consolidation, sigma2_init=config.catsoft_sigma2_init,
                            beta_dof=config.catsoft_beta_dof)
    raise ValueError(f"unknown target_update {config.target_update!r}")


def td_target(rew: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, next_log_pi: torch.Tensor,
              alpha: torch.Tensor, gamma: float | torch.Tensor) -> torch.Tensor:
    """Eq. (5): y = r + γ (1 − terminated) (min_i Q̄_i(s', a') − α ln π(a'|s')).

    Only a true termination stops bootstrapping; a time-limit truncation is stored as not terminated. ``gamma`` may be
    per transition (M, B): an n-step transition's γ^K, its r the discounted sum of its K rewards.
    """
    return rew + gamma * (1.0 - terminated) * (next_q - alpha[:, None] * next_log_pi)


def with_entropy_bonuses(rew: torch.Tensor, between: StatesBetween, log_pi: torch.Tensor,
                         alpha: torch.Tensor) -> torch.Tensor:
    """An n-step transition's reward sum with the soft value's entropy bonus of each state in between,
    Σ_k γ^k r_{t+k} − α Σ_{k=1}^{K−1} γ^k ln π(ã_k|s_{t+k}), from ``log_pi`` (M, B·(n − 1)) at ``between.obs``.

    ã_k is the current policy's (a fresh sample, or the exact expectation over a discrete policy), as at the bootstrap
    state, so the target is the soft (maximum-entropy) return along the stored states rather than a return that
    keeps one entropy bonus in n.
    """
    return rew - alpha[:, None] * (between.discount * log_pi.view_as(between.discount)).sum(-1)


class Learner:
    """Actor, critics (SAC's twins by default) with targets, and a temperature strategy for M members on one task."""

    discrete = False
    """Continuous (Box) actions; :class:`slackrl.algo.discrete.DiscreteLearner` is the discrete one."""
    l2c2_draw = 1
    """Where L2C2's u lies in the update's draws (:meth:`_update_draws`): after the ε for a' ~ π(·|s')."""

    def __init__(
        self,
        config: TrainConfig,
        obs_dim: int,
        act_dim: int,
        seeds: Sequence[int],
        methods: Sequence[str],
        device: torch.device | str = "cpu",
        episode_steps: int | None = None,
    ) -> None:
        self.config = config
        self.device = torch.device(device)
        self.members = len(seeds)
        self.act_dim = act_dim
        self.precision = resolve_precision(config.precision, self.device)
        """What ``config.precision`` resolved to on this device: 'fp32' or 'bf16'."""
        self.target_entropy = config.entropy_target(act_dim, self.discrete)
        self.epsilon = config.slack_epsilon(act_dim, self.discrete)
        squash = make_squash(config.squash, config.squash_b)
        M, hidden, norm = self.members, config.hidden, config.norm

        self.actor, self.critic, self.critic_target = self._networks(obs_dim, act_dim, squash)
        self.actor.reset_parameters(member_generators(seeds, STREAM_ACTOR))
        self.critic.reset_parameters(member_generators(seeds, STREAM_CRITIC))
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)

        uses_slack = torch.tensor([m == "slack" for m in methods])
        if uses_slack.any():
            self.temperature: AutoTemperature = SlackTemperature(
                M, obs_dim, act_dim, self.target_entropy, config.init_alpha, self.epsilon, config.slack_switch,
                hidden, norm, squash, uses_slack, self.discrete,
            )
            self.temperature.delta_net.reset_parameters(member_generators(seeds, STREAM_DELTA))
        else:
            self.temperature = AutoTemperature(M, self.target_entropy, config.init_alpha)
        for module in (self.actor, self.critic, self.critic_target, self.temperature):
            module.to(self.device)
            set_compute_dtype(module, torch.bfloat16 if self.precision == "bf16" else torch.float32)

        self.actor_opt = make_optimizer(config, self.actor.parameters())
        self.critic_opt = make_optimizer(config, self.critic.parameters())
        self.temperature_opt = make_optimizer(config, self.temperature.parameters())
        self.target_update = make_target_update(
            config, list(self.critic.parameters()), list(self.critic_target.parameters())
        )
        self.l2c2 = (L2C2(config.l2c2_sigma, config.l2c2_lambda_max, config.l2c2_lambda_min, config.l2c2_critic_scale,
                          config.l2c2_policy_distance) if config.l2c2 else None)
        self.obs_dim = obs_dim
        self.compile = resolve_compile(config.compile, self.device, config)
        """What ``config.compile`` resolved to on this device: 'on' or 'off'."""
        self._critic_loss, self._actor_loss, self._temperature_losses = self._loss_functions()
        gen_device = self.device if self.device.type != "mps" else torch.device("cpu")
        self.rollout_gens = self._device_gens(seeds, STREAM_ROLLOUT, gen_device)
        self.update_gens = self._device_gens(seeds, STREAM_UPDATE, gen_device)
        self.replay_rngs = [np.random.default_rng([int(s), STREAM_UPDATE]) for s in seeds]
        self.uniform_rngs = [np.random.default_rng([int(s), STREAM_ROLLOUT]) for s in seeds]
        self.colored_noise = (ColoredRolloutNoise(config.exploration_color, self.members, act_dim, episode_steps)
                              if config.exploration_color > 0 else None)
        """The rollout's 1/f^β ε when ``exploration_color`` > 0 (sequences of ``episode_steps``); None: white."""

    def _networks(self, obs_dim: int, act_dim: int, squash: Squash) -> tuple[Any, Any, Any]:
        """Actor, critics and their target copy (untrained): the squashed Gaussian and Q(s, a) (Any: the discrete
        learner's are other modules with the same methods)."""
        cfg, M = self.config, self.members
        return (Actor(M, obs_dim, act_dim, cfg.hidden, cfg.norm, squash, cfg.log_std_min, cfg.log_std_max),
                Critics(M, obs_dim, act_dim, cfg.hidden, cfg.norm, cfg.critics),
                Critics(M, obs_dim, act_dim, cfg.hidden, cfg.norm, cfg.critics))

    def _loss_functions(self) -> tuple[Callable[..., Any], ...]:
        """The critic, actor and temperature loss functions of :meth:`update`: compiled when ``compile`` is on, and
        then the optimisers' and the target rule's steady-state steps too (their whole-tensor steps, where they
        have one: AdaTerm's and the AT-/CAT-soft rule's; Adam is one fused kernel already)."""
        losses = (self.critic_loss, self.actor_loss, self.temperature.losses)
        if self.compile == "off":
            return losses
        optimizers = (self.critic_opt, self.actor_opt, self.temperature_opt)
        steps = [opt.whole_steps() for opt in optimizers]
        target_step = getattr(self.target_update, "whole_step", None)
        targets = () if target_step is None else (target_step(),)
        compiled = compile_functions((*losses, *(f for group in steps for f in group), *targets), self.device)
        rest = list(compiled[len(losses):])
        for opt, own in zip(optimizers, steps):
            opt.use_whole_steps([rest.pop(0) for _ in own])
        if targets:
            self.target_update.use_whole_step(rest.pop(0))  # type: ignore[attr-defined]  # has whole_step, above
        return compiled[: len(losses)]

    @property
    def action_width(self) -> int:
        """Numbers per stored action: |A| for a Box action."""
        return self.act_dim

    @staticmethod
    def _device_gens(seeds: Sequence[int], stream: int, device: torch.device) -> list[torch.Generator]:
        return [torch.Generator(device=device).manual_seed(g.initial_seed()) for g in member_generators(seeds, stream)]

    def _noise(self, gens: Sequence[torch.Generator], active: np.ndarray, batch: int) -> torch.Tensor:
        """ε ~ N(0, I) of shape (M, batch, |A|), member m's drawn from gens[m] only where active[m] (zero elsewhere)."""
        shape = (batch, self.act_dim)
        return member_draws(gens, active, shape, lambda g: torch.randn(shape, generator=g, device=g.device), self.device)

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sampled actions in (−1, 1) and their ln π for obs (M, obs_dim); members with explore False get 0."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).unsqueeze(1)
        noise = (self._noise(self.rollout_gens, explore, 1) if self.colored_noise is None
                 else self.colored_noise.draw(self.rollout_gens, explore, self.device))
        action, log_pi = self.actor.sample(obs_t, noise)
        return action.squeeze(1).float().cpu().numpy(), log_pi.squeeze(1).float().cpu().numpy()

    def start_episode(self, member: int) -> None:
        """Member ``member`` begins an episode: with coloured exploration noise, its next action starts a new
        sequence."""
        if self.colored_noise is not None:
            self.colored_noise.restart(member)

    def uniform_actions(self, members: np.ndarray) -> np.ndarray:
        """Uniform random actions in [−1, 1) for the listed members, from each member's own generator."""
        out = np.zeros((self.members, self.act_dim), dtype=np.float32)
        for m in members:
            out[m] = self.uniform_rngs[m].uniform(-1.0, 1.0, self.act_dim)
        return out

    def update(self, batch: Batch, active: np.ndarray) -> UpdateStats:
        """One gradient step of critics, actor, temperature (and Δ) and targets for the active members.

        Returns per-member losses (M,) and mean Δ, detached, without synchronising with the device.
        """
        if self.compile == "on":
            mark_step(self.device)
        masked_sum, step_mask = self._member_masks(active)
        alpha = self.temperature.alpha()
        draws = self._update_draws(active, batch.obs.shape[1])
        critic_loss, l2c2_weight, obs_bar = self._critic_loss(batch, alpha, draws)
        self._step(self.critic_opt, masked_sum(critic_loss), step_mask)
        actor_loss, log_pi = self._without_critic_gradients(self._actor_loss, batch.obs, obs_bar, l2c2_weight, alpha,
                                                            draws)
        self._step(self.actor_opt, masked_sum(actor_loss), step_mask, inputs=self.actor_opt.param_groups[0]["params"])
        temp = self._temperature_and_targets(batch.obs, log_pi.detach(), masked_sum, step_mask)
        return UpdateStats(critic_loss.detach(), actor_loss.detach(), temp.alpha_loss.detach(), temp.delta_loss,
                           temp.delta, log_pi.detach().mean(-1))

    def compile_now(self, batch: Batch) -> None:
        """Compile the update (``compile`` on) on ``batch`` without changing anything: the loss functions' gradients
        are computed and dropped, no random stream moves, and the optimisers' and target rule's compiled steps run
        on copies. A no-op when off."""
        if self.compile == "off":
            return
        alpha = self.temperature.alpha()
        draws = self._update_draws(np.zeros(self.members, dtype=bool), batch.obs.shape[1])  # no member: zeros, no draw
        critic_loss, l2c2_weight, obs_bar = self._critic_loss(batch, alpha, draws)
        critic_loss.sum().backward()
        actor_loss, log_pi = self._without_critic_gradients(self._actor_loss, batch.obs, obs_bar, l2c2_weight, alpha,
                                                            draws)
        actor_loss.sum().backward(inputs=self.actor_opt.param_groups[0]["params"])
        self._temperature_losses(batch.obs, log_pi.detach()).objective.sum().backward()
        for optimizer in (self.critic_opt, self.actor_opt, self.temperature_opt):
            optimizer.zero_grad(set_to_none=True)
            optimizer.rehearse_whole_steps()
        rehearse = getattr(self.target_update, "rehearse_whole_step", None)
        if rehearse is not None:
            rehearse()

    def _update_draws(self, active: np.ndarray, batch: int) -> tuple[torch.Tensor, ...]:
        """The update's random numbers, in the order the update consumes them from each member's update stream:
        ε for a' ~ π(·|s'), L2C2's u (when on), ε for the actions at the n − 1 states inside an n-step transition
        (n > 1, with n_step_entropy on), ε for a ~ π(·|s)."""
        next_noise = self._noise(self.update_gens, active, batch)
        u = () if self.l2c2 is None else (self.l2c2.draw(self.update_gens, active, batch, self.obs_dim, self.device),)
        n_between = self.config.n_step - 1 if self.config.n_step_entropy else 0
        between = (self._noise(self.update_gens, active, batch * n_between),) if n_between else ()
        return (next_noise, *u, *between, self._noise(self.update_gens, active, batch))

    def _without_critic_gradients(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` with the critics' parameters not requiring gradients (the actor's loss reads the critics, but
        its step moves the actor only; a compiled backward would otherwise compute the critics' gradients too)."""
        self.critic.requires_grad_(False)
        try:
            return fn(*args)
        finally:
            self.critic.requires_grad_(True)

    @torch.no_grad()
    def soft_target(self, batch: Batch, alpha: torch.Tensor, draws: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The critics' TD target (M, B), eq. (5): y = r + γ (1 − terminated) (min_i Q̄_i(s', a') − α ln π(a'|s')),
        with a' ~ π(·|s') from ``draws[0]``; an n-step batch's r also carries the entropy bonuses in between."""
        rew = batch.rew
        next_act, next_log_pi = self.actor.sample(batch.next_obs, draws[0])
        next_q = self.critic_target(batch.next_obs, next_act).min(dim=1).values
        if batch.between is not None:  # the actions at s_{t+1} … s_{t+n−1} from the draws before the last
            assert self.config.n_step_entropy and batch.between.obs.shape[2] == self.config.n_step - 1  # as drawn
            _, between_log_pi = self.actor.sample(batch.between.obs.flatten(1, 2), draws[-2])
            rew = with_entropy_bonuses(rew, batch.between, between_log_pi, alpha)
        return td_target(rew, batch.term, next_q, next_log_pi, alpha, batch.bootstrap_discount(self.config.gamma))

    def critic_at_stored(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Each member's critics at the stored actions: Q_i(s, a), (M, C, B)."""
        q: torch.Tensor = self.critic(obs, act)
        return q

    def critic_loss(self, batch: Batch, alpha: torch.Tensor,
                    draws: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Per-member critic loss (M,) with the no-gradient TD target; L2C2's weights λ(u) and neighbours s̄ (or None)."""
        obs, act, next_obs = batch.obs, batch.act, batch.next_obs
        y = self.soft_target(batch, alpha, draws)
        l2c2_weight = obs_bar = None
        if self.l2c2 is None:
            q = self.critic_at_stored(obs, act)
        else:  # L2C2: the critics (and below the policy) at s and at s̄ between s and s', in one pass each
            u = draws[self.l2c2_draw]
            l2c2_weight, obs_bar = self.l2c2.weight(u), self.l2c2.neighbours(obs, next_obs, u)
            both = self.critic_at_stored(torch.cat([obs, obs_bar], 1), torch.cat([act, act], 1))
            q, q_bar = both.chunk(2, dim=-1)
        critic_loss = (0.5 * (q - y[:, None]).pow(2)).mean(-1).sum(1)
        if self.l2c2 is not None:
            assert l2c2_weight is not None  # set above with L2C2 on
            critic_loss = critic_loss + self.l2c2.critic_penalty(l2c2_weight, q, q_bar)
        return critic_loss, l2c2_weight, obs_bar

    def actor_loss(self, obs: torch.Tensor, obs_bar: torch.Tensor | None, l2c2_weight: torch.Tensor | None,
                   alpha: torch.Tensor, draws: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. (6) per member, mean(α ln π(a|s) − min_i Q_i(s, a)) with a reparameterised (plus L2C2's policy
        penalty), and ln π (M, B) of the fresh samples."""
        noise = draws[-1]
        if self.l2c2 is None:
            new_act, log_pi = self.actor.sample(obs, noise)
        else:
            assert obs_bar is not None and l2c2_weight is not None  # the critic loss made them with L2C2 on
            mean, log_std = (x.chunk(2, dim=1) for x in self.actor.distribution(torch.cat([obs, obs_bar], 1)))
            new_act, log_pi = self.actor.sample_from(mean[0], log_std[0], noise)
        q_pi = self.critic(obs, new_act).min(dim=1).values
        actor_loss = (alpha[:, None] * log_pi - q_pi).mean(-1)
        if self.l2c2 is not None:
            assert l2c2_weight is not None
            actor_loss = actor_loss + self.l2c2.policy_penalty(l2c2_weight, mean[0], log_std[0], mean[1], log_std[1])
        return actor_loss, log_pi

    def _member_masks(self, active: np.ndarray) -> tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor | None]:
        """The sum over the active members of a per-member (M,) loss, and the optimisers' member mask (None when
        every member is active: their unmasked fast path)."""
        if active.all():  # a plain sum: the same numbers as the masked one, in fewer operations
            return (lambda per_member: per_member.sum()), None
        mask = torch.as_tensor(active, device=self.device)
        zero = torch.zeros((), device=self.device)
        return (lambda per_member: torch.where(mask, per_member, zero).sum()), mask

    @staticmethod
    def _step(optimizer: BatchedOptimizer, loss: torch.Tensor, step_mask: torch.Tensor | None,
              inputs: list[torch.Tensor] | None = None) -> None:
        """One optimiser step on ``loss`` (summed over the active members), its gradient into ``inputs`` only when
        given."""
        optimizer.zero_grad(set_to_none=True)
        loss.backward(inputs=inputs)  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward untyped
        optimizer.step(active=step_mask)

    def _temperature_and_targets(self, obs: torch.Tensor, log_pi: torch.Tensor,
                                 masked_sum: Callable[[torch.Tensor], torch.Tensor],
                                 step_mask: torch.Tensor | None) -> TemperatureLosses:
        """The temperature step (eq. 8 or 10; for slack members also Δ, eq. 12) on the detached ln π of the batch,
        then the target networks' update."""
        temp: TemperatureLosses = self._temperature_losses(obs, log_pi)
        self._step(self.temperature_opt, masked_sum(temp.objective), step_mask)
        self.target_update.update(active=step_mask)
        return temp

    def alpha(self) -> np.ndarray:
        """Current α per member."""
        return self.temperature.alpha().cpu().numpy()

    def degrees_of_freedom(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Per member, the median ν of the optimiser (over the actor's, critics' and temperature's tensors) and of
        the target rule (over the critics' tensors); None where the run uses no ν (Adam; Polyak or t-soft)."""
        dofs = [d for opt in (self.actor_opt, self.critic_opt, self.temperature_opt) for d in opt.dof_statistics()]
        optimiser = member_medians(dofs) if dofs else None
        target = getattr(self.target_update, "degrees_of_freedom", None)
        return optimiser, (target() if target is not None else None)

    def member_actor_state(self, m: int) -> dict[str, torch.Tensor]:
        """Member m's actor weights as an M = 1 state dict (what eval needs to rebuild the policy)."""
        return {k: v[m : m + 1].detach().cpu().clone() for k, v in self.actor.state_dict().items()}
