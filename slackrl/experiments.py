"""Experiments: the TOML file's [experiments.NAME] tables, their expansion into runs, and what `slackrl train` selects.

An experiment expands into runs (tasks × variants × methods × seeds), each a :class:`RunSpec` whose resolved
config is stored with the run and hashed into its identity.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Container, Iterable, Mapping, NamedTuple, Sequence

from slackrl.conditions import BASELINE_METHOD
from slackrl.config import (
    METHODS,
    SQUASHES,
    Budget,
    TrainConfig,
    build_config,
    check_choice,
    default_perturb_p,
    parse_set_option,
    resolve_task_name,
)
from slackrl.errors import ConfigError, did_you_mean


class Release(NamedTuple):
    """What an earlier release of slackrl lacked in the configs it stored, and when it ran a run differently."""

    train_added: Mapping[str, Any]
    """TrainConfig fields added since, with the values under which a run trains as it did before they existed."""
    test_added: Mapping[str, Any]
    """Test settings added since, likewise."""
    changed_when: Mapping[str, tuple] = {}
    """Field values under which that release trained the same config differently (such runs are not adopted)."""
    acts_only_when: Mapping[str, tuple[str, Container[Any]]] = {}
    """An added field that acts only when another field has one of some values: ``{added: (other, values)}``;
    elsewhere it may hold any value and the run still trains as before."""

    def unchanged(self, train: dict[str, Any], test: dict[str, Any]) -> bool:
        """Pop this release's additions from ``train`` and ``test``; whether each held a value that trains as
        the release before did (or acts not at all in this config)."""
        def same(key: str, value: Any) -> bool:
            other, acting = self.acts_only_when.get(key, (None, ()))
            return train.pop(key) == value or (other is not None and train.get(other) not in acting)

        as_before = [same(k, v) for k, v in self.train_added.items()] + [test.pop(k) == v for k, v in self.test_added.items()]
        return all(as_before)


FIELDS_ADDED_AT_DEFAULTS: tuple[Release, ...] = (
    Release({"exploration_color": 0.0}, {}),
    Release({"reward_scale": 1.0}, {}),
    Release({"critics": 2}, {}),
    Release({"n_step_entropy": False}, {}, acts_only_when={"n_step_entropy": ("n_step", range(2, 1001))}),
    Release({"n_step": 1}, {}),
    Release({"adaterm_beta_dof": 0.9, "catsoft_beta_dof": 0.9, "l2c2_policy_distance": "kl", "compile": "off"}, {},
            changed_when={"optimizer": ("adaterm",), "target_update": ("at-soft", "cat-soft")},
            acts_only_when={"l2c2_policy_distance": ("l2c2", (True,)), "adaterm_beta_dof": ("optimizer", ("adaterm",)),
                            "catsoft_beta_dof": ("target_update", ("at-soft", "cat-soft"))}),
    Release({"target_entropy_fraction": 0.5, "catsoft_sigma2_init": 1e-2}, {},
            changed_when={"target_update": ("at-soft", "cat-soft")}),
    Release({"catsoft_consolidation": 1.0, "l2c2": False, "l2c2_sigma": 1.0, "l2c2_lambda_max": 1.0, "l2c2_lambda_min": 0.1,
             "l2c2_critic_scale": 0.1}, {"perturb_squash": "tanh"}),
)
"""Each earlier release of slackrl, newest first. Newest: the exploration noise's colour (every run explored with
white noise). Before that: the reward scale (every run learnt from the task's rewards). Before that: the number of
critics (every run had SAC's twins). Before that: n-step targets' entropy bonuses in between (that release's n-step targets kept only the bootstrap's; the field acts only with n_step > 1). Before
that: the critics' n-step targets (every target was one-step). Before that: AdaTerm's and AT-/CAT-soft's ν rates (ν was kept in the
parameters' dtype then, so in float32 it never moved: runs of those rules are not this release's) and L2C2's
policy distance (the KL then; it acts only with l2c2 on), and ``compile`` (every update was eager). Before that:
discrete actions' target_entropy_fraction (Box runs, the only ones before, never read it) and AT-soft's/CAT-soft's catsoft_sigma2_init, whose rule started σ² at the first
deviation then (so those two target rules' runs of that release are not this release's). Before that: L2C2's fields,
CAT-soft's consolidation (it only acts with target_update = 'cat-soft') and the tests' perturb_squash (tanh noise
before)."""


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
    perturb_squash: str | None = None
    """The perturbation noise's map ('tanh' | 'squareplus'); None: the run's own squash."""
    test_conditions: tuple[str, ...] = ()
    """Named test conditions of the task that `slackrl eval` runs besides the deterministic test."""
    task_revision: int = 0
    """The task's revision (:func:`slackrl.train.envs.task_revision`; 0 for every task that declares none)."""

    def resolved(self) -> dict[str, Any]:
        """The JSON-ready resolved configuration stored with the run (``test.conditions`` and ``task_revision`` only
        when there are some, so that runs of the other tasks keep their identity)."""
        variant = {"variant": self.variant} if self.variant else {}
        conditions = {"conditions": list(self.test_conditions)} if self.test_conditions else {}
        return {
            **variant,
            **revision_entry(self.task_revision),
            "task": self.task,
            "method": self.method,
            "seed": self.seed,
            "budget": {"unit": self.budget.unit, "amount": self.budget.amount},
            "train": train_fields(self.config),
            "test": {"episodes": self.test_episodes, "perturb_p": self.perturb_p, "perturb_amplitude": self.perturb_amplitude,
                     "perturb_squash": self.perturb_squash or self.config.squash, **conditions},
        }

    @property
    def config_hash(self) -> str:
        """Stable hash of the resolved config: changes with any field's value, not with field order."""
        return config_hash(self.resolved())

    @property
    def earlier_config_hashes(self) -> tuple[str, ...]:
        """Hashes this run had under earlier releases of slackrl, when it means the same run.

        Each release's additions (:data:`FIELDS_ADDED_AT_DEFAULTS`) were absent from the configs the releases before
        stored; a run that leaves them at the values that reproduce the old behaviour was that run there, and one
        that leaves the older additions so too was that run in the older releases. ``precision`` defaulted to 'fp32'
        before 'auto'. A finished run under such a hash counts as this run, so a database trained before the change
        keeps its finished runs."""
        resolved = self.resolved()
        forms = [resolved]
        for release in FIELDS_ADDED_AT_DEFAULTS:
            train, test = dict(forms[-1]["train"]), dict(forms[-1]["test"])
            if any(train.get(k) in values for k, values in release.changed_when.items()):
                break  # that release trained this config another way
            if not release.unchanged(train, test):
                break  # a value no release before this one could have run
            forms.append({**resolved, "train": train, "test": test})  # as the release before stored it
        if resolved["train"]["precision"] == "auto":
            forms += [{**form, "train": {**form["train"], "precision": "fp32"}} for form in forms]
        hashes = dict.fromkeys(config_hash(form) for form in forms)
        own = config_hash(resolved)
        return tuple(h for h in hashes if h != own)

    def baseline_config(self) -> dict[str, Any] | None:
        """The resolved config of the baseline run this run's test conditions are compared with (see
        :func:`baseline_config`); None when the run lists no test conditions."""
        if not self.test_conditions:
            return None
        return baseline_config(self.task, self.seed, self.test_episodes, self.test_conditions, self.task_revision)

    @property
    def group_key(self) -> tuple:
        """Runs with equal group keys may train as members of one batched group (same task and settings)."""
        return (self.experiment, self.task, self.budget, self.config)


def config_hash(resolved: Mapping[str, Any]) -> str:
    """SHA-256 (16 hex digits) of canonical JSON: sorted keys, no whitespace."""
    text = json.dumps(resolved, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def baseline_config(task: str, seed: int, test_episodes: int, conditions: Sequence[str],
                    task_revision: int = 0) -> dict[str, Any]:
    """The resolved config of the run that holds the baseline test conditions of a task (those where no policy
    acts, such as the Fixed impedance) for one seed: method 'fixed', nothing to train. Its identity is the task (and
    its revision), seed, test episodes and the conditions the experiment lists (which of them are baselines, the task
    says)."""
    return {**revision_entry(task_revision), "task": task, "method": BASELINE_METHOD, "seed": int(seed),
            "budget": {"unit": "episodes", "amount": 0}, "train": {},
            "test": {"episodes": int(test_episodes), "conditions": list(conditions)}}


def revision_entry(task_revision: int) -> dict[str, int]:
    """What a resolved config holds of the task's revision: nothing for revision 0 (every config stored before tasks
    had revisions), else ``task_revision``."""
    return {"task_revision": int(task_revision)} if task_revision else {}


def _jsonable(values: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def train_fields(config: TrainConfig) -> dict[str, Any]:
    """The config's fields as a new JSON-ready dict (runs of one experiment share a few configs: each is converted
    once, which keeps registering thousands of runs fast)."""
    return json.loads(_train_json(config))


@functools.lru_cache(maxsize=256)
def _train_json(config: TrainConfig) -> str:
    return json.dumps(_jsonable(dataclasses.asdict(config)))


@dataclass(frozen=True)
class TaskSettings:
    """Per-task settings of an experiment: budget, perturbation, test conditions and TrainConfig overrides."""

    budget: Budget | None = None
    perturb_p: float | None = None
    perturb_amplitude: float | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    perturb_squash: str | None = None
    test_conditions: tuple[str, ...] = ()
    """Names of the task's declared test conditions to run (checked against the task when training starts); none
    listed: every condition the task declares."""


MAX_SEED = 2**63 - 1
"""The largest seed: the database stores a seed as a signed 64-bit integer."""
MAX_RUNS_VAR = "SLACKRL_MAX_RUNS"
DEFAULT_MAX_RUNS = 10_000


def max_runs() -> int:
    """The most runs one experiment may expand into: $SLACKRL_MAX_RUNS, else 10 000 (the paper's study is 144)."""
    value = os.environ.get(MAX_RUNS_VAR, "")
    try:
        return int(value) if value else DEFAULT_MAX_RUNS
    except ValueError:
        raise ConfigError(f"{MAX_RUNS_VAR}={value!r}: expected an integer") from None


def check_seeds(seeds: Sequence[int], label: str) -> None:
    """ConfigError (one line) for a seed outside [0, 2⁶³ − 1]."""
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if bad:
        raise ConfigError(f"{label} {bad[0]}: expected integers from 0 to 2**63 - 1")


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
    perturb_squash: str | None = None
    """The perturbed tests' noise map, 'tanh' or 'squareplus'; None: each run's own squash."""
    task_revisions: Mapping[str, int] = field(default_factory=dict)
    """Each task's revision, part of its runs' identity (:func:`slackrl.train.envs.task_revision`, stamped by
    :meth:`with_task_facts` where the tasks are known); a task not named here has revision 0."""
    task_conditions: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    """Each task's own test conditions (:func:`slackrl.train.envs.task_conditions`, stamped likewise): what its runs
    test where the experiment lists none for it."""

    def with_task_facts(self, task_revision: Callable[[str], int],
                        task_conditions: Callable[[str], Sequence[str]]) -> Experiment:
        """This experiment with every task's revision and own test conditions looked up."""
        return dataclasses.replace(self, task_revisions={t: int(task_revision(t)) for t in self.tasks},
                                   task_conditions={t: tuple(task_conditions(t)) for t in self.tasks})

    def keys_set_for(self, task: str) -> set[str]:
        """The TrainConfig fields this experiment sets explicitly for ``task``: in its config (and ``--set``), in a
        variant, or in the task's own config table."""
        settings = self.per_task.get(task, TaskSettings())
        return {*self.overrides, *(k for v in self.variants.values() for k in v), *settings.overrides}

    def test_settings_for(self, task: str) -> set[str]:
        """The perturbed tests' settings this experiment sets explicitly for ``task``: perturb_squash (in its own
        table or the task's) and perturb_amplitude (in the task's table; the experiment's always has a value)."""
        settings = self.per_task.get(task, TaskSettings())
        return ({"perturb_squash"} if settings.perturb_squash or self.perturb_squash else set()) | (
            {"perturb_amplitude"} if settings.perturb_amplitude is not None else set())

    def runs(self) -> list[RunSpec]:
        """Expand into one RunSpec per (task, variant, method, seed), in that nesting order (ConfigError when
        they would be more than :func:`max_runs`)."""
        count = len(self.tasks) * max(len(self.variants), 1) * len(self.methods) * len(self.seeds)
        if count > max_runs():
            raise ConfigError(f"experiment '{self.name}' expands into {count} runs, more than the limit of"
                              f" {max_runs()}: set {MAX_RUNS_VAR}=N to raise it")
        specs: list[RunSpec] = []
        variants = self.variants or {"": {}}
        for task, (variant, variant_overrides) in ((t, v) for t in self.tasks for v in variants.items()):
            settings = self.per_task.get(task, TaskSettings())
            where = f"experiment '{self.name}', task '{task}'" + (f", variant '{variant}'" if variant else "") + ": "
            config = build_config(self.preset, {**self.overrides, **variant_overrides, **settings.overrides}, where)
            revision = self.task_revisions.get(task, 0)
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
                            perturb_squash=settings.perturb_squash or self.perturb_squash,
                            test_conditions=settings.test_conditions or self.task_conditions.get(task, ()),
                            task_revision=revision,
                        )
                    )
        return specs

    def resolved(self) -> dict[str, Any]:
        """The JSON-ready definition stored with each of the experiment's configs (its description aside)."""
        return {
            "name": self.name,
            "tasks": list(self.tasks),
            "methods": list(self.methods),
            "seeds": list(self.seeds),
            "budget": {"unit": self.budget.unit, "amount": self.budget.amount},
            "preset": self.preset,
            "config": dict(self.overrides),
            "test_episodes": self.test_episodes,
            "variants": {k: dict(v) for k, v in self.variants.items()},
            "perturb_amplitude": self.perturb_amplitude,
            "per_task": {
                t: {"budget": None if s.budget is None else {"unit": s.budget.unit, "amount": s.budget.amount},
                    "perturb_p": s.perturb_p, "perturb_amplitude": s.perturb_amplitude, "config": dict(s.overrides),
                    **({"test_conditions": list(s.test_conditions)} if s.test_conditions else {})}
                for t, s in self.per_task.items()
            },
        }

    @property
    def config_hash(self) -> str:
        """Identifies this config of the experiment: its definition and every run's resolved config."""
        return experiment_config_hash(self.resolved(), (spec.config_hash for spec in self.runs()))

    def run_keys(self) -> frozenset[tuple[str, str, int, str]]:
        """(task, method, seed, run config hash) of every run this config expands into (a finished run under an
        earlier default, which counts as the run, included), and of the baseline run of each seed of a task with test
        conditions (registered by `slackrl eval` where the task declares a baseline condition)."""
        specs = self.runs()
        trained = {(s.task, s.method, s.seed, h) for s in specs for h in (s.config_hash, *s.earlier_config_hashes)}
        baselines = {(s.task, BASELINE_METHOD, s.seed, config_hash(b)) for s in specs if (b := s.baseline_config())}
        return frozenset(trained | baselines)


def experiment_config_hash(resolved: Mapping[str, Any], run_hashes: Iterable[str]) -> str:
    """Hash of an experiment's definition (its name aside) and the config hashes of its runs.

    The run hashes make it change when code defaults change what the same definition resolves to."""
    body = {k: v for k, v in resolved.items() if k != "name"}
    return config_hash({"experiment": body, "runs": sorted(run_hashes)})


EXPERIMENT_KEYS = {
    "description", "tasks", "methods", "seeds", "steps", "episodes", "preset", "config", "task",
    "test_episodes", "perturb_amplitude", "perturb_squash", "variants",
}
TASK_KEYS = {"steps", "episodes", "perturb_p", "perturb_amplitude", "perturb_squash", "config", "test_conditions"}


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


def _condition_names(value: Any, label: str) -> tuple[str, ...]:
    """A list of distinct condition names (which names a task allows is checked against the task itself)."""
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{label} = {value!r}: expected a list of test condition names, e.g. [\"vanilla\", \"weight\"]")
    if len(set(value)) != len(value):
        raise ConfigError(f"{label} = {value!r}: a condition is listed twice")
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
    check_seeds(seeds, f"{where}seeds")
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
            perturb_squash=check_choice(t_table["perturb_squash"], SQUASHES, f"{t_where}perturb_squash")
            if "perturb_squash" in t_table
            else None,
            test_conditions=_condition_names(t_table.get("test_conditions", []), f"{t_where}test_conditions"),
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
        perturb_squash=check_choice(table["perturb_squash"], SQUASHES, f"{where}perturb_squash")
        if "perturb_squash" in table
        else None,
    )
    try:
        experiment.runs()  # validates every resolved TrainConfig now, not mid-sweep
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(source) else f"{where}{msg}") from None
    return experiment


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found (pass --config PATH, or run from a folder with experiments.toml)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None


LOCAL_EXPERIMENTS = Path("experiments.toml")
"""The experiments file a command reads by default: the one in the working folder."""


def experiments_file(path: str | Path | None = None) -> Path:
    """The experiments file to read: ``path``; by default ./experiments.toml, or the copy bundled with slackrl when
    the working folder has none."""
    chosen = Path(path) if path is not None else LOCAL_EXPERIMENTS
    if chosen == LOCAL_EXPERIMENTS and not chosen.exists():
        return Path(str(resources.files("slackrl") / "experiments.toml"))
    return chosen


def load_experiments(path: str | Path) -> dict[str, Experiment]:
    """Parse every experiment of an experiments.toml file."""
    path = Path(path)
    data = _read_toml(path)
    unknown = [k for k in data if k != "experiments"]
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key '{unknown[0]}'{did_you_mean(unknown[0], ['experiments'])}")
    tables = data.get("experiments", {})
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"{path}: no [experiments.NAME] tables found")
    return {name: parse_experiment(name, table, str(path)) for name, table in tables.items()}


def find_experiment(path: str | Path, name: str) -> Experiment | None:
    """The experiment ``name`` as the file defines it now, or None when the file has no such table.

    Only that table is checked (another experiment's error does not hide this one)."""
    data = _read_toml(Path(path))
    tables = data.get("experiments", {})
    if not isinstance(tables, dict) or name not in tables:
        return None
    return parse_experiment(name, tables[name], str(path))


def get_experiment(path: str | Path, name: str) -> Experiment:
    """One experiment by name, with a suggestion when the name is unknown."""
    experiments = load_experiments(path)
    if name not in experiments:
        raise ConfigError(
            f"{path}: unknown experiment '{name}'{did_you_mean(name, experiments)}; known: {', '.join(experiments)}"
        )
    return experiments[name]



def _budget(steps: int | None, episodes: int | None) -> Budget | None:
    if steps is not None and episodes is not None:
        raise ConfigError("give either --steps or --episodes, not both")
    if steps is not None:
        return Budget("steps", steps)
    if episodes is not None:
        return Budget("episodes", episodes)
    return None


def select_experiment(
    config_file: Path,
    name: str | None,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    steps: int | None,
    episodes: int | None,
    sets: Sequence[str],
    preset: str | None,
) -> Experiment:
    """The experiment to train: ad hoc when ``tasks`` are given, else ``name`` (default 'demo') from the file.

    ``--set``, ``--preset`` and a budget option apply on top of a named experiment too (a changed config
    gets new runs; the old ones stay).
    """
    overrides = dict(parse_set_option(s) for s in sets)
    budget = _budget(steps, episodes)
    if preset is not None:
        build_config(preset)  # validates the name with a suggestion
    if tasks:
        if budget is None:
            raise ConfigError("ad-hoc training needs a budget: --steps N or --episodes N")
        check_seeds(seeds, "--seed")
        experiment = Experiment(
            name=name or "adhoc",
            tasks=tuple(dict.fromkeys(resolve_task_name(t) for t in tasks)),
            methods=tuple(dict.fromkeys(check_method(m, "--method: ") for m in methods)) or METHODS,
            seeds=tuple(dict.fromkeys(seeds)) or (0,),
            budget=budget,
            preset=preset or "sb3",
            overrides=overrides,
            description="ad hoc, from the command line",
        )
        experiment.runs()  # validate the resolved config now
        return experiment
    if methods or seeds:
        raise ConfigError("--method and --seed need --task (ad-hoc training); to change a named experiment edit its file")
    experiment = get_experiment(config_file, name or "demo")
    changes: dict = {}
    if overrides:
        changes["overrides"] = {**experiment.overrides, **overrides}
    if preset is not None:
        changes["preset"] = preset
    if budget is not None:
        changes["budget"] = budget
        changes["per_task"] = {t: dataclasses.replace(s, budget=None) for t, s in experiment.per_task.items()}
    if changes:
        experiment = dataclasses.replace(experiment, **changes)
        experiment.runs()
    return experiment
