"""``VariableImpedance-v0`` (alias ``ImpedanceM``): the slack paper's robot study (Sec. IV-D, Appendix A, eqs. 13–14,
Table I) as a MuJoCo task. RL tunes the task-space impedance of a 5-DoF arm that tracks an end-effector trajectory.

What the paper fixes:

- Target p_tar(t) = p_ini ± A sin(ω π t) (eq. 13), 20 ms control period, A_xy ∈ [0.05, 0.15]², A_z ∈ [0.01, 0.05],
  ω ∈ [0.1, 1]³, A, ω and ± drawn per episode and axis; p_ini the end-effector at the centre of the joint ranges;
  q_tar and q̇_tar from inverse kinematics; a joint PD servo with low gains; gravity compensation; an offset
  meant to cancel a shoulder gas spring; a task-space virtual spring and damper per axis on top.
- RL sets k_p ∈ [0, 100]³ and k_d ∈ [0, 10]³; the 6-D action is their change per step, at most ±5 % of the maximum
  (``action_mode = "rate"``, the default and ``VariableImpedance-v0``'s).
- Reward (eq. 14): r = exp(−Σ_i |τ_i|) − 1[‖p_tar − p_obs‖₂ > 0.05], τ the actuators' efforts.
- State (32-D): per actuator angle, velocity, effort and temperature; observed and target end-effector positions;
  the current impedance.

What this simulation chooses where the paper is silent:

- The arm (``impedance_arm.xml``): base yaw, shoulder, elbow and wrist pitch, wrist roll; links 0.33, 0.33 and
  0.13 m; masses of the size of HEBI X8/X5 modules; torque limits 8, 16, 8, 4, 1.3 N m. No contacts.
- Series-elastic actuators: the commanded torque reaches the joint through a 10 ms first-order lag (the closed
  torque loop of an SEA); the delivered (spring) torque is the effort. Motor temperature: first order,
  dT/dt = (c τ² − (T − 25 °C)) / 120 s, c = 40 K at half the torque limit; it starts 0–10 K above ambient and does
  not act back on the dynamics.
- Sensor noise (revision 2), the cost of high gains: the task-space impedance, computed at 50 Hz, reads the joint
  angles and velocities through noise, n_q ~ N(0, 0.002² rad²) and n_q̇ ~ N(0, 0.6² rad²/s²) per joint, drawn anew
  each control period from the episode's own noise stream (seeded at reset, the same under any schedule) and held
  for it (an SEA's output angle is its motor encoder less the measured spring
  deflection; its velocity that angle differentiated, far noisier). Through the spring and damper the noise becomes
  the chatter torque −Jᵀ (k_p ⊙ J n_q + k_d ⊙ J n_q̇) (:func:`chatter_torque`), which the 10 ms torque lag passes
  into the effort and the motor heat: it grows with both gains, mostly with k_d. Stiffness without damping, on the
  other hand, rings (k_p = 100 with k_d ≤ 1 loses the target), so k_p is bought with k_d. The velocity SD is set by
  one number of Table I: the Fixed impedance's effort, 2.7 N m without noise, becomes 3.4 N m (the paper's 3.47).
  The 2 ms joint servo's own low gains (below) are left noise-free, the reward and observation read the true state,
  and the heat does not derate the torque limits (its 120 s time constant is six episodes long). With it the best
  constant impedance is interior (k_p = 85, k_d = 2; k_d clearly, k_p within noise of 100) and an error-scaled
  schedule beats it
  (:mod:`slackrl.tasks.schedules`, docs/impedance.md).
- Gas spring: a constant 220 N between a point 5 cm below the shoulder axis and one 10 cm along the upper arm
  (about 6 N m of lift at the initial pose); the controller subtracts a constant 4.5 N m for it, so the arm is
  over-compensated by a pose-dependent torque (as the paper notes of its robot).
- Controller, run by the actuators every 2 ms: τ = K_q (q_tar − q) + D_q (q̇_tar − q̇) + τ_ff, with
  K_q = (4, 5, 2.6, 1, 0.2) N m/rad and D_q = (0.1, 0.13, 0.07, 0.02, 0.005) N m s/rad (low enough that the
  Fixed test exceeded the threshold on about 5 % of its steps at revision 1, as on the paper's robot; about 10 %
  with revision 2's noise, not retuned); the feed-forward τ_ff =
  gravity of the payload-free arm − gas-spring offset + Jᵀ (k_p ⊙ (p_tar − p_obs) + k_d ⊙ (ṗ_tar − ṗ_obs)),
  updated every 20 ms. The targets of a control period are those of its end; the reward compares them with the
  end-effector at that time.
- ``VariableImpedanceTarget-v0`` (``action_mode = "target"``, not the paper's): the action names target gains
  (−1 → 0, 1 → the maximum) and each gain moves 5 % of the way there per step (:func:`apply_target`), so a step
  changes a gain by at most 5 % of its maximum, as in the paper's, and the zero action holds the initial impedance.
  Why: under the paper's rate interface an interior gain is held only by actions that average exactly zero, and
  the bounds absorb (an action pushing into a bound is clipped to no effect, so a critic cannot tell it from
  holding still); trained policies let k_d random-walk between its bounds (docs/impedance.md, the damping field).
  With targets, a constant action holds a constant impedance, wherever it lies, as in policies that output the
  gains themselves (Martín-Martín et al., "Variable Impedance Control in End-Effector Space", IROS 2019).
  Measured on one seed at 60 episodes it does not reach the best constant either (docs/impedance.md).
- ``VariableImpedanceDampingOnly-v0`` and ``VariableImpedanceStiffnessOnly-v0`` (``hold_k_p = 85``, ``hold_k_d =
  2``; not the paper's): one gain is held on every axis at the best scripted constant's value (:mod:`slackrl.tasks.
  schedules`), from the first step on, and the 3-D action moves the other through the same interface. They split
  the learning check in two: which of the two gains a learner fails to schedule at a budget.
- Initial impedance k_p = 50, k_d = 5 per axis (the centres of the ranges); the Fixed test keeps them (and a held
  gain).
- Episodes: 1000 control steps (20 s, one period of the slowest sine). With Table I's effort and exceedance this
  length gives returns of Table I's order (Fixed: 1000 · (e^−3.47 − 0.0509) ≈ −20 against its −0.93; Proposal:
  1000 · (e^−3.46 − 0.0124) ≈ 19 against 41).
- Observation units: rad, rad/s, N m, temperature rise above ambient in units of 10 K, the end-effector positions
  relative to p_ini in units of the 5 cm threshold ((p − p_ini)/0.05, so ‖p̃_tar − p̃_obs‖ > 1 is exactly eq. 14's
  penalty), and the impedance as fractions of its maxima (k_p/100, k_d/10). In metres the tracking error (~0.03)
  would be a hundredth of the efforts' scale, and a first layer trained by an Adam-like optimiser (steps of ~lr
  per weight) would need tens of thousands of updates before it could see the error the reward is about.
- Tests (Table I): **vanilla** (as in training), **fixed** (vanilla with the initial impedance held: no policy),
  **weight** (0.5 kg at the end-effector, unknown to the controller), **interaction** (a scripted human guides
  the end-effector along four motion patterns, one per episode in turn; the target follows the observed
  end-effector through a 0.25 s first-order lag, and the arm is told nothing of the force; the hand pulls with
  up to 30 N through a 300 N/m spring).
- Episode metrics (``info['metrics']``, the episode's so far at every step, so its own at the last):
  ``tracking_error`` (mean ‖p_tar − p_obs‖₂, m), ``exceedance`` (% of steps with the error above 0.05 m),
  ``effort`` (mean Σ_i |τ_i|, N m). ``info['trace']`` holds the step's tracking error, k_p and k_d.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from slackrl.conditions import TestCondition
from slackrl.revisions import TASK_REVISIONS
from slackrl.tasks.arm import JOINTS, PAYLOAD, SHOULDER, ArmKinematics, GasSpring, arm_xml, joint_centre
from slackrl.tasks.trajectory import INTERACTION_PATTERNS, ScriptedHuman, SineTrajectory

CONTROL_PERIOD = 0.02
"""Seconds per env step (the paper's 20 ms)."""
EPISODE_STEPS = 1000
ERROR_THRESHOLD = 0.05
"""Metres of tracking error above which eq. 14 subtracts 1."""
KP_MAX, KD_MAX = 100.0, 10.0
STEP_FRACTION = 0.05
"""The largest change of k_p or k_d per step, as a fraction of its maximum."""
KP_INIT, KD_INIT = 50.0, 5.0
JOINT_KP = np.array([4.0, 5.0, 2.6, 1.0, 0.2])
JOINT_KD = np.array([0.1, 0.13, 0.07, 0.02, 0.005])
GAS_SPRING_OFFSET = 4.5
"""N m the controller subtracts at the shoulder for the gas spring (a constant; the spring's torque is not)."""
AMBIENT = 25.0
THERMAL_TIME = 120.0
THERMAL_RISE = 40.0
"""K of steady temperature rise at half an actuator's torque limit."""
TARGET_LAG = 0.25
"""Seconds of the first-order lag with which the Interaction test's target follows the end-effector."""
PAYLOAD_RADIUS = 0.03
ANGLE_NOISE = 0.002
"""rad (SD) of the joint angles the 50 Hz impedance loop reads: an SEA's output angle is its motor encoder less the
measured spring deflection, and the deflection sensor's noise passes into it."""
VELOCITY_NOISE = 0.6
"""rad/s (SD) of the joint velocities the impedance loop reads: the output angle differentiated, hence far noisier
than the angle itself. Chosen so that the Fixed impedance's effort, 2.7 N m without it, is the paper's 3.5 N m."""

OBS_LAYOUT = {
    "angle": slice(0, 5), "velocity": slice(5, 10), "effort": slice(10, 15), "temperature": slice(15, 20),
    "p_obs": slice(20, 23), "p_tar": slice(23, 26), "k_p": slice(26, 29), "k_d": slice(29, 32),
}
"""Where each quantity sits in the 32-D observation."""
TRACE_SIGNALS = ("tracking_error", "k_p_x", "k_p_y", "k_p_z", "k_d_x", "k_d_y", "k_d_z")


def reward(effort: np.ndarray, p_tar: np.ndarray, p_obs: np.ndarray, threshold: float = ERROR_THRESHOLD) -> float:
    """Eq. 14: exp(−Σ_i |τ_i|) − 1 when ‖p_tar − p_obs‖₂ > threshold, else exp(−Σ_i |τ_i|)."""
    penalty = 1.0 if float(np.linalg.norm(np.asarray(p_tar) - np.asarray(p_obs))) > threshold else 0.0
    return math.exp(-float(np.abs(effort).sum())) - penalty


def clipped(action: np.ndarray) -> np.ndarray:
    """The 6-D action as float64, each component clipped to [−1, 1]."""
    return np.clip(np.asarray(action, dtype=np.float64).reshape(6), -1.0, 1.0)


def apply_action(k_p: np.ndarray, k_d: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The impedance after one action: each component moves by at most ±5 % of its maximum (actions are clipped
    to [−1, 1]), and k_p, k_d stay in [0, 100] and [0, 10]."""
    a = clipped(action)
    k_p = np.clip(k_p + a[:3] * STEP_FRACTION * KP_MAX, 0.0, KP_MAX)
    k_d = np.clip(k_d + a[3:] * STEP_FRACTION * KD_MAX, 0.0, KD_MAX)
    return k_p, k_d


def apply_target(k_p: np.ndarray, k_d: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The impedance after one action of the ``target`` interface: the action names target gains, −1 → 0 and 1 → the
    maximum, and each gain moves 5 % of the way there (a first-order filter with a 20-step time constant), so no
    step changes it by more than 5 % of its maximum, as in :func:`apply_action`, and it never leaves its range."""
    target_p, target_d = target_gains(np.reshape(action, 6))  # which clips it to [−1, 1]
    return k_p + STEP_FRACTION * (target_p - k_p), k_d + STEP_FRACTION * (target_d - k_d)


def target_gains(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The k_p and k_d that actions of the ``target`` interface name (shape (..., 6), clipped to [−1, 1]): −1 → 0,
    1 → the maximum."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return 0.5 * (a[..., :3] + 1.0) * KP_MAX, 0.5 * (a[..., 3:] + 1.0) * KD_MAX


ACTION_MODES = {"rate": apply_action, "target": apply_target}
"""How an action changes the impedance: ``rate``, the paper's (the action is the change per step); ``target``, the
action names the gains that the impedance then follows."""


HELD_RANGES = {"k_p": KP_MAX, "k_d": KD_MAX}


def held_gains(hold_k_p: float | None, hold_k_d: float | None) -> dict[str, float]:
    """The gain a task variant holds (name → value on every axis), or none; one at most, within its range."""
    held = {name: float(value) for name, value in (("k_p", hold_k_p), ("k_d", hold_k_d)) if value is not None}
    if len(held) > 1:
        raise ValueError("hold_k_p and hold_k_d: hold one gain at most (both held is a constant impedance, no action"
                         " left to learn)")
    for name, value in held.items():
        if not 0.0 <= value <= HELD_RANGES[name]:
            raise ValueError(f"hold_{name} = {value:g}: expected a value in [0, {HELD_RANGES[name]:g}]")
    return held


def chatter_torque(jac: np.ndarray, k_p: np.ndarray, k_d: np.ndarray, angle_noise: np.ndarray,
                   velocity_noise: np.ndarray) -> np.ndarray:
    """The joint torques that the sensor noise adds through the task-space impedance: −Jᵀ (k_p ⊙ J n_q + k_d ⊙ J n_q̇)
    for joint-angle noise n_q and velocity noise n_q̇ (the spring reads p(q + n_q) ≈ p(q) + J n_q, the damper
    J (q̇ + n_q̇)). It grows with both gains: the cost of a stiff, strongly damped impedance on a noisy arm."""
    return -jac.T @ (k_p * (jac @ angle_noise) + k_d * (jac @ velocity_noise))


def build_model(payload_mass: float = 0.0) -> mujoco.MjModel:
    """The simulated arm, with ``payload_mass`` kg (a 3 cm sphere) at the end-effector."""
    spec = mujoco.MjSpec.from_string(arm_xml())
    if payload_mass > 0:
        geom = spec.geom(PAYLOAD)
        geom.mass = payload_mass
        geom.rgba[3] = 1.0
    model = spec.compile()
    if abs(model.opt.timestep * round(CONTROL_PERIOD / model.opt.timestep) - CONTROL_PERIOD) > 1e-12:
        raise ValueError("the model's timestep must divide the 20 ms control period")
    return model


class VariableImpedanceEnv(gym.Env):
    """The variable-impedance arm (see the module docstring for every modelling choice). ``hold_k_p`` or ``hold_k_d``
    holds that gain on every axis from the first step on; the action (3-D) then moves only the other."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / CONTROL_PERIOD))}
    simulator = "MuJoCo"
    test_conditions = {
        "fixed": TestCondition("fixed", "training conditions with the initial impedance held (no policy)",
                               baseline=True, kind="vanilla"),
        "vanilla": TestCondition("vanilla", "training conditions, trajectories of unseen seeds"),
        "weight": TestCondition("weight", "a 0.5 kg mass at the end-effector, unknown to the controller",
                                {"payload_mass": 0.5}),
        "interaction": TestCondition("interaction", "a scripted human guides the end-effector along four motion"
                                     " patterns; the target follows it", {"interaction": True},
                                     episodes=len(INTERACTION_PATTERNS)),
    }
    revision = TASK_REVISIONS["VariableImpedance-v0"]
    """2: the impedance loop reads noisy joint angles and velocities (:func:`chatter_torque`); 1: positions observed
    relative to p_ini in threshold units; 0, the first release's: in metres."""
    episode_metrics = ("tracking_error", "exceedance", "effort")
    trace_signals = TRACE_SIGNALS

    def __init__(self, payload_mass: float = 0.0, interaction: bool = False, episode_steps: int = EPISODE_STEPS,
                 render_mode: str | None = None, width: int = 480, height: int = 368,
                 action_mode: str = "rate", hold_k_p: float | None = None, hold_k_d: float | None = None) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode = {action_mode!r}: expected one of {sorted(ACTION_MODES)}")
        self.held = held_gains(hold_k_p, hold_k_d)
        if payload_mass < 0:
            raise ValueError(f"payload_mass = {payload_mass}: expected a mass ≥ 0 kg")
        if episode_steps <= 0:
            raise ValueError(f"episode_steps = {episode_steps}: expected a positive integer")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode = {render_mode!r}: expected one of {self.metadata['render_modes']}")
        self.payload_mass, self.interaction, self.episode_steps = float(payload_mass), bool(interaction), episode_steps
        self.render_mode, self.action_mode = render_mode, action_mode
        self._apply = ACTION_MODES[action_mode]
        self.model = build_model(self.payload_mass)
        self.data = mujoco.MjData(self.model)
        self.kinematics = ArmKinematics(build_model(0.0))
        self.gas_spring = GasSpring()
        self.substeps = int(round(CONTROL_PERIOD / self.model.opt.timestep))
        self.torque_limit = self.model.actuator_ctrlrange[:, 1].copy()
        self.heating = THERMAL_RISE / (0.5 * self.torque_limit) ** 2
        self.centre = joint_centre(self.model)
        self.p_ini = self.kinematics.position(self.centre)
        self._target_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "target")
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3 if self.held else 6,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(32,), dtype=np.float32)
        self._resets = 0
        self._renderer = None
        self._size = (width, height)

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        rng = self.np_random
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.centre
        self.steps, self.t = 0, 0.0
        self.k_p, self.k_d = np.full(3, self.held.get("k_p", KP_INIT)), np.full(3, self.held.get("k_d", KD_INIT))
        self.temperature = AMBIENT + rng.uniform(0.0, 10.0, size=len(JOINTS))
        if self.interaction:
            self.human = ScriptedHuman(self._resets % len(INTERACTION_PATTERNS), self.p_ini)
            self.trajectory = None
        else:
            self.human = None
            self.trajectory = SineTrajectory.sample(rng, self.p_ini)
        self._resets += 1
        self._noise = np.random.default_rng(rng.integers(2**63))  # its own stream: the same for any schedule
        self.p_tar, self.v_tar = self.p_ini.copy(), np.zeros(3)
        self.q_tar, self.qd_tar = self.centre.copy(), np.zeros(len(JOINTS))
        self._feedforward = self._feed_forward(noisy=False)
        self.data.act[:] = np.clip(self._command(), -self.torque_limit, self.torque_limit)  # the servo was holding
        mujoco.mj_forward(self.model, self.data)
        self.effort = self.data.act.copy()
        self.p_obs = self.kinematics.position(self.data.qpos)
        self._sums = {"error": 0.0, "exceed": 0, "effort": 0.0}
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        k_p, k_d = self._apply(self.k_p, self.k_d, self._full_action(action))
        if "k_p" not in self.held:  # a held gain stays where reset put it
            self.k_p = k_p
        if "k_d" not in self.held:
            self.k_d = k_d
        self.t = (self.steps + 1) * CONTROL_PERIOD
        self._new_targets()
        self._feedforward = self._feed_forward()
        heat = np.zeros(len(JOINTS))
        for _ in range(self.substeps):
            self.data.ctrl[:] = np.clip(self._command(), -self.torque_limit, self.torque_limit)
            self.data.qfrc_applied[:] = self._external
            self.data.qfrc_applied[SHOULDER] += self.gas_spring.torque(float(self.data.qpos[SHOULDER]))
            mujoco.mj_step(self.model, self.data)
            heat += self.data.actuator_force**2
        self.steps += 1
        self.effort = self.data.actuator_force.copy()
        self._heat(heat / self.substeps)
        self.p_obs = self.kinematics.position(self.data.qpos)
        error = float(np.linalg.norm(self.p_tar - self.p_obs))
        r = reward(self.effort, self.p_tar, self.p_obs)
        self._sums["error"] += error
        self._sums["exceed"] += error > ERROR_THRESHOLD
        self._sums["effort"] += float(np.abs(self.effort).sum())
        n = self.steps
        info: dict[str, Any] = {
            "trace": dict(zip(TRACE_SIGNALS, (error, *self.k_p, *self.k_d))),
            "metrics": {"tracking_error": self._sums["error"] / n, "exceedance": 100.0 * self._sums["exceed"] / n,
                        "effort": self._sums["effort"] / n},  # the episode's so far: its own at the last step
        }
        return self._observation(), r, False, self.steps >= self.episode_steps, info

    def _full_action(self, action: np.ndarray) -> np.ndarray:
        """The 6-D action of the interface: with a gain held, the 3-D action for the other, beside zeros."""
        if not self.held:
            return np.asarray(action)
        full = np.zeros(6)
        free = slice(3, 6) if "k_p" in self.held else slice(0, 3)
        full[free] = np.reshape(action, 3)
        return full

    # ------------------------------------------------------------------ controller
    def _new_targets(self) -> None:
        """p_tar, ṗ_tar at the end of this control period, and q_tar, q̇_tar from inverse kinematics."""
        if self.human is None:
            self.p_tar, self.v_tar = self.trajectory.position(self.t), self.trajectory.velocity(self.t)
        else:  # the target follows the end-effector that the human moves
            self.v_tar = (self.p_obs - self.p_tar) / TARGET_LAG
            self.p_tar = self.p_tar + CONTROL_PERIOD * self.v_tar
        self.q_tar = self.kinematics.inverse(self.p_tar, self.q_tar)
        self.qd_tar = self.kinematics.joint_velocity(self.q_tar, self.v_tar)

    def _feed_forward(self, noisy: bool = True) -> np.ndarray:
        """Gravity compensation − gas-spring offset + the task-space impedance Jᵀ F, from the measured state (the
        true one plus this period's sensor noise, :func:`chatter_torque`, unless not ``noisy``); also the human's
        joint torques (``_external``) for the Interaction test."""
        q, qd = self.data.qpos.copy(), self.data.qvel.copy()
        p_obs, jac = self.kinematics.position_and_jacobian(q)
        force = self.k_p * (self.p_tar - p_obs) + self.k_d * (self.v_tar - jac @ qd)
        tau = self.kinematics.gravity(q) + jac.T @ force
        if noisy:
            noise = self._noise.standard_normal(2 * len(JOINTS))
            tau += chatter_torque(jac, self.k_p, self.k_d, ANGLE_NOISE * noise[:len(JOINTS)],
                                  VELOCITY_NOISE * noise[len(JOINTS):])
        tau[SHOULDER] -= GAS_SPRING_OFFSET
        self._external = np.zeros(len(JOINTS))
        if self.human is not None:
            self._external = jac.T @ self.human.force(self.t, p_obs, jac @ qd)
        return tau

    def _command(self) -> np.ndarray:
        """The torque the actuators' servo asks for now."""
        return JOINT_KP * (self.q_tar - self.data.qpos) + JOINT_KD * (self.qd_tar - self.data.qvel) + self._feedforward

    def _heat(self, mean_square_torque: np.ndarray) -> None:
        rate = (self.heating * mean_square_torque - (self.temperature - AMBIENT)) / THERMAL_TIME
        self.temperature = self.temperature + CONTROL_PERIOD * rate

    def _observation(self) -> np.ndarray:
        return np.concatenate([
            self.data.qpos, self.data.qvel, self.effort, (self.temperature - AMBIENT) / 10.0,
            (self.p_obs - self.p_ini) / ERROR_THRESHOLD, (self.p_tar - self.p_ini) / ERROR_THRESHOLD,
            self.k_p / KP_MAX, self.k_d / KD_MAX,
        ]).astype(np.float32)

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            camera = {"distance": 1.6, "azimuth": 135.0, "elevation": -20.0, "lookat": np.array([0.3, 0.0, 0.3])}
            self._renderer = MujocoRenderer(self.model, self.data, camera, *self._size)
        self.model.site_pos[self._target_site] = self.p_tar
        return self._renderer.render("rgb_array")

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
