#!/usr/bin/env python3
"""The learning check of the variable-impedance task: Table I of the paper, reproduced in simulation.

Trains, tests and reports an impedance experiment of experiments.toml through the CLI (`slackrl train`,
`slackrl eval`, `slackrl report`: the commands a user types), then checks that both methods reach the mean return
of the best scripted constant impedance (:data:`slackrl.tasks.schedules.BEST_CONSTANT`, run on the same Vanilla
trajectories) in the Vanilla test, prints the Table I it got beside the paper's with its diagnoses (where the
return is lost, what a short deviation of the damping is worth, what the critics say, the Weight test), and appends
them, with the verdict, to docs/impedance.md (unless --no-markdown) and, for the paper's task trained as the experiment
defines it (no --preset, no --set of what it learns: :func:`is_the_study`), into REPRODUCTION.md's robot-study section.
Reruns train nothing that is already finished; the runs keep the checkpoints of their final state
(`--keep-checkpoints`), so a rerun at more --episodes continues them rather than training again from the start.

    python benchmarks/impedance.py                          # impedance-small, as `make bench-impedance`
    python benchmarks/impedance.py --episodes 2 --test-episodes 2 --no-markdown   # a smoke run of the pipeline
    python benchmarks/impedance.py --set squash=squareplus --set l2c2=true --db results/variant.db   # a variant
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import os
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PAPER_TABLE_1 = """| Test | Method | Return [-] | Tracking error [m] | Threshold exceedance [%] | Exerted effort [Nm] | Action norm [-] | Log-likelihood of policy [-] |
|---|---|---|---|---|---|---|---|
| Vanilla | Fixed | -0.93 (50.23) | 0.036 (0.002) | 5.09 (4.86) | 3.47 (0.17) | N/A | N/A |
| Vanilla | SAC | 23.34 (45.37) | 0.032 (0.003) | 2.61 (3.72) | 3.62 (0.41) | 1.76 (0.22) | 6.16 (3.58) |
| Vanilla | Proposal | 41.05 (18.64) | 0.031 (0.002) | 1.24 (1.58) | 3.46 (0.17) | 1.54 (0.29) | 2.24 (3.70) |
| Weight | SAC | 37.70 (19.39) | 0.022 (0.003) | 0.27 (0.73) | 4.19 (0.64) | 1.72 (0.20) | 5.83 (3.07) |
| Weight | Proposal | 41.03 (16.75) | 0.021 (0.003) | 0.13 (0.50) | 4.08 (0.54) | 1.49 (0.34) | 2.13 (4.04) |
| Interaction | SAC | -29.85 (31.34) | 0.032 (0.002) | 6.34 (6.29) | 9.61 (0.60) | 1.80 (0.17) | 7.12 (2.34) |
| Interaction | Proposal | -14.64 (19.11) | 0.031 (0.002) | 3.29 (3.83) | 9.86 (0.74) | 1.61 (0.25) | 3.35 (3.27) |
"""
"""Table I of the paper (the real HEBI arm; 5 seeds × 10 trajectories, Interaction 5 × 4 patterns)."""


def run_cli(*args: str) -> None:
    """One slackrl command in a subprocess, its output passed through; a failure stops the script."""
    print("$ slackrl " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "slackrl.cli", *args], check=True, cwd=REPO)


def just_trained_config(configs) -> str:
    """The hash of the experiment's config that `slackrl train` ran last: the one just trained, which differs from
    experiments.toml's when --episodes changed the budget."""
    return str(configs.loc[configs["latest"], "config_hash"].iloc[0])


def best_constant_returns(tests):
    """The return of the best scripted constant impedance on each trajectory of the Vanilla tests (the same env
    seeds, so the comparison is paired), indexed by the tests' (seed, episode)."""
    import pandas as pd

    from slackrl.evaluation.episodes import episode_seed
    from slackrl.tasks.schedules import BEST_CONSTANT, evaluate

    vanilla = tests[(tests["kind"] == "vanilla") & (tests["method"] == "fixed")]
    keys = list(zip(vanilla["seed"].astype(int), vanilla["episode"].astype(int)))
    mode = task_action_mode(str(vanilla["task"].iloc[0]))
    returns = evaluate([BEST_CONSTANT], [episode_seed(s, e, "vanilla") for s, e in keys], action_mode=mode)[0]
    return pd.Series(returns["returns"], index=pd.MultiIndex.from_tuples(keys, names=["seed", "episode"]))


def share_of_gap(value: float, fixed: float, bar: float) -> float:
    """How much of the gap from ``fixed`` to ``bar`` ``value`` closes (1: at the bar)."""
    return (value - fixed) / (bar - fixed)


def gap_closed_per_seed(tests, best) -> str:
    """Per method and training seed, the share of the gap from Fixed to the best constant (``best``, from
    :func:`best_constant_returns`) its Vanilla tests close, each seed against both on its own trajectories."""
    vanilla = tests[tests["kind"] == "vanilla"].groupby(["method", "seed"])["episode_return"].mean()
    bar = best.groupby(level="seed").mean()
    parts = []
    for method in ("sac", "slack"):
        shares = [share_of_gap(vanilla[method, seed], vanilla["fixed", seed], bar[seed])
                  for seed in bar.index if (method, seed) in vanilla and ("fixed", seed) in vanilla]
        parts.append(f"{method_label(method)} {', '.join(f'{share:.0%}' for share in shares) or 'no Vanilla tests'}")
    return "per seed, each against Fixed and the best constant on its own trajectories: " + "; ".join(parts)


def task_kwargs(task: str) -> dict:
    """The constructor arguments a variable-impedance task is registered with, by gymnasium id or alias."""
    import gymnasium as gym

    import slackrl.tasks  # noqa: F401  (registers them)
    from slackrl.config import resolve_task_name

    return dict(gym.spec(resolve_task_name(task)).kwargs)


def task_action_mode(task: str) -> str:
    """The action interface (``rate`` or ``target``) of a variable-impedance task, by gymnasium id or alias."""
    return str(task_kwargs(task).get("action_mode", "rate"))


def holds_a_gain(task: str) -> bool:
    """Whether a variable-impedance task holds k_p or k_d (its action, 3-D, moves only the other)."""
    kwargs = task_kwargs(task)
    return kwargs.get("hold_k_p") is not None or kwargs.get("hold_k_d") is not None


KEEPING_FIELDS = frozenset({"checkpoint_every"})
"""Config fields that change what a run keeps, not what it learns."""


def is_the_study(tasks, args: argparse.Namespace) -> bool:
    """Whether an entry speaks for the robot study in REPRODUCTION.md: the experiment trains only the paper's task,
    with the learner its experiments.toml entry gives (no --preset, no --set but of :data:`KEEPING_FIELDS`; a budget
    of its own is stated in the entry). A variant's entry goes to docs/impedance.md only."""
    from slackrl.config import resolve_task_name
    from slackrl.tasks import VARIABLE_IMPEDANCE  # Table I's task; the other variants diagnose it

    learner_changes = [override for override in args.set if override.split("=")[0].strip() not in KEEPING_FIELDS]
    return all(resolve_task_name(task) == VARIABLE_IMPEDANCE for task in tasks) and not args.preset and not learner_changes


HELD_GAIN_NOTE = ("The diagnoses of the gains, the deviations, the damping field, the critics and the Weight test"
                  " replace or move both gains of a 6-D action; this task holds one of them, so they were not run.")


def method_label(method: str) -> str:
    """A trained method's name in the diagnoses' tables, as Table I writes it."""
    return "SAC" if method == "sac" else "Proposal"


def vanilla_check(table, best_constant: float) -> tuple[bool, str]:
    """Whether SAC and the proposal both reach the best constant impedance's mean return in the Vanilla test, and
    the numbers, with the share of the distance from Fixed to the best constant each method covers."""
    vanilla = table[table["test"] == "vanilla"].set_index("method")["episode_return_mean"]
    missing = [m for m in ("fixed", "sac", "slack") if m not in vanilla]
    if missing:
        return False, f"no Vanilla tests of {', '.join(missing)}"
    ok = bool(vanilla["sac"] >= best_constant and vanilla["slack"] >= best_constant)
    returns = ", ".join(f"{method_label(m)} {vanilla[m]:.2f}" for m in ("sac", "slack"))
    closed = ", ".join(f"{method_label(m)} {share_of_gap(vanilla[m], vanilla['fixed'], best_constant):.0%}"
                       for m in ("sac", "slack"))
    return ok, (f"Vanilla return: best constant impedance {best_constant:.2f}, Fixed {vanilla['fixed']:.2f},"
                f" {returns}; of the gap from Fixed to the best constant they close {closed}")


def curves(episodes, every: int = 5) -> str:
    """Training curves as a Markdown table: per method, the mean over seeds of the return, ln π and α of every
    ``every``-th episode and the last."""
    last = int(episodes["episode"].max())
    shown = sorted({*range(0, last + 1, every), last})
    rows = episodes[episodes["episode"].isin(shown)].groupby(["method", "episode"])[["episode_return", "log_pi",
                                                                                      "alpha"]].mean()
    lines = ["| Method | Episode | Return (sampled actions) | ln π | α |", "|---|---|---|---|---|"]
    for (method, episode), r in rows.iterrows():
        lines.append(f"| {method_label(method)} | {episode} | {r.episode_return:.1f} | {r.log_pi:.2f} | {r.alpha:.3g} |")
    return "\n".join(lines) + "\n"


class EffortsWithoutPayload:
    """A policy under test in the Weight test that observes the actuators' efforts less the payload's gravity torque
    J(q)ᵀ (−m g) at the measured angles, i.e. roughly the efforts Vanilla shows it, everything else as measured.
    Its log-likelihoods come from the wrapped policy."""

    def __init__(self, act, payload_mass: float) -> None:
        from slackrl.tasks.arm import ArmKinematics, load_model

        self.act, self.kinematics = act, ArmKinematics(load_model())
        self.load = -self.kinematics.model.opt.gravity * payload_mass  # N, what holding the payload takes

    def __call__(self, obs):
        import numpy as np

        from slackrl.tasks.impedance import OBS_LAYOUT

        seen = np.array(obs, dtype=np.float64)
        _, jac = self.kinematics.position_and_jacobian(seen[OBS_LAYOUT["angle"]])
        seen[OBS_LAYOUT["effort"]] -= jac.T @ self.load
        return self.act(seen.astype(np.float32))

    def __getattr__(self, name: str):
        return getattr(self.act, name)


class GainsHeld:
    """A policy under test whose k_p (or k_d) actions are replaced by those that move that gain towards a fixed
    value, the best constant's, on every axis; the other gain stays the policy's own. Run in Vanilla beside the
    policy itself, it splits the return the policy lacks into what its stiffness and what its damping schedule
    cost. With ``steps`` (a range of an episode's step indices) only those steps are replaced: a deviation of that
    many steps, after which the policy's own actions take over again. Its log-likelihoods are the wrapped policy's,
    of its own action (not reported by the diagnosis)."""

    def __init__(self, act, k_p: float | None = None, k_d: float | None = None, steps: range | None = None,
                 action_mode: str = "rate") -> None:
        self.act, self.k_p, self.k_d, self.steps, self.step = act, k_p, k_d, steps, 0
        self.action_mode = action_mode

    def start_episode(self, seed: int) -> None:
        """Count the episode's steps from 0 again (and tell the wrapped policy, if it listens)."""
        self.step = 0
        inner = getattr(self.act, "start_episode", None)
        if inner is not None:
            inner(seed)

    def __call__(self, obs):
        import numpy as np

        from slackrl.tasks.schedules import action_towards

        action = np.array(self.act(obs), dtype=np.float64)
        held = self.steps is None or self.step in self.steps
        self.step += 1
        if not held:
            return action
        towards = action_towards(obs, self.k_p or 0.0, self.k_d or 0.0, self.action_mode)
        if self.k_p is not None:
            action[:3] = towards[:3]
        if self.k_d is not None:
            action[3:] = towards[3:]
        return action

    def __getattr__(self, name: str):
        return getattr(self.act, name)


def damping(result) -> tuple[float, float]:
    """A traced test episode's mean k_d over the three axes and steps, and the % of axis-steps it spent less than
    one step from a bound (below 5 % or above 95 % of its maximum)."""
    import numpy as np

    from slackrl.tasks.impedance import KD_MAX, STEP_FRACTION

    k_d = np.array([result.trace[f"k_d_{axis}"] for axis in "xyz"])
    near = STEP_FRACTION * KD_MAX
    return float(k_d.mean()), float(100 * ((k_d < near) | (k_d > KD_MAX - near)).mean())


def trained_runs(runs):
    """The finished runs of the two trained methods (no Fixed baseline, no failed run)."""
    return runs[(runs["status"] == "finished") & runs["method"].isin(("sac", "slack"))]


def variants_table(runs, episodes: int, variants) -> str:
    """Per method, the mean (SD) over seeds × episodes of return, exceedance and effort of each variant of the
    trained policies, with their damping (:func:`damping`); ``variants(act, action_mode)`` maps a variant's name to its (act, test
    kind, env kwargs), and every variant of a run meets the same trajectories."""
    import numpy as np

    from slackrl.evaluation.episodes import evaluate_act, policy_act
    from slackrl.train.policy import load_policy

    rows: dict[str, dict[str, list[tuple[float, ...]]]] = {}
    for run in trained_runs(runs).itertuples():
        policy = load_policy(run.policy_path)
        for name, (act, kind, kwargs) in variants(policy_act(policy), task_action_mode(policy.task)).items():
            results = evaluate_act(act, policy.task, int(run.seed), episodes, kind, env_kwargs=kwargs, traced=episodes)
            rows.setdefault(run.method, {}).setdefault(name, []).extend(
                (r.episode_return, r.metrics["exceedance"], r.metrics["effort"], *damping(r)) for r in results)
    lines = ["| Method | Test | Return [-] | Threshold exceedance [%] | Exerted effort [Nm] | k_d [N s/m] |"
             " k_d less than a step from a bound [%] |", "|---|---|---|---|---|---|---|"]
    for method, cases in rows.items():
        for name, values in cases.items():
            cells = " | ".join(f"{col.mean():.2f} ({col.std(ddof=1):.2f})" for col in np.asarray(values).T)
            lines.append(f"| {method_label(method)} | {name} | {cells} |")
    return "\n".join(lines) + "\n"


def weight_diagnosis(runs, episodes: int) -> str:
    """Why trained policies fail the Weight test: Vanilla, Weight, Weight with the payload's torque taken out of the
    efforts the policy observes, and Weight with one of the two gains held at the best constant's. If the third is
    close to Vanilla, the policy fails on inputs it never saw, not on the payload's physics; the last two say which
    of its schedules, stiffness or damping, the payload exposes."""
    from slackrl.tasks.schedules import BEST_CONSTANT as best

    payload = {"payload_mass": 0.5}
    return variants_table(runs, episodes, lambda plain, mode: {
        "Vanilla": (plain, "vanilla", {}), "Weight": (plain, "weight", payload),
        "Weight, efforts without the payload's torque": (EffortsWithoutPayload(plain, 0.5), "weight", payload),
        f"Weight, its k_p with k_d held at {best.k_d:g}": (GainsHeld(plain, k_d=best.k_d, action_mode=mode), "weight",
                                                          payload),
        f"Weight, its k_d with k_p held at {best.k_p:g}": (GainsHeld(plain, k_p=best.k_p, action_mode=mode), "weight",
                                                          payload)})


def gains_diagnosis(runs, episodes: int) -> str:
    """Where the trained policies lose Vanilla return against the best constant: the policy itself, then with its
    damping held at the best constant's k_d, then with its stiffness held at the best constant's k_p."""
    from slackrl.tasks.schedules import BEST_CONSTANT as best

    return variants_table(runs, episodes, lambda plain, mode: {
        "Vanilla, the policy's own gains": (plain, "vanilla", {}),
        f"Vanilla, its k_p with k_d held at {best.k_d:g}": (GainsHeld(plain, k_d=best.k_d, action_mode=mode),
                                                           "vanilla", {}),
        f"Vanilla, its k_d with k_p held at {best.k_p:g}": (GainsHeld(plain, k_p=best.k_p, action_mode=mode),
                                                           "vanilla", {})})


def damping_field(act, task: str, seed: int, episodes: int):
    """Over a policy's Vanilla test trajectories: the k_d [N s/m] each axis-step saw and the k_d action chosen there
    (two flat arrays, one entry per step and axis). k_d is rounded to 10⁻⁴ N s/m: the observation holds it as a float32
    fraction of its maximum, whose rounding would otherwise move values on a band's edge (9.5 as 0.95) across it.
    Under the ``target`` interface the action is given as the change it asks for, in units of the largest step (the
    rate interface's action: the target's distance from k_d over k_d's maximum)."""
    import numpy as np

    from slackrl.evaluation.episodes import evaluate_act
    from slackrl.tasks.impedance import KD_MAX, OBS_LAYOUT, target_gains

    recorded = Recorded(act)
    evaluate_act(recorded, task, seed, episodes, "vanilla")
    seen = np.stack([obs for obs, _ in recorded.seen])
    k_d = seen[:, OBS_LAYOUT["k_d"]].astype(np.float64) * KD_MAX
    actions = np.stack([action for _, action in recorded.seen]).astype(np.float64)
    chosen = actions[:, 3:]
    if task_action_mode(task) == "target":
        chosen = (target_gains(actions)[1] - k_d) / KD_MAX
    return np.round(k_d.ravel(), 4), chosen.ravel()


def damping_field_table(fields) -> str:
    """The damping-field table from each method's (k_d seen, k_d action) arrays, pooled over its runs: per band of
    k_d (within one step of either bound, and three bands in between) the share of axis-steps there and their mean
    k_d action; the least-squares slope of the action against k_d (negative: the policy pulls k_d back towards an
    interior value; zero or positive: nothing does); and the share of the axis-steps within a step of a bound whose
    action points further into it, where the clip takes most or all of its effect away."""
    import numpy as np

    from slackrl.tasks.impedance import KD_MAX, STEP_FRACTION

    near = STEP_FRACTION * KD_MAX
    edges = (near, 3.0, 7.0, KD_MAX - near)
    names = [f"k_d < {near:g}", f"{near:g}–3", "3–7", f"7–{KD_MAX - near:g}", f"> {KD_MAX - near:g}"]
    lines = ["| Method | " + " | ".join(f"{name}: steps [%], mean action" for name in names)
             + " | slope of the action against k_d [1/(N s/m)] | steps near a bound pushing into it [%] |",
             "|---|" + "---|" * (len(names) + 2)]
    for method, (k_d, action) in fields.items():
        band = np.digitize(k_d, edges[:-1])  # [0, near), [near, 3), [3, 7), [7, KD_MAX − near] …
        band[k_d > KD_MAX - near] = len(edges)  # … and (KD_MAX − near, KD_MAX], less than a step from the bound
        cells = [f"{100 * (band == b).mean():.1f}, {action[band == b].mean():+.2f}" if (band == b).any() else "0.0, –"
                 for b in range(len(names))]
        lower, upper = k_d < near, k_d > KD_MAX - near
        pushing = (lower & (action < 0)) | (upper & (action > 0))
        at_bound = lower | upper
        share = f"{100 * pushing[at_bound].mean():.0f}" if at_bound.any() else "–"
        lines.append(f"| {method_label(method)} | " + " | ".join(cells)
                     + f" | {np.polyfit(k_d, action, 1)[0]:+.3f} | {share} |")
    return "\n".join(lines) + "\n"


def damping_field_diagnosis(runs, episodes: int) -> str:
    """:func:`damping_field_table` of the trained policies on their Vanilla test trajectories."""
    import numpy as np

    from slackrl.evaluation.episodes import policy_act
    from slackrl.train.policy import load_policy

    fields: dict[str, list] = {}
    for run in trained_runs(runs).itertuples():
        policy = load_policy(run.policy_path)
        fields.setdefault(run.method, []).append(damping_field(policy_act(policy), policy.task, int(run.seed), episodes))
    return damping_field_table({method: tuple(np.concatenate(part) for part in zip(*pairs))
                                for method, pairs in fields.items()})


DEVIATION_STARTS = (250, 500, 750)
"""Steps of a Vanilla test episode at which the deviation diagnosis moves k_d off the policy's own schedule."""
DEVIATION_LENGTHS = (1, 16, 100)
"""Its deviations' lengths in steps: one action; as many as k_d takes from a bound at 10 to 2 (8 / 0.5); two
seconds."""


def one_step(act, env, obs, low, high) -> tuple:
    """``act``'s step in ``env`` from ``obs``: the next observation, the reward and whether the episode ended."""
    from slackrl.train.envs import env_action

    obs, reward, terminated, truncated, _ = env.step(env_action(act(obs), low, high, False))
    return obs, float(reward), bool(terminated or truncated)


def rest_of_episode(act, env, obs, low, high) -> float:
    """The return that ``act`` collects in ``env`` from ``obs`` to the episode's end."""
    total, done = 0.0, False
    while not done:
        obs, reward, done = one_step(act, env, obs, low, high)
        total += reward
    return total


def deviation_changes(act, task: str, run_seed: int, episodes: int, k_d: float, starts, lengths,
                      action_mode: str = "rate") -> dict[int, list[float]]:
    """Per deviation length, the change of the return of each of the run's first ``episodes`` Vanilla test
    trajectories and each start (trajectory by trajectory, its starts in turn) when ``act``'s k_d actions are
    replaced by the step towards ``k_d`` for that many steps from that start (:class:`GainsHeld` with ``steps``).
    The environment is copied at each start, and every deviation from it goes on from a copy of its own: the steps
    before a start run once per trajectory rather than once per deviation (the environment, its noise stream
    included, is deterministic given its state)."""
    import contextlib
    import copy

    import numpy as np
    import torch

    from slackrl.evaluation.episodes import episode_seed
    from slackrl.train.envs import make_env

    changes: dict[int, list[float]] = {length: [] for length in lengths}
    with contextlib.closing(make_env(task)) as env, torch.no_grad():
        low = np.asarray(env.action_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(env.action_space.high, dtype=np.float64).reshape(-1)
        for episode in range(episodes):
            obs, _ = env.reset(seed=episode_seed(run_seed, episode, "vanilla"))
            branches, own, step, done = [], 0.0, 0, False  # a branch: start, environment, observation, return so far
            while not done:
                if step in starts:
                    branches.append((step, copy.deepcopy(env), obs, own))
                obs, reward, done = one_step(act, env, obs, low, high)
                own, step = own + reward, step + 1
            for (start, saved, saved_obs, before), length in itertools.product(branches, lengths):
                deviated = GainsHeld(act, k_d=k_d, steps=range(start, start + length), action_mode=action_mode)
                deviated.step = start
                changes[length].append(before + rest_of_episode(deviated, copy.deepcopy(saved), saved_obs, low, high)
                                       - own)
    return changes


def deviation_diagnosis(runs, episodes: int, starts=DEVIATION_STARTS, lengths=DEVIATION_LENGTHS) -> str:
    """What a deviation of a few steps towards the best constant's damping is worth under the policy's own
    continuation, the comparison policy improvement makes: each trained policy on its Vanilla test trajectories,
    once as itself and once per start and length with its k_d actions replaced by the step towards the best
    constant's k_d for that many steps (:func:`deviation_changes`). A trajectory's noise and target do not depend on
    the gains, so the return's change on the same trajectory is the deviation's whole effect. Per method and length:
    the mean (SD) over seeds × trajectories × starts of that change, and the share of deviations that raised the
    return."""
    import numpy as np

    from slackrl.evaluation.episodes import policy_act
    from slackrl.tasks.schedules import BEST_CONSTANT as best
    from slackrl.train.policy import load_policy

    changes: dict[str, dict[int, list[float]]] = {}
    for run in trained_runs(runs).itertuples():
        policy = load_policy(run.policy_path)
        by_length = deviation_changes(policy_act(policy), policy.task, int(run.seed), episodes, best.k_d, starts,
                                      lengths, task_action_mode(policy.task))
        for length, values in by_length.items():
            changes.setdefault(run.method, {}).setdefault(length, []).extend(values)
    lines = [f"| Method | steps of k_d moved towards {best.k_d:g} | return change [-] | deviations that raised the"
             " return [%] |", "|---|---|---|---|"]
    for method, by_length in changes.items():
        for length, values in by_length.items():
            change = np.asarray(values)
            lines.append(f"| {method_label(method)} | {length} | {change.mean():.3f}"
                         f" ({change.std(ddof=1):.3f}) | {100 * (change > 0).mean():.0f} |")
    return "\n".join(lines) + "\n"


class Recorded:
    """A policy under test that keeps every observation it saw and the action it chose."""

    def __init__(self, act) -> None:
        self.act, self.seen = act, []

    def __call__(self, obs):
        import numpy as np

        action = self.act(obs)
        self.seen.append((np.array(obs, dtype=np.float32), np.array(action, dtype=np.float32)))
        return action

    def __getattr__(self, name: str):
        return getattr(self.act, name)


def share_towards(grad, gain, target: float, step: float) -> float:
    """% of the axis-steps more than one ``step`` from ``target`` where the gradient of Q with respect to that gain's
    action points towards ``target`` (a positive action raises the gain)."""
    import numpy as np

    away = np.abs(gain - target) > step
    return float(100 * (np.sign(grad[away]) == np.sign(target - gain[away])).mean()) if away.any() else float("nan")


def discounted_returns(seen, results, gamma: float, steps_left: int = 500, bonuses=None):
    """The discounted return that followed each recorded step (:class:`Recorded`, episodes of ``results`` one after
    another), NaN where fewer than ``steps_left`` steps of its episode remained (there the episode's end cuts the sum
    short). Each step's reward is eq. 14 of the next observation's efforts and positions; the last step's is what the
    episode's return leaves. ``bonuses`` (one per episode) is added to the reward of every step after the first, as the
    soft value's entropy bonus −α E[ln π] is."""
    import numpy as np

    from slackrl.tasks.impedance import ERROR_THRESHOLD, OBS_LAYOUT, reward

    out, start = [], 0
    for j, result in enumerate(results):
        obs = [o for o, _ in seen[start:start + result.length]]
        start += result.length
        rewards = [reward(o[OBS_LAYOUT["effort"]], o[OBS_LAYOUT["p_tar"]] * ERROR_THRESHOLD,
                          o[OBS_LAYOUT["p_obs"]] * ERROR_THRESHOLD) for o in obs[1:]]
        rewards.append(result.episode_return - sum(rewards))
        bonus = 0.0 if bonuses is None else float(bonuses[j])
        following = np.zeros(len(rewards))
        running = 0.0
        for t in reversed(range(len(rewards))):
            following[t] = rewards[t] + gamma * running
            running = following[t] + bonus
        following[len(rewards) - steps_left + 1:] = np.nan
        out.append(following)
    return np.concatenate(out) if out else np.zeros(0)


def critic_view(learner, seen, references, action_mode: str = "rate", reward_scale: float = 1.0) -> dict[str, float]:
    """Member 0's critic along recorded (observation, action) pairs, in the task's reward units (Q divided by the
    run's ``reward_scale``): min_i Q_i of the policy's actions, beside each of
    ``references`` ({name: the discounted return that followed each step, NaN where unknown}, :func:`discounted_returns`)
    over the steps where they are known; how much higher it rates the same actions with the k_d (or k_p) part replaced
    by the step towards the best constant's gain, and the share of axis-steps where ∂Q/∂a of that gain points towards
    it (:func:`share_towards`)."""
    import numpy as np
    import torch

    from slackrl.tasks.impedance import KD_MAX, KP_MAX, OBS_LAYOUT, STEP_FRACTION
    from slackrl.tasks.schedules import BEST_CONSTANT as best
    from slackrl.tasks.schedules import action_towards

    obs = np.array([o for o, _ in seen])
    own = np.array([a for _, a in seen])
    towards = np.array([action_towards(o, best.k_p, best.k_d, action_mode) for o in obs], dtype=np.float32)
    s = torch.as_tensor(obs)[None]
    a = torch.as_tensor(own)[None].requires_grad_()
    q = learner.critic(s, a).min(dim=1).values / reward_scale
    (grad_tensor,) = torch.autograd.grad(q.sum(), a)
    grad = grad_tensor[0].numpy()
    known = ~np.isnan(next(iter(references.values())))
    q_known = q.detach()[0].numpy()[known]
    view = {"Q of its action": float(q.detach().mean()),
            "Q where the return is known": float(q_known.mean()) if known.any() else float("nan"),
            **{name: float(values[known].mean()) if known.any() else float("nan") for name, values in references.items()}}
    for name, part, target, scale in (("k_d", slice(3, 6), best.k_d, KD_MAX), ("k_p", slice(0, 3), best.k_p, KP_MAX)):
        swapped = own.copy()
        swapped[:, part] = towards[:, part]
        with torch.no_grad():
            gain_q = (learner.critic(s, torch.as_tensor(swapped)[None]).min(dim=1).values / reward_scale - q)[0].numpy()
        gain = obs[:, OBS_LAYOUT[name]] * scale
        view[f"{name}: Q gain of the step towards {target:g}"] = float(gain_q.mean())
        view[f"{name}: % of steps it rates higher"] = float(100 * (gain_q > 0).mean())
        view[f"{name}: % of axis-steps ∂Q/∂a points towards {target:g}"] = share_towards(
            grad[:, part], gain, target, STEP_FRACTION * scale)
    return view


def critic_diagnosis(runs, episodes: int) -> str:
    """What the trained critics say of the gains, for runs that kept their final checkpoint (``--keep-checkpoints``):
    along each policy's own Vanilla test trajectories, :func:`critic_view` of its critics. The gains diagnosis says
    what holding k_d at the best constant's is worth in the rollouts; a critic that has learnt it rates the step
    towards that k_d higher than the policy's own action and its gradient points there, and one that agrees with its
    actor does not. Empty when no run kept a checkpoint that still reads."""
    import numpy as np
    import torch

    from slackrl.algo.learner import Learner
    from slackrl.errors import SlackrlError
    from slackrl.evaluation.episodes import evaluate_act, policy_act
    from slackrl.train.checkpoint import load_checkpoint, load_learner_member_state
    from slackrl.train.envs import task_info
    from slackrl.train.policy import load_policy

    views: dict[str, list[dict[str, float]]] = {}
    finished = trained_runs(runs)
    kept = finished[finished["checkpoint_path"].notna()]
    for run in kept.itertuples():
        try:
            saved = load_checkpoint(run.checkpoint_path)
        except SlackrlError as exc:  # deleted or damaged since: that run says nothing
            print(f"critic diagnosis: run {run.run_id} skipped: {exc}", file=sys.stderr)
            continue
        policy = load_policy(run.policy_path)
        info = task_info(policy.task)
        learner = Learner(policy.config, info.obs_dim, info.act_dim, [int(run.seed)], [run.method])
        load_learner_member_state(learner, 0, saved.learner)
        policy.actor.load_state_dict(learner.actor.state_dict())  # the checkpoint's actor, beside its critics
        recorded = Recorded(policy_act(policy))
        with torch.no_grad():
            tested = evaluate_act(recorded, policy.task, int(run.seed), episodes, "vanilla")
        gamma, scale = policy.config.gamma, policy.config.reward_scale
        alpha = float(learner.alpha()[0]) / scale  # α weighs ln π against the scaled rewards
        references = {
            "discounted return that followed": discounted_returns(recorded.seen, tested, gamma),
            "the same with the entropy bonus −α E[ln π]": discounted_returns(
                recorded.seen, tested, gamma, bonuses=[-alpha * r.sampled_log_pi for r in tested])}
        views.setdefault(run.method, []).append({"episode": saved.episodes,
                                                 **critic_view(learner, recorded.seen, references,
                                                               task_action_mode(policy.task), scale)})
    if not views:
        return ""
    columns = list(next(iter(views.values()))[0])
    lines = ["| Method | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for method, rows in views.items():
        means = [np.nanmean([row[c] for row in rows]) for c in columns]
        lines.append(f"| {method_label(method)} | " + " | ".join(f"{m:.3g}" for m in means) + " |")
    return "\n".join(lines) + "\n"


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def section(experiment: str, command: str, budget: str, ours: str, verdict: str, ok: bool, curve: str,
            gains: str, weight: str, critic: str = "", deviation: str = "", field: str = "",
            task: str = "VariableImpedance-v0", note: str = "") -> str:
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = "?"
    return "\n".join([
        f"## {stamp}: Table I in simulation (experiment `{experiment}`, {budget})",
        "",
        f"- Command: `{command}`, revision {rev}, {cpu_name()}, {os.cpu_count()} cores, load average"
        f" {os.getloadavg()[0]:.1f} at the end.",
        f"- Learning check (both methods reach the best scripted constant impedance's return in the Vanilla test):"
        f" **{'pass' if ok else 'FAIL'}**. {verdict}.",
        "",
        f"Ours ({task}; mean (SD) over seeds × test episodes; best per test in bold):",
        "",
        ours.rstrip(),
        "",
        "The paper's (the real arm):",
        "",
        PAPER_TABLE_1.rstrip(),
        "",
        "Training curves (mean over seeds; the paper's Table I has SAC's test ln π at 6.16, its constraint binding):",
        "",
        curve.rstrip(),
        "",
        *([note, ""] if note else []),
        *(["Where the Vanilla return is lost (the same trajectories; mean (SD) over seeds × test episodes): the trained"
           " policies with one of their two gains replaced by the best constant's, moved there as fast as the action"
           " allows:",
           "", gains.rstrip(), ""] if gains else []),
        *(["What a short deviation towards the best constant's damping is worth (the same trajectories; mean (SD) over"
           f" seeds × test episodes × the starts at steps {', '.join(map(str, DEVIATION_STARTS))}): the change of the"
           " episode's return when the policy's k_d actions are replaced by the step towards the best constant's k_d"
           " for that many steps and its own actions take over again, what policy improvement weighs against the"
           " policy's own continuation:",
           "", deviation.rstrip(), ""] if deviation else []),
        *(["How the policies' k_d actions depend on the k_d they see (their Vanilla test trajectories, every step and"
           " axis, pooled over seeds): the share of axis-steps in each band of k_d and their mean k_d action, the"
           " slope of the action against k_d, and the share of the axis-steps within a step of a bound whose action"
           " pushes further into it:",
           "", field.rstrip(), ""] if field else []),
        *(["What the critics say (runs that kept their final checkpoint; mean over seeds of each run's means over the"
           " steps of its Vanilla test trajectories, under the checkpoint's actor): min_i Q_i of the policy's action"
           " beside the discounted return that followed it (over the steps with 500 or more of their episode left;"
           " also with the soft value's entropy bonus, −α times the mean ln π of actions sampled at the visited"
           " states); how much higher Q rates the same action with its k_d (k_p) part replaced by the step towards"
           " the best constant's; and where ∂Q/∂a of that gain points, over the axis-steps more than one step from"
           " it:",
           "", critic.rstrip(), ""] if critic else []),
        *(["The Weight test, diagnosed (the same trajectories; mean (SD) over seeds × test episodes): the trained"
           " policies again, observing the efforts less the payload's gravity torque J(q)ᵀ(−m g), and with one gain"
           " held at the best constant's:",
           "", weight.rstrip(), ""] if weight else []),
    ]) + "\n"


def write_study_entry(entry: str) -> None:
    """Put an entry into REPRODUCTION.md's robot-study section (the block `make reproduce` keeps), replacing the last."""
    from slackrl.report.reproduction import write_kept_block

    study = ("## The robot study: Table I in simulation\n\nThe entry of [docs/impedance.md](docs/impedance.md) that "
             "`benchmarks/impedance.py` (`make bench-impedance`) last wrote into this page; docs/impedance.md has "
             "every entry, newest last, and the task's design notes:\n\n")
    write_kept_block(REPO / "REPRODUCTION.md", study + entry.replace("## ", "### ", 1))


def command_line() -> argparse.ArgumentParser:
    """This script's options."""
    sys.path.insert(0, str(REPO))
    from slackrl.config import PRESETS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="impedance-small")
    parser.add_argument("--db", default="results/impedance.db")
    parser.add_argument("--episodes", type=int, help="train this many episodes per run instead of the budget")
    parser.add_argument("--test-episodes", type=int, help="test episodes per condition instead of the experiment's")
    parser.add_argument("--group-size", type=int, help="members per batched group (slackrl train's --group-size)")
    parser.add_argument("--preset", choices=sorted(PRESETS),
                        help="train from this preset instead of the experiment's (slackrl train's --preset)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="train with this config field overridden (slackrl train's --set; repeatable)")
    parser.add_argument("--no-markdown", action="store_true",
                        help="print only; append nothing to docs/impedance.md or REPRODUCTION.md")
    return parser


def train_arguments(args: argparse.Namespace) -> list[str]:
    """`slackrl train`'s options beyond the experiment and the database: the budget, the group size, the preset, each
    --set."""
    extra = ["--episodes", str(args.episodes)] if args.episodes else []
    extra += ["--group-size", str(args.group_size)] if args.group_size else []
    extra += ["--preset", args.preset] if args.preset else []
    for override in args.set:
        extra += ["--set", override]
    return extra


def main(argv: list[str] | None = None) -> int:
    args = command_line().parse_args(argv)  # puts this checkout's slackrl first on sys.path
    from slackrl import results
    from slackrl.config import resolve_task_name
    from slackrl.experiments import get_experiment
    from slackrl.report import condition_table

    run_cli("train", "-e", args.experiment, "--db", args.db, "--quiet", "--keep-checkpoints", *train_arguments(args))
    run_cli("eval", "-e", args.experiment, "--db", args.db, *(["-n", str(args.test_episodes)] if args.test_episodes else []))
    trained = just_trained_config(results.configs(args.db, args.experiment))
    run_cli("report", "-e", args.experiment, "--db", args.db, "--config-hash", trained)

    tests = results.tests(args.db, args.experiment, config_hash=trained)
    table = condition_table.table(tests, condition_table.listed_conditions(results.runs(args.db, args.experiment, config_hash=trained)))
    if table.empty:
        print(f"no condition tests of experiment {args.experiment!r} in {args.db}", file=sys.stderr)
        return 1
    best = best_constant_returns(tests)
    ok, verdict = vanilla_check(table, float(best.mean()))
    verdict += f"; {gap_closed_per_seed(tests, best)}"
    ours = condition_table.markdown(table)
    curve = curves(results.episodes(args.db, args.experiment, config_hash=trained))
    experiment_runs = results.runs(args.db, args.experiment, config_hash=trained)
    experiment = get_experiment(REPO / "experiments.toml", args.experiment)
    test_episodes = args.test_episodes or experiment.test_episodes  # the Vanilla tests' trajectories
    note = HELD_GAIN_NOTE if any(holds_a_gain(task) for task in experiment.tasks) else ""
    gains = deviation = critic = field = weight = ""
    if not note:
        gains = gains_diagnosis(experiment_runs, test_episodes)
        deviation = deviation_diagnosis(experiment_runs, test_episodes)
        critic = critic_diagnosis(experiment_runs, test_episodes)
        field = damping_field_diagnosis(experiment_runs, test_episodes)
        weight = weight_diagnosis(experiment_runs, test_episodes)
    critics_block = f"Critics, diagnosed:\n{critic}\n" if critic else ""
    amount = args.episodes or experiment.budget.amount
    unit = "episodes" if args.episodes else experiment.budget.unit
    budget = f"{len(experiment.seeds)} seeds × {amount} {unit} per run, the {args.preset or experiment.preset} preset"
    budget += f" with {', '.join(args.set)}" if args.set else ""
    diagnoses = (note + "\n" if note else
                 f"Gains, diagnosed:\n{gains}\nDeviations, diagnosed:\n{deviation}\nThe damping field:\n{field}\n"
                 f"{critics_block}Weight, diagnosed:\n{weight}\n")
    print(f"\nOurs:\n{ours}\nThe paper's:\n{PAPER_TABLE_1}\nCurves:\n{curve}\n{diagnoses}"
          f"{'PASS' if ok else 'FAIL'}: {verdict}")
    if not args.no_markdown:
        command = " ".join(["python benchmarks/impedance.py", *(argv if argv is not None else sys.argv[1:])])
        tasks = ", ".join(resolve_task_name(task) for task in experiment.tasks)
        entry = section(args.experiment, command, budget, ours, verdict, ok, curve, gains, weight, critic, deviation,
                        field, tasks, note)
        with open(REPO / "docs" / "impedance.md", "a", encoding="utf-8") as handle:
            handle.write("\n" + entry)
        print("appended to docs/impedance.md")
        if is_the_study(experiment.tasks, args):
            write_study_entry(entry)
            print("and written into REPRODUCTION.md's robot-study section")
        else:
            print("not written into REPRODUCTION.md: its robot-study section holds the paper's task trained as its"
                  " experiment defines it")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
