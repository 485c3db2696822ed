"""Scripted impedance schedules for ``VariableImpedance-v0``: what the task allows without learning.

A schedule names the gains it wants from the observation alone; :func:`action_towards` turns that into the
task's action (the change per step, at most ±5 % of the maximum, so a new target takes up to 20 steps to reach; or,
with ``action_mode = "target"``, the target itself, which the impedance follows with a 20-step time constant).
:class:`Constant` holds one k_p and one k_d on every axis (Fixed is ``Constant(50, 5)``); :class:`ErrorScaled`
is the simplest state-dependent schedule: soft while the arm tracks, stiffer and more damped as the tracking error
grows towards the threshold. ``python -m slackrl.tasks.schedules`` regenerates the table in docs/impedance.md.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Iterable, Protocol, Sequence

import numpy as np

from slackrl.tasks.impedance import ACTION_MODES, KD_MAX, KP_MAX, OBS_LAYOUT, STEP_FRACTION, VariableImpedanceEnv

SEEDS = tuple(range(100, 106))
"""The env seeds of the trajectories the table is measured on."""
KP_GRID = (25.0, 50.0, 70.0, 85.0, 100.0)
KD_GRID = (1.0, 2.0, 3.0, 5.0, 10.0)
"""The constant schedules tabulated (k_p or k_d at 0 loses the target: docs/impedance.md)."""


class Schedule(Protocol):
    @property
    def name(self) -> str:
        """What the schedule does, in words (a table's row label)."""

    def gains(self, obs: np.ndarray) -> tuple[float, float]:
        """The k_p (N/m) and k_d (N s/m) wanted on every axis, given the observation."""


def tracking_error(obs: np.ndarray) -> float:
    """‖p_tar − p_obs‖ in units of the threshold, from the observation."""
    return float(np.linalg.norm(obs[OBS_LAYOUT["p_tar"]] - obs[OBS_LAYOUT["p_obs"]]))


@dataclass(frozen=True)
class Constant:
    """k_p and k_d held on every axis."""

    k_p: float
    k_d: float

    @property
    def name(self) -> str:
        return f"constant k_p = {self.k_p:g}, k_d = {self.k_d:g}"

    def gains(self, obs: np.ndarray) -> tuple[float, float]:
        return self.k_p, self.k_d


@dataclass(frozen=True)
class ErrorScaled:
    """``soft`` while the tracking error is below ``start`` of the threshold, ``stiff`` from ``full`` of it on,
    linear in between."""

    soft: Constant
    stiff: Constant
    start: float = 0.3
    full: float = 0.7

    @property
    def name(self) -> str:
        return (f"error-scaled: ({self.soft.k_p:g}, {self.soft.k_d:g}) below {self.start:g} of the threshold,"
                f" ({self.stiff.k_p:g}, {self.stiff.k_d:g}) from {self.full:g}")

    def gains(self, obs: np.ndarray) -> tuple[float, float]:
        w = float(np.clip((tracking_error(obs) - self.start) / (self.full - self.start), 0.0, 1.0))
        return (self.soft.k_p + w * (self.stiff.k_p - self.soft.k_p),
                self.soft.k_d + w * (self.stiff.k_d - self.soft.k_d))


FIXED = Constant(50.0, 5.0)
"""The initial impedance held: Table I's Fixed."""
BEST_CONSTANT = Constant(85.0, 2.0)
"""The constant of the grid with the highest mean return (docs/impedance.md's table): k_d clearly interior, k_p
ahead of 100 on average but not trajectory by trajectory."""
ERROR_SCALED = ErrorScaled(Constant(85.0, 1.5), Constant(100.0, 4.0), start=0.5, full=0.9)
"""The state-dependent schedule of docs/impedance.md: about the best constant's gains while the error is under half
the threshold, stiffer and more damped as it nears it."""


def action_towards(obs: np.ndarray, k_p: float, k_d: float, action_mode: str = "rate") -> np.ndarray:
    """The action that moves the observed impedance towards (k_p, k_d) on every axis: under the ``rate`` interface
    as far as one step may, under ``target`` the action that names them."""
    maxima = np.array([KP_MAX] * 3 + [KD_MAX] * 3)
    wanted = np.array([k_p] * 3 + [k_d] * 3)
    if action_mode == "target":
        return np.clip(2.0 * wanted / maxima - 1.0, -1.0, 1.0)
    now = np.concatenate([obs[OBS_LAYOUT["k_p"]] * KP_MAX, obs[OBS_LAYOUT["k_d"]] * KD_MAX]).astype(np.float64)
    return np.clip((wanted - now) / (STEP_FRACTION * maxima), -1.0, 1.0)


def rollout(schedule: Schedule, env: VariableImpedanceEnv, seed: int) -> dict[str, float]:
    """One episode under ``schedule``: its return and the task's episode metrics."""
    obs, _ = env.reset(seed=seed)
    total, done, info = 0.0, False, {}
    while not done:
        obs, r, terminated, truncated, info = env.step(action_towards(obs, *schedule.gains(obs), env.action_mode))
        total += r
        done = terminated or truncated
    return {"return": total, **info["metrics"]}


def evaluate(schedules: Iterable[Schedule], seeds: Sequence[int] = SEEDS, **env_kwargs) -> list[dict]:
    """Per schedule: name, each episode's return (``returns``, in the order of ``seeds``), their mean and SD, and
    the mean of each episode metric."""
    env = VariableImpedanceEnv(**env_kwargs)
    rows = []
    for schedule in schedules:
        episodes = [rollout(schedule, env, seed) for seed in seeds]
        returns = np.array([e["return"] for e in episodes])
        row = {"schedule": schedule, "name": schedule.name, "returns": returns, "return": float(returns.mean()),
               "return_sd": float(returns.std(ddof=1)) if len(returns) > 1 else float("nan")}
        row.update({k: float(np.mean([e[k] for e in episodes])) for k in episodes[0] if k != "return"})
        rows.append(row)
    env.close()
    return rows


def constant_grid(k_p: Sequence[float] = KP_GRID, k_d: Sequence[float] = KD_GRID) -> list[Constant]:
    return [Constant(p, d) for p in k_p for d in k_d]


def best(rows: list[dict]) -> dict:
    """The row of the highest mean return."""
    return max(rows, key=lambda row: row["return"])


def markdown(rows: list[dict]) -> str:
    lines = ["| Schedule | Return [-] | Tracking error [m] | Threshold exceedance [%] | Exerted effort [Nm] |",
             "|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['name']} | {row['return']:.1f} ({row['return_sd']:.1f}) | {row['tracking_error']:.3f}"
                     f" | {row['exceedance']:.2f} | {row['effort']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Scripted impedance schedules on VariableImpedance-v0's Vanilla"
                                     " test: every constant of a grid, then the error-scaled schedule.")
    parser.add_argument("--seeds", type=int, default=len(SEEDS), help="trajectories (seeds 100, 101, ...)")
    parser.add_argument("--action-mode", choices=sorted(ACTION_MODES), default="rate",
                        help="the task's action interface: rate (VariableImpedance-v0, the paper's) or target"
                             " (VariableImpedanceTarget-v0)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        print(f"--seeds {args.seeds}: expected a positive number of trajectories", file=sys.stderr)
        return 2
    seeds = tuple(range(SEEDS[0], SEEDS[0] + args.seeds))
    rows = evaluate([*constant_grid(), ERROR_SCALED], seeds, action_mode=args.action_mode)
    print(markdown(sorted(rows, key=lambda row: -row["return"])))
    print(f"best constant: {best(rows[:-1])['name']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
