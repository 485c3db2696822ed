"""A run's hyperparameters: the frozen :class:`TrainConfig`, its presets, and checking values against its fields.

Nothing here is ever ``eval``-ed: values come from TOML types and are checked against the field annotations.
Experiments (the TOML file's tables and their expansion into runs) are :mod:`slackrl.experiments`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal, Mapping

from slackrl.errors import ConfigError, did_you_mean

METHODS = ("sac", "slack")

Optimizer = Literal["adam", "adaterm"]
Norm = Literal["none", "layernorm", "rmsnorm"]
Squash = Literal["tanh", "squareplus"]
TargetUpdateKind = Literal["polyak", "tsoft", "at-soft", "cat-soft"]
SlackSwitch = Literal["error", "delta"]
Precision = Literal["auto", "fp32", "bf16"]
Compile = Literal["off", "on", "auto"]
PolicyDistance = Literal["hellinger", "kl"]
PresetName = Literal["sb3", "paper"]


@dataclass(frozen=True)
class TrainConfig:
    """Every hyperparameter of one run (the part of a run's identity that is not task, method or seed)."""

    preset: PresetName = "sb3"
    """Which defaults the other fields started from: 'sb3' (Stable-Baselines3 SAC) or 'paper' (the slack paper)."""
    gamma: float = 0.99
    """Discount factor γ ∈ (0, 1]."""
    tau: float = 0.005
    """Target-network step size τ ∈ (0, 1]."""
    lr: float = 3e-4
    """Learning rate of every network and of the temperature."""
    batch_size: int = 256
    """Minibatch size per member and gradient step."""
    buffer_size: int = 1_000_000
    """Replay-buffer capacity per member, in transitions (plus ~10 % rows for the final observations of episode ends)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden-layer widths of actor, critics and Δ network."""
    learning_starts: int = 100
    """Env steps of uniformly random actions before the first gradient step."""
    gradient_steps: int = 1
    """Gradient steps per env step once learning has started."""
    reward_scale: float = 1.0
    """Factor on every reward the critics learn from (the replay buffer stores c · r; returns are reported as the
    task gives them). SAC's most sensitive hyperparameter with a fixed temperature (Haarnoja et al., "Soft
    Actor-Critic", ICML 2018, Sec. 5.2 and Fig. 3); with a tuned temperature α follows it, but the critics' values
    and their errors are then on another scale (a task whose rewards are a few hundredths per step leaves them
    small against an Adam step's own noise)."""
    critics: int = 2
    """Critics per member, each with its target copy: SAC's twins (clipped double Q) by default. The TD target and
    the actor take the minimum over all of them, so more critics are more pessimistic (SAC-N's ensemble: An et al.,
    "Uncertainty-based offline reinforcement learning with diversified Q-ensemble", NeurIPS 2021); one is a single
    critic with no minimum."""
    n_step: int = 1
    """Steps of the critics' TD target: 1 is SAC's eq. (5); n > 1 bootstraps from s_{t+n} with γ^n after the n rewards
    in between (fewer at an episode's end), without an off-policy correction (:mod:`slackrl.algo.buffer`). Not with
    L2C2, whose neighbourhood lies between s and the next state."""
    n_step_entropy: bool = True
    """With n_step > 1, also the entropy bonuses −α γ^k ln π of the states in between, as the current policy rates
    them (:func:`slackrl.algo.learner.with_entropy_bonuses`): the soft return. False keeps only the bootstrap's, as
    RLlib's SAC ``n_step`` does (its ``adjust_nstep`` sums the rewards only); its critic then rates a return with one
    entropy bonus in n."""
    exploration_color: float = 0.0
    """β ∈ [0, 2] of the rollout's exploration noise, whose power spectrum along an episode's steps is ∝ 1/f^β: 0 is
    white (SAC's own, every step's ε drawn anew), 1 pink, 2 red (Eberhard et al., "Pink Noise Is All You Need",
    ICLR 2023; :mod:`slackrl.algo.colored_noise`). The update is unchanged. Continuous (Box) actions only."""
    init_alpha: float = 1.0
    """Initial temperature α."""
    target_entropy: float | None = None
    """Entropy lower bound H*; None means −|A| for continuous actions, target_entropy_fraction · ln |A| for discrete."""
    target_entropy_fraction: float = 0.5
    """Discrete actions only: H* = target_entropy_fraction · ln |A| when target_entropy is unset, a fraction in [0, 1]
    of the largest entropy (the uniform policy's). SAC-Discrete's 0.98 leaves the slack Δ̄ = ln |A| − H* = 0.02 ln |A|,
    almost nothing to work with; 0.5, the entropy of a uniform choice among √|A| actions, puts H* midway between a
    deterministic policy and the uniform one, so Δ(s) can range over half of the entropy's range."""
    epsilon_scale: float = 0.05
    """ε of the Δ loss (eq. 12) per unit of the action space's size: ε = epsilon_scale · |A| for continuous actions,
    epsilon_scale · ln |A| for discrete ones (ln |A| is the width of their entropy range, as |A| sets the continuous
    one's scale)."""
    slack_switch: SlackSwitch = "error"
    """Δ-loss switch: 'error' switches on |ln π + H* + Δ| > ε (text and Fig. 1); 'delta' on Δ(s) > ε (typeset eq. 12)."""
    optimizer: Optimizer = "adam"
    """'adam' or 'adaterm' (Ilboudo et al. 2022)."""
    adaterm_beta_dof: float = 0.9
    """AdaTerm's β_ν ∈ [0, 1]: the degrees of freedom ν move at rate ≤ 1 − β_ν per step (1: ν stays at k + ε);
    0.9 is the reference implementation's default."""
    norm: Norm = "none"
    """Normalisation after each hidden linear layer: 'none', 'layernorm' or 'rmsnorm'."""
    squash: Squash = "tanh"
    """Action squashing (and the matching [0, 1] map that bounds Δ): 'tanh' (sigmoid for Δ) or 'squareplus'."""
    squash_b: float = 1.0
    """The b of the squareplus family: a = u / √(u² + b)."""
    target_update: TargetUpdateKind = "polyak"
    """'polyak'; 'tsoft' (Kobayashi & Ilboudo 2021, fixed ν); 'at-soft' (the target update in AdaTerm's form, its ν
    adapted by AdaTerm's rule; with catsoft_beta_dof = 1 ν stays fixed, which is still not t-soft: see catsoft.py) or
    'cat-soft' (AT-soft plus consolidation of the critics toward their targets; Kobayashi 2022, the slack paper's [23])."""
    tsoft_nu: float = 1.0
    """Degrees of freedom ν of the t-soft update."""
    catsoft_consolidation: float = 1.0
    """λ of CAT-soft's consolidation θ ← θ − λ τ (1 − κ)(θ − θ̄), ≥ 0 (1: the gap closes at rate τ as under Polyak)."""
    catsoft_beta_dof: float = 0.9
    """AT-soft's and CAT-soft's β_ν ∈ [0, 1], the rate of their ν as AdaTerm's (1: ν fixed at its start k + ε);
    AdaTerm's reference default 0.9."""
    catsoft_sigma2_init: float = 1e-2
    """AT-soft's and CAT-soft's starting scale σ² of the target–online deviations, > 0 (t-soft's start; see catsoft.py)."""
    l2c2: bool = False
    """L2C2 (Kobayashi 2022, the slack paper's [29]): penalise policy and critic changes between s and states s̄
    drawn between s and s' (see slackrl/algo/l2c2.py)."""
    l2c2_sigma: float = 1.0
    """σ of L2C2: the neighbourhood s̄ = s + (s' − s) u, u ~ U(−w, w) with w = σ + (σ − 1) ε; > 0."""
    l2c2_lambda_max: float = 1.0
    """L2C2 policy weight at s̄ = s (the weight falls with ‖u‖∞ to l2c2_lambda_min at the box's edge)."""
    l2c2_lambda_min: float = 0.1
    """L2C2 policy weight at the neighbourhood's edge; > 0 and l2c2_sigma · l2c2_lambda_min < l2c2_lambda_max."""
    l2c2_critic_scale: float = 0.1
    """The critics' L2C2 weight relative to the policy's; ≥ 0."""
    l2c2_policy_distance: PolicyDistance = "hellinger"
    """L2C2's distance between π(·|s) and π(·|s̄): 'hellinger' (the squared Hellinger distance, [29] v1's) or 'kl'."""
    log_std_min: float = -20.0
    """Lower clamp of the actor's log σ."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log σ."""
    precision: Precision = "auto"
    """'auto' (bf16 where bf16 matmuls are native and fast — a bf16-capable GPU, an AMX/AVX512-BF16 CPU — else fp32;
    the run records what it resolved to), 'fp32', or 'bf16' matmuls (as autocast does them, from bf16 copies of the
    float32 master weights, made once per weight change; losses and optimiser state stay float32)."""
    compile: Compile = "off"
    """'on': the update's losses under torch.compile (fused kernels; CUDA graphs on a GPU; the first update compiles,
    cached on disk under the run storage folder); 'off': eager; 'auto': on for the paper preset's RMSNorm/L2C2 update on
    a CPU with a C++ compiler (measured faster there; the sb3 preset's was not) and on a GPU (launch-bound; make
    bench-gpu measures it), off elsewhere. The run records what it resolved to."""
    checkpoint_every: int = 50
    """Save a resumable checkpoint every this many episodes of a member (0 disables)."""

    def validate(self) -> "TrainConfig":
        """Raise ConfigError naming the first field outside its range (every number must be finite); return self."""
        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{item.name} = {value!r} is out of range: expected a finite number")
        checks: list[tuple[bool, str, str]] = [
            (0 < self.gamma <= 1, "gamma", "a number in (0, 1]"),
            (0 < self.tau <= 1, "tau", "a number in (0, 1]"),
            (self.lr > 0 and math.isfinite(self.lr), "lr", "a positive number"),
            (self.batch_size > 0, "batch_size", "a positive integer"),
            (self.buffer_size > 0, "buffer_size", "a positive integer"),
            (len(self.hidden) > 0 and all(h > 0 for h in self.hidden), "hidden", "a non-empty list of positive integers"),
            (self.learning_starts >= 0, "learning_starts", "an integer ≥ 0"),
            (self.gradient_steps > 0, "gradient_steps", "a positive integer"),
            (self.reward_scale > 0, "reward_scale", "a positive number"),
            (0 < self.critics <= 64, "critics", "an integer in [1, 64]"),
            (0 < self.n_step <= 1000, "n_step", "an integer in [1, 1000]"),
            (self.n_step == 1 or not self.l2c2, "n_step", "1 with l2c2 on (its s̄ lies between s and the next state)"),
            (0 <= self.exploration_color <= 2, "exploration_color", "a number in [0, 2]"),
            (self.init_alpha > 0, "init_alpha", "a positive number"),
            (self.target_entropy is None or math.isfinite(self.target_entropy), "target_entropy", "a finite number"),
            (0 <= self.target_entropy_fraction <= 1, "target_entropy_fraction", "a number in [0, 1]"),
            (self.epsilon_scale >= 0, "epsilon_scale", "a number ≥ 0"),
            (self.squash_b > 0, "squash_b", "a positive number"),
            (self.tsoft_nu > 0, "tsoft_nu", "a positive number"),
            (0 <= self.catsoft_consolidation < math.inf, "catsoft_consolidation", "a number ≥ 0"),
            (0 < self.catsoft_sigma2_init < math.inf, "catsoft_sigma2_init", "a positive number"),
            (0 <= self.adaterm_beta_dof <= 1, "adaterm_beta_dof", "a number in [0, 1]"),
            (0 <= self.catsoft_beta_dof <= 1, "catsoft_beta_dof", "a number in [0, 1]"),
            (0 < self.l2c2_sigma < math.inf, "l2c2_sigma", "a positive number"),
            (0 < self.l2c2_lambda_min < math.inf, "l2c2_lambda_min", "a positive number"),
            (self.l2c2_lambda_max > self.l2c2_sigma * self.l2c2_lambda_min and math.isfinite(self.l2c2_lambda_max),
             "l2c2_lambda_max", "a number > l2c2_sigma · l2c2_lambda_min"),
            (0 <= self.l2c2_critic_scale < math.inf, "l2c2_critic_scale", "a number ≥ 0"),
            (self.log_std_min < self.log_std_max, "log_std_min", "less than log_std_max"),
            (self.checkpoint_every >= 0, "checkpoint_every", "an integer ≥ 0"),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"{name} = {getattr(self, name)!r} is out of range: expected {expected}")
        return self

    def entropy_target(self, act_dim: int, discrete: bool) -> float:
        """H* for a task with |A| = ``act_dim`` (dimensions, or the number of actions when ``discrete``)."""
        if self.target_entropy is not None:
            return float(self.target_entropy)
        return default_target_entropy(act_dim, discrete, self.target_entropy_fraction)

    def slack_epsilon(self, act_dim: int, discrete: bool) -> float:
        """ε of the Δ loss: epsilon_scale · |A| (continuous) or epsilon_scale · ln |A| (discrete)."""
        return self.epsilon_scale * (math.log(act_dim) if discrete else act_dim)


def default_target_entropy(act_dim: int, discrete: bool, fraction: float) -> float:
    """H* when target_entropy is unset: −|A| for continuous actions, ``fraction`` · ln |A| for |A| discrete ones."""
    return fraction * math.log(act_dim) if discrete else -float(act_dim)


BOX_ONLY_FIELDS = ("log_std_min", "log_std_max", "exploration_color")
"""TrainConfig fields that mean something for continuous (Box) actions only: the Gaussian's log σ clamp and the
colour of its exploration noise."""
BOX_ONLY_TEST_SETTINGS = ("perturb_amplitude", "perturb_squash")
"""An experiment's (or a task's) test settings that mean something for Box actions only: the perturbation noise's
amplitude and map (a discrete task's perturbation replaces the action by a uniformly random one)."""
DISCRETE_ONLY_FIELDS = ("target_entropy_fraction",)
"""TrainConfig fields that mean something for discrete actions only. (``squash`` and ``squash_b`` also pick the
[0, 1] map that bounds Δ, so they apply to both kinds.)"""


PAPER_PRESET: dict[str, Any] = dict(
    # Stated by the slack paper (the seed), Sec. IV-A unless noted:
    optimizer="adaterm",  # "AdaTerm [32] with the default configurations"
    lr=1e-3,  # AdaTerm's default learning rate (its reference implementation), for every network and α
    norm="rmsnorm",  # "RMSNorm [30] is introduced for the network normalization, instead of LayerNorm"
    squash="squareplus",  # "an alternative transformation based on [31]" (squareplus) instead of tanh, also for Δ
    squash_b=1.0,  # not stated; b = 1 is the project's choice (Barron suggests b = 4 for the rectifier itself)
    init_alpha=1.0,  # "the initial value of α is set to 1"
    target_entropy=None,  # H* = −|A| ("originally recommended [8]")
    epsilon_scale=0.05,  # ε = 0.05 |A| of eq. (12)
    target_update="cat-soft",  # Sec. II-B cites [23] (CAT-soft, arXiv 2202.12504) for the target networks Q̄
    l2c2=True,  # "the basic implementation follows the literature [23], [29]": [29] is L2C2 (arXiv 2202.07152)
    # Deferred by the seed to [23] and [29], whose settings tables could not be read where this was written
    # (only their abstracts): these are the Stable-Baselines3 SAC values (or the project's choice), kept until
    # checked against [23]/[29]. Activation is ReLU throughout (not configurable).
    hidden=(256, 256),  # SB3 [15]; [23]/[29] unread
    batch_size=256,  # SB3; [23]/[29] unread
    buffer_size=1_000_000,  # SB3; [23]/[29] unread
    gamma=0.99,  # SB3; [23]/[29] unread
    tau=0.005,  # SB3's soft-update rate, the τ that CAT-soft modulates; [23] unread
    gradient_steps=1,  # update-to-data ratio 1 (SB3); [23]/[29] unread
    learning_starts=1000,  # the project's choice (SB3: 100); [23]/[29] unread
)
"""The slack paper's implementation choices, each with its source."""

PRESETS: dict[str, dict[str, Any]] = {"sb3": {}, "paper": PAPER_PRESET}
"""Field values each preset sets on top of the dataclass defaults (the dataclass defaults are the sb3 preset)."""

TASK_ALIASES: dict[str, str] = {
    "HopperM": "Hopper-v4",
    "HalfCheetahM": "HalfCheetah-v4",
    "AntM": "Ant-v4",
    "HopperB": "HopperBulletEnv-v0",
    "HalfCheetahB": "HalfCheetahBulletEnv-v0",
    "AntB": "AntBulletEnv-v0",
    "ImpedanceM": "VariableImpedance-v0",
    "AsterixMA": "MinAtar/Asterix-v1",
    "BreakoutMA": "MinAtar/Breakout-v1",
    "FreewayMA": "MinAtar/Freeway-v1",
    "SeaquestMA": "MinAtar/Seaquest-v1",
    "SpaceInvadersMA": "MinAtar/SpaceInvaders-v1",
}
"""The paper's short task names (M = MuJoCo, B = PyBullet; ImpedanceM is its robot study in MuJoCo), and MA = MinAtar
(its games with their minimal action sets, the -v1 ids)."""

def resolve_task_name(name: str) -> str:
    """Map the paper's short names (HopperM, AntB, ...) to gymnasium ids; other names pass through."""
    return TASK_ALIASES.get(name, name)


TRAIN_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_HINTS = typing.get_type_hints(TrainConfig)


SQUASHES: tuple[str, ...] = typing.get_args(Squash)


def check_choice(value: Any, allowed: tuple[str, ...], label: str) -> str:
    """``value`` if it is one of ``allowed``, else a one-line ConfigError naming ``label`` and the allowed values."""
    if value not in allowed:
        options = ", ".join(repr(a) for a in allowed)
        raise ConfigError(f"{label} = {value!r}: expected one of {options}{did_you_mean(str(value), map(str, allowed))}")
    return value


def default_perturb_p(task: str) -> float:
    """The paper's perturbation probability: 0.05 for Hopper tasks, 0.2 for the others."""
    return 0.05 if "hopper" in task.lower() else 0.2


def coerce_field(name: str, value: Any, where: str = "") -> Any:
    """Check ``value`` against TrainConfig field ``name``'s annotation; return it in the field's type."""
    if name not in TRAIN_FIELDS:
        raise ConfigError(f"{where}unknown key '{name}'{did_you_mean(name, TRAIN_FIELDS)}")
    return _coerce(value, _HINTS[name], f"{where}{name}")


def _coerce(value: Any, hint: Any, label: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Literal:
        return check_choice(value, args, label)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], label)
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{label} = {value!r}: expected a list of integers")
        return tuple(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{label} = {value!r}: expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{label} = {value!r}: expected an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{label} = {value!r}: expected a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{label} = {value!r}: expected a string")
        return value
    raise ConfigError(f"{label}: unsupported field type {hint}")  # pragma: no cover - a programming error


def build_config(preset: str = "sb3", overrides: Mapping[str, Any] | None = None, where: str = "") -> TrainConfig:
    """A validated TrainConfig: dataclass defaults, then the preset's values, then ``overrides``."""
    if preset not in PRESETS:
        raise ConfigError(f"{where}preset = {preset!r}: expected one of {', '.join(map(repr, PRESETS))}{did_you_mean(preset, PRESETS)}")
    values: dict[str, Any] = dict(PRESETS[preset], preset=preset)
    for key, value in (overrides or {}).items():
        values[key] = coerce_field(key, value, where)
    if "preset" in (overrides or {}) and values["preset"] != preset:
        return build_config(values["preset"], {k: v for k, v in (overrides or {}).items() if k != "preset"}, where)
    try:
        return TrainConfig(**values).validate()
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None


def parse_set_option(option: str) -> tuple[str, Any]:
    """Parse one ``--set KEY=VALUE``; VALUE is read as a TOML value (1e-3, true, [64, 64], "adam") or a bare word."""
    if "=" not in option:
        raise ConfigError(f"--set {option!r}: expected KEY=VALUE")
    key, raw = (s.strip() for s in option.split("=", 1))
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    if key not in TRAIN_FIELDS:
        raise ConfigError(f"--set: unknown key '{key}'{did_you_mean(key, TRAIN_FIELDS)}")
    return key, coerce_field(key, value, "--set ")


@dataclass(frozen=True)
class Budget:
    """How long each member trains: ``amount`` env steps or episodes."""

    unit: Literal["steps", "episodes"]
    amount: int

    def __post_init__(self) -> None:
        if self.unit not in ("steps", "episodes"):
            raise ConfigError(f"budget unit {self.unit!r}: expected 'steps' or 'episodes'")
        if isinstance(self.amount, bool) or not isinstance(self.amount, int) or self.amount <= 0:
            raise ConfigError(f"{self.unit} = {self.amount!r} is out of range: expected a positive integer")
