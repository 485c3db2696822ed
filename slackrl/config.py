"""Configuration: frozen dataclasses, presets, TOML loading and validation.

A *run* is one (experiment, task, method, seed) with a fully resolved :class:`TrainConfig`. An
experiments.toml names experiments; each expands into runs (tasks × methods × seeds). Nothing here is
ever ``eval``-ed: values come from TOML types and are checked against the field annotations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from slackrl.errors import ConfigError, did_you_mean

METHODS = ("sac", "slack")

Optimizer = Literal["adam", "adaterm"]
Norm = Literal["none", "layernorm", "rmsnorm"]
Squash = Literal["tanh", "squareplus"]
TargetUpdateKind = Literal["polyak", "tsoft"]
SlackSwitch = Literal["error", "delta"]
Precision = Literal["fp32", "bf16"]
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
    init_alpha: float = 1.0
    """Initial temperature α."""
    target_entropy: float | None = None
    """Entropy lower bound H*; None means −|A|."""
    epsilon_scale: float = 0.05
    """ε of the Δ loss (eq. 12) per action dimension: ε = epsilon_scale · |A|."""
    slack_switch: SlackSwitch = "error"
    """Δ-loss switch: 'error' switches on |ln π + H* + Δ| > ε (text and Fig. 1); 'delta' on Δ(s) > ε (typeset eq. 12)."""
    optimizer: Optimizer = "adam"
    """'adam' or 'adaterm' (Ilboudo et al. 2022)."""
    norm: Norm = "none"
    """Normalisation after each hidden linear layer: 'none', 'layernorm' or 'rmsnorm'."""
    squash: Squash = "tanh"
    """Action squashing (and the matching [0, 1] map that bounds Δ): 'tanh' (sigmoid for Δ) or 'squareplus'."""
    squash_b: float = 1.0
    """The b of the squareplus family: a = u / √(u² + b)."""
    target_update: TargetUpdateKind = "polyak"
    """'polyak' or 'tsoft' (Kobayashi & Ilboudo 2021)."""
    tsoft_nu: float = 1.0
    """Degrees of freedom ν of the t-soft update."""
    log_std_min: float = -20.0
    """Lower clamp of the actor's log σ."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log σ."""
    precision: Precision = "fp32"
    """'fp32', or 'bf16' matmuls (as autocast does them, from bf16 copies of the float32 master weights, made
    once per weight change; losses and optimiser state stay float32)."""
    checkpoint_every: int = 50
    """Save a resumable checkpoint every this many episodes of a member (0 disables)."""

    def validate(self) -> "TrainConfig":
        """Raise ConfigError naming the first field outside its range; return self."""
        checks: list[tuple[bool, str, str]] = [
            (0 < self.gamma <= 1, "gamma", "a number in (0, 1]"),
            (0 < self.tau <= 1, "tau", "a number in (0, 1]"),
            (self.lr > 0 and math.isfinite(self.lr), "lr", "a positive number"),
            (self.batch_size > 0, "batch_size", "a positive integer"),
            (self.buffer_size > 0, "buffer_size", "a positive integer"),
            (len(self.hidden) > 0 and all(h > 0 for h in self.hidden), "hidden", "a non-empty list of positive integers"),
            (self.learning_starts >= 0, "learning_starts", "an integer ≥ 0"),
            (self.gradient_steps > 0, "gradient_steps", "a positive integer"),
            (self.init_alpha > 0, "init_alpha", "a positive number"),
            (self.target_entropy is None or math.isfinite(self.target_entropy), "target_entropy", "a finite number"),
            (self.epsilon_scale >= 0, "epsilon_scale", "a number ≥ 0"),
            (self.squash_b > 0, "squash_b", "a positive number"),
            (self.tsoft_nu > 0, "tsoft_nu", "a positive number"),
            (self.log_std_min < self.log_std_max, "log_std_min", "less than log_std_max"),
            (self.checkpoint_every >= 0, "checkpoint_every", "an integer ≥ 0"),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"{name} = {getattr(self, name)!r} is out of range: expected {expected}")
        return self


PRESETS: dict[str, dict[str, Any]] = {
    "sb3": {},
    "paper": dict(
        optimizer="adaterm", lr=1e-3, norm="rmsnorm", squash="squareplus", target_update="tsoft", learning_starts=1000
    ),
}
"""Field values each preset sets on top of the dataclass defaults (the dataclass defaults are the sb3 preset)."""

TASK_ALIASES: dict[str, str] = {
    "HopperM": "Hopper-v4",
    "HalfCheetahM": "HalfCheetah-v4",
    "AntM": "Ant-v4",
    "HopperB": "HopperBulletEnv-v0",
    "HalfCheetahB": "HalfCheetahBulletEnv-v0",
    "AntB": "AntBulletEnv-v0",
}
"""The paper's short task names (M = MuJoCo, B = PyBullet)."""

TRAIN_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_HINTS = typing.get_type_hints(TrainConfig)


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
        if value not in args:
            options = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{label} = {value!r}: expected one of {options}{did_you_mean(str(value), map(str, args))}")
        return value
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


@dataclass(frozen=True)
class RunSpec:
    """One run before it is trained: everything that defines it, hashable into a stable key."""

    experiment: str
    task: str
    method: str
    seed: int
    budget: Budget
    config: TrainConfig
    variant: str = ""
    test_episodes: int = 100
    perturb_p: float = 0.2
    perturb_amplitude: float = 0.2

    def resolved(self) -> dict[str, Any]:
        """The JSON-ready resolved configuration stored with the run."""
        variant = {"variant": self.variant} if self.variant else {}
        return {
            **variant,
            "task": self.task,
            "method": self.method,
            "seed": self.seed,
            "budget": {"unit": self.budget.unit, "amount": self.budget.amount},
            "train": _jsonable(dataclasses.asdict(self.config)),
            "test": {"episodes": self.test_episodes, "perturb_p": self.perturb_p, "perturb_amplitude": self.perturb_amplitude},
        }

    @property
    def config_hash(self) -> str:
        """Stable hash of the resolved config: changes with any field's value, not with field order."""
        return config_hash(self.resolved())

    @property
    def group_key(self) -> tuple:
        """Runs with equal group keys may train as members of one batched group (same task and settings)."""
        return (self.experiment, self.task, self.budget, self.config)


def config_hash(resolved: Mapping[str, Any]) -> str:
    """SHA-256 (16 hex digits) of canonical JSON: sorted keys, no whitespace."""
    text = json.dumps(resolved, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _jsonable(values: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


@dataclass(frozen=True)
class TaskSettings:
    """Per-task settings of an experiment: budget, perturbation and TrainConfig overrides."""

    budget: Budget | None = None
    perturb_p: float | None = None
    perturb_amplitude: float | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Experiment:
    """A named study: tasks × methods × seeds, one budget, one preset plus overrides."""

    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    budget: Budget
    preset: str = "sb3"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    per_task: Mapping[str, TaskSettings] = field(default_factory=dict)
    test_episodes: int = 100
    perturb_amplitude: float = 0.2
    description: str = ""
    variants: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Named config variants (e.g. an ablation): every run is repeated once per variant with its overrides."""

    def runs(self) -> list[RunSpec]:
        """Expand into one RunSpec per (task, variant, method, seed), in that nesting order."""
        specs: list[RunSpec] = []
        variants = self.variants or {"": {}}
        for task, (variant, variant_overrides) in ((t, v) for t in self.tasks for v in variants.items()):
            settings = self.per_task.get(task, TaskSettings())
            where = f"experiment '{self.name}', task '{task}'" + (f", variant '{variant}'" if variant else "") + ": "
            config = build_config(self.preset, {**self.overrides, **variant_overrides, **settings.overrides}, where)
            for method in self.methods:
                for seed in self.seeds:
                    specs.append(
                        RunSpec(
                            experiment=self.name,
                            task=task,
                            method=method,
                            seed=seed,
                            budget=settings.budget or self.budget,
                            config=config,
                            variant=variant,
                            test_episodes=self.test_episodes,
                            perturb_p=settings.perturb_p if settings.perturb_p is not None else default_perturb_p(task),
                            perturb_amplitude=settings.perturb_amplitude
                            if settings.perturb_amplitude is not None
                            else self.perturb_amplitude,
                        )
                    )
        return specs


EXPERIMENT_KEYS = {
    "description", "tasks", "methods", "seeds", "steps", "episodes", "preset", "config", "task",
    "test_episodes", "perturb_amplitude", "variants",
}
TASK_KEYS = {"steps", "episodes", "perturb_p", "perturb_amplitude", "config"}


def resolve_task_name(name: str) -> str:
    """Map the paper's short names (HopperM, AntB, ...) to gymnasium ids; other names pass through."""
    return TASK_ALIASES.get(name, name)


def check_method(method: Any, where: str = "") -> str:
    """Return ``method`` if it is a known method, else raise ConfigError with a suggestion."""
    if method not in METHODS:
        raise ConfigError(f"{where}unknown method {method!r}: expected one of {', '.join(METHODS)}{did_you_mean(str(method), METHODS)}")
    return method


def _budget_from(table: Mapping[str, Any], where: str, required: bool) -> Budget | None:
    has_steps, has_episodes = "steps" in table, "episodes" in table
    if has_steps and has_episodes:
        raise ConfigError(f"{where}give either 'steps' or 'episodes', not both")
    if not (has_steps or has_episodes):
        if required:
            raise ConfigError(f"{where}missing budget: set 'steps' or 'episodes' to a positive integer")
        return None
    unit = "steps" if has_steps else "episodes"
    try:
        return Budget(unit, table[unit])
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None


def _list_of(value: Any, kind: type, label: str) -> tuple:
    if isinstance(value, kind) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
        raise ConfigError(f"{label} = {value!r}: expected a non-empty list of {kind.__name__}s")
    return tuple(value)


def _probability(value: Any, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ConfigError(f"{label} = {value!r} is out of range: expected a number in [0, 1]")
    return float(value)


def parse_experiment(name: str, table: Any, source: str = "experiments.toml") -> Experiment:
    """Build an Experiment from its TOML table, raising ConfigError naming file, field and expectation."""
    where = f"{source}: [experiments.{name}] "
    if not isinstance(table, dict):
        raise ConfigError(f"{where}must be a table")
    for key in table:
        if key not in EXPERIMENT_KEYS:
            raise ConfigError(f"{where}unknown key '{key}'{did_you_mean(key, EXPERIMENT_KEYS)}")
    for required in ("tasks", "methods", "seeds"):
        if required not in table:
            raise ConfigError(f"{where}missing '{required}'")
    tasks = tuple(resolve_task_name(t) for t in _list_of(table["tasks"], str, f"{where}tasks"))
    methods = tuple(check_method(m, where) for m in _list_of(table["methods"], str, f"{where}methods"))
    seeds = _list_of(table["seeds"], int, f"{where}seeds")
    if any(s < 0 for s in seeds):
        raise ConfigError(f"{where}seeds = {list(seeds)!r}: expected integers ≥ 0")
    budget = _budget_from(table, where, required=True)
    overrides = table.get("config", {})
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where}config must be a table of TrainConfig fields")
    preset = table.get("preset", "sb3")
    per_task: dict[str, TaskSettings] = {}
    task_tables = table.get("task", {})
    if not isinstance(task_tables, dict):
        raise ConfigError(f"{where}task must be a table of per-task tables")
    for task_name, t_table in task_tables.items():
        t_where = f"{source}: [experiments.{name}.task.{task_name}] "
        resolved = resolve_task_name(task_name)
        if resolved not in tasks:
            raise ConfigError(f"{t_where}task is not in this experiment's tasks{did_you_mean(resolved, tasks)}")
        if not isinstance(t_table, dict):
            raise ConfigError(f"{t_where}must be a table")
        for key in t_table:
            if key not in TASK_KEYS:
                raise ConfigError(f"{t_where}unknown key '{key}'{did_you_mean(key, TASK_KEYS)}")
        t_over = t_table.get("config", {})
        if not isinstance(t_over, dict):
            raise ConfigError(f"{t_where}config must be a table of TrainConfig fields")
        per_task[resolved] = TaskSettings(
            budget=_budget_from(t_table, t_where, required=False),
            perturb_p=_probability(t_table["perturb_p"], f"{t_where}perturb_p") if "perturb_p" in t_table else None,
            perturb_amplitude=_probability(t_table["perturb_amplitude"], f"{t_where}perturb_amplitude")
            if "perturb_amplitude" in t_table
            else None,
            overrides=t_over,
        )
    test_episodes = table.get("test_episodes", 100)
    if isinstance(test_episodes, bool) or not isinstance(test_episodes, int) or test_episodes <= 0:
        raise ConfigError(f"{where}test_episodes = {test_episodes!r} is out of range: expected a positive integer")
    variants = table.get("variants", {})
    if not isinstance(variants, dict) or not all(isinstance(v, dict) for v in variants.values()):
        raise ConfigError(f"{where}variants must be a table of [experiments.{name}.variants.NAME] config tables")
    description = table.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{where}description must be a string")
    experiment = Experiment(
        name=name,
        tasks=tasks,
        methods=methods,
        seeds=seeds,
        budget=budget,  # type: ignore[arg-type]
        preset=preset if isinstance(preset, str) else repr(preset),
        overrides=overrides,
        per_task=per_task,
        test_episodes=test_episodes,
        perturb_amplitude=_probability(table.get("perturb_amplitude", 0.2), f"{where}perturb_amplitude"),
        description=description,
        variants=variants,
    )
    try:
        experiment.runs()  # validates every resolved TrainConfig now, not mid-sweep
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(source) else f"{where}{msg}") from None
    return experiment


def load_experiments(path: str | Path) -> dict[str, Experiment]:
    """Parse every experiment of an experiments.toml file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found (pass --config PATH, or run from a folder with experiments.toml)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    unknown = [k for k in data if k != "experiments"]
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key '{unknown[0]}'{did_you_mean(unknown[0], ['experiments'])}")
    tables = data.get("experiments", {})
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"{path}: no [experiments.NAME] tables found")
    return {name: parse_experiment(name, table, str(path)) for name, table in tables.items()}


def get_experiment(path: str | Path, name: str) -> Experiment:
    """One experiment by name, with a suggestion when the name is unknown."""
    experiments = load_experiments(path)
    if name not in experiments:
        raise ConfigError(
            f"{path}: unknown experiment '{name}'{did_you_mean(name, experiments)}; known: {', '.join(experiments)}"
        )
    return experiments[name]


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
