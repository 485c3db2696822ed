"""The variable-impedance task (VariableImpedance-v0): eq. 14, the action limits, the 32-D observation, eq. 13's
ranges, the Weight and Interaction conditions, inverse kinematics and determinism, against hand-computed values."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from slackrl.tasks.arm import ArmKinematics, GasSpring, load_model
from slackrl.tasks.impedance import (
    GAS_SPRING_OFFSET,
    KD_INIT,
    KP_INIT,
    OBS_LAYOUT,
    VariableImpedanceEnv,
    apply_action,
    apply_target,
    reward,
)
from slackrl.tasks.trajectory import AMPLITUDE_XY, AMPLITUDE_Z, OMEGA, ScriptedHuman, SineTrajectory
from tests.helpers import assert_drawn, gif_frames

G = 9.81
CENTRE = np.array([0.0, 0.7, -1.6, -0.7, 0.0])
"""The centres of the joint ranges in impedance_arm.xml: yaw ±1.2, shoulder [0, 1.4], elbow [-2.6, -0.6], wrist
pitch [-2.2, 0.8], wrist roll ±π."""


def hand_fk(q: np.ndarray) -> np.ndarray:
    """The end-effector by trigonometry from the MJCF's geometry: shoulder axis at height 0.33 + 0.06 m, links of
    0.33 and 0.33 m, then 0.08 + 0.05 m to the end-effector on the wrist roll's axis; pitch angles add up."""
    t1, t2, t3 = q[1], q[1] + q[2], q[1] + q[2] + q[3]
    reach = 0.33 * math.cos(t1) + 0.33 * math.cos(t2) + 0.13 * math.cos(t3)
    height = 0.39 + 0.33 * math.sin(t1) + 0.33 * math.sin(t2) + 0.13 * math.sin(t3)
    return np.array([reach * math.cos(q[0]), reach * math.sin(q[0]), height])


def metres(obs: np.ndarray, name: str) -> np.ndarray:
    """An observed position in metres: the observation holds (p − p_ini)/0.05, p_ini by :func:`hand_fk`."""
    return hand_fk(CENTRE) + 0.05 * obs[OBS_LAYOUT[name]].astype(np.float64)


@pytest.fixture(scope="module")
def env():
    e = VariableImpedanceEnv()
    yield e
    e.close()


def test_reward_is_eq_14_on_hand_computed_states():
    p = np.array([0.4, 0.0, 0.2])
    effort = np.array([0.5, -0.5, 1.0, 0.0, 0.0])  # Σ|τ| = 2
    assert reward(effort, p, p + [0.03, 0.0, 0.039]) == pytest.approx(math.exp(-2.0))  # error 0.0492 m
    assert reward(effort, p, p + [0.03, 0.0, 0.041]) == pytest.approx(math.exp(-2.0) - 1.0)  # error 0.0508 m
    assert reward(np.zeros(5), p, p) == pytest.approx(1.0)
    assert reward(np.array([-3.0, 0, 0, 0, 0]), p, p + [0.1, 0, 0]) == pytest.approx(math.exp(-3.0) - 1.0)


def test_the_env_pays_eq_14_on_the_state_it_reports(env):
    env.reset(seed=1)
    for _ in range(5):
        obs, r, *_ = env.step(np.zeros(6))
        expected = reward(obs[OBS_LAYOUT["effort"]].astype(np.float64), metres(obs, "p_tar"), metres(obs, "p_obs"))
        assert r == pytest.approx(expected, abs=1e-5)
        # in the observation's units the threshold is 1: the penalty is there exactly when the distance exceeds it
        distance = float(np.linalg.norm(obs[OBS_LAYOUT["p_tar"]] - obs[OBS_LAYOUT["p_obs"]]))
        assert (r < 0) == (distance > 1.0)


def test_each_step_moves_the_impedance_by_at_most_5_percent_and_keeps_it_in_range():
    k_p, k_d = np.full(3, 50.0), np.full(3, 5.0)
    np.testing.assert_allclose(apply_action(k_p, k_d, np.ones(6)), ([55.0] * 3, [5.5] * 3))
    np.testing.assert_allclose(apply_action(k_p, k_d, [3.0, -7.0, 0.5, -0.2, 10.0, 0.0]),  # clipped to ±1 first
                               ([55.0, 45.0, 52.5], [4.9, 5.5, 5.0]))
    up, down = (k_p, k_d), (k_p, k_d)
    for _ in range(20):
        up, down = apply_action(*up, np.ones(6)), apply_action(*down, -np.ones(6))
    np.testing.assert_allclose(up, ([100.0] * 3, [10.0] * 3))
    np.testing.assert_allclose(down, ([0.0] * 3, [0.0] * 3))


def test_a_target_action_moves_each_gain_a_twentieth_of_the_way_and_never_more_than_5_percent():
    k_p, k_d = np.full(3, 50.0), np.full(3, 5.0)
    # by hand: target 100 (action 1) from 50 → 50 + 0.05 · 50; target 0 → 50 − 2.5; target 75 (action 0.5) → 51.25
    np.testing.assert_allclose(apply_target(k_p, k_d, [1.0, -1.0, 0.5, 1.0, -1.0, 0.0]),
                               ([52.5, 47.5, 51.25], [5.25, 4.75, 5.0]))
    np.testing.assert_allclose(apply_target(k_p, k_d, [9.0, -9.0, 0.0, 0.0, 0.0, 0.0]),  # clipped to ±1 first
                               ([52.5, 47.5, 50.0], [5.0] * 3))
    # the largest step: from one bound with the target at the other, exactly the rate interface's 5 % of the maximum
    np.testing.assert_allclose(apply_target(np.zeros(3), np.full(3, 10.0), [1.0] * 3 + [-1.0] * 3),
                               ([5.0] * 3, [9.5] * 3))
    held = (np.full(3, 30.0), np.full(3, 8.0))
    for _ in range(300):  # a constant action holds the gains it names: 0.95^300 of the distance is left
        held = apply_target(*held, [0.7] * 3 + [-0.6] * 3)
    np.testing.assert_allclose(held, ([85.0] * 3, [2.0] * 3), atol=1e-5)


def test_the_target_task_is_registered_with_its_interface_and_the_zero_action_is_fixed():
    from slackrl.tasks.schedules import BEST_CONSTANT, action_towards
    from slackrl.train.envs import make_env, task_revision

    assert make_env("ImpedanceM").unwrapped.action_mode == "rate"
    assert task_revision("VariableImpedanceTarget-v0") == task_revision("VariableImpedance-v0")
    env = make_env("VariableImpedanceTarget-v0", payload_mass=0.5)  # a condition's kwargs keep the interface
    assert env.unwrapped.action_mode == "target" and env.unwrapped.payload_mass == 0.5
    obs, _ = env.reset(seed=0)
    for _ in range(5):  # the neutral action, the Fixed baseline's, names the initial impedance: it holds
        obs, *_ = env.step(np.zeros(6))
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], [KP_INIT / 100] * 3, atol=1e-7)
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_d"]], [KD_INIT / 10] * 3, atol=1e-7)
    np.testing.assert_allclose(action_towards(obs, BEST_CONSTANT.k_p, BEST_CONSTANT.k_d, "target"),
                               [0.7] * 3 + [-0.6] * 3)  # 85 of 100 N/m and 2 of 10 N s/m on [−1, 1]
    env.close()
    with pytest.raises(ValueError, match="action_mode = 'absolute': expected one of"):
        VariableImpedanceEnv(action_mode="absolute")


def test_a_variant_with_one_gain_held_moves_only_the_other_from_the_held_value():
    from slackrl.tasks.schedules import BEST_CONSTANT
    from slackrl.train.envs import make_env, task_revision

    damping = make_env("VariableImpedanceDampingOnly-v0", payload_mass=0.5)  # a condition's kwargs keep the hold
    stiffness = make_env("VariableImpedanceStiffnessOnly-v0")
    assert damping.action_space.shape == stiffness.action_space.shape == (3,)
    assert damping.unwrapped.payload_mass == 0.5
    assert task_revision("VariableImpedanceDampingOnly-v0") == task_revision("VariableImpedance-v0")
    obs, _ = damping.reset(seed=0)  # k_p at the best constant's 85 from the first step, k_d at the initial 5
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], [BEST_CONSTANT.k_p / 100] * 3, atol=1e-7)
    obs, *_ = damping.step(np.array([1.0, -1.0, 3.0]))  # ±5 % of 10 N s/m, the last one clipped to +1
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_d"]], [0.55, 0.45, 0.55], atol=1e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], [0.85] * 3, atol=1e-7)
    obs, _ = stiffness.reset(seed=0)
    for _ in range(3):
        obs, *_ = stiffness.step(np.array([1.0, -1.0, 0.0]))  # 3 × ±5 N/m from 50
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], [0.65, 0.35, 0.50], atol=1e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_d"]], [BEST_CONSTANT.k_d / 10] * 3, atol=1e-7)
    damping.close(), stiffness.close()


def test_holding_a_gain_is_the_full_task_with_that_gain_set_and_its_actions_zero():
    """A second route to the same physics: the 6-D task with k_p set to 85 at reset (the impedance exerts no force
    before the first step, so the reset state does not depend on it) and zeros for the k_p actions."""
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1.5, 1.5, size=(40, 3))
    held, full = VariableImpedanceEnv(hold_k_p=85.0), VariableImpedanceEnv()
    held_obs, _ = held.reset(seed=11)
    full_obs, _ = full.reset(seed=11)
    full.k_p = np.full(3, 85.0)
    full_obs[OBS_LAYOUT["k_p"]] = 0.85
    np.testing.assert_array_equal(held_obs, full_obs)
    for a in actions:
        held_obs, held_r, *_ = held.step(a)
        full_obs, full_r, *_ = full.step(np.concatenate([np.zeros(3), a]))
        np.testing.assert_array_equal(held_obs, full_obs)
        assert held_r == full_r
    with pytest.raises(ValueError, match="hold_k_p and hold_k_d: hold one gain at most"):
        VariableImpedanceEnv(hold_k_p=85.0, hold_k_d=2.0)
    with pytest.raises(ValueError, match=r"hold_k_p = 120: expected a value in \[0, 100\]"):
        VariableImpedanceEnv(hold_k_p=120.0)


def test_the_env_applies_the_action_limits(env):
    env.reset(seed=0)
    obs, *_ = env.step(np.array([1.0, -1.0, 4.0, 1.0, -1.0, 0.0]))
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], [0.55, 0.45, 0.55], atol=1e-6)  # fractions of 100 N/m
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_d"]], [0.55, 0.45, 0.50], atol=1e-6)  # fractions of 10 N s/m


def test_the_32_d_observation_holds_each_quantity_where_documented(env):
    obs, _ = env.reset(seed=2)
    assert obs.shape == (32,) == env.observation_space.shape and env.action_space.shape == (6,)
    assert sum(s.stop - s.start for s in OBS_LAYOUT.values()) == 32
    np.testing.assert_allclose(obs[OBS_LAYOUT["angle"]], CENTRE, atol=1e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["velocity"]], 0.0)
    # positions relative to p_ini (the centre pose's end-effector) in units of the 5 cm threshold: zero at reset
    np.testing.assert_allclose(env.p_ini, hand_fk(CENTRE), atol=1e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["p_obs"]], 0.0, atol=1e-5)
    np.testing.assert_allclose(obs[OBS_LAYOUT["p_tar"]], 0.0, atol=1e-5)
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_p"]], KP_INIT / 100)
    np.testing.assert_allclose(obs[OBS_LAYOUT["k_d"]], KD_INIT / 10)
    rise = obs[OBS_LAYOUT["temperature"]]
    assert np.all((rise >= 0) & (rise < 1))  # 0–10 K above ambient, in units of 10 K
    # the servo starts out holding the arm: the shoulder's effort is the payload-free gravity torque minus the gas
    # spring offset; gravity by hand: g Σ m_i r_i, r_i the horizontal distance of each body's centre of mass
    t1, t2, t3 = 0.7, -0.9, -1.6
    elbow, wrist = 0.33 * math.cos(t1), 0.33 * math.cos(t1) + 0.33 * math.cos(t2)
    moments = (0.1 * 0.165 * math.cos(t1) + 0.56 * (elbow + 0.12 * math.cos(t2)) + 0.35 * (wrist + 0.02 * math.cos(t3))
               + 0.4 * (wrist + 0.10 * math.cos(t3)))
    assert obs[OBS_LAYOUT["effort"]][1] == pytest.approx(G * moments - GAS_SPRING_OFFSET, abs=1e-4)


def test_trajectories_draw_eq_13_parameters_from_their_ranges():
    rng = np.random.default_rng(0)
    draws = [SineTrajectory.sample(rng, np.zeros(3)) for _ in range(3000)]
    amplitude = np.array([d.amplitude for d in draws])
    omega = np.array([d.omega for d in draws])
    sign = np.array([d.sign for d in draws])
    for values, (lo, hi) in ((amplitude[:, :2], AMPLITUDE_XY), (amplitude[:, 2], AMPLITUDE_Z), (omega, OMEGA)):
        assert values.min() >= lo and values.max() <= hi
        assert values.min() < lo + 0.01 * (hi - lo) and values.max() > hi - 0.01 * (hi - lo)  # the whole range
    assert (AMPLITUDE_XY, AMPLITUDE_Z, OMEGA) == ((0.05, 0.15), (0.01, 0.05), (0.1, 1.0))  # Appendix A
    assert set(np.unique(sign)) == {-1.0, 1.0} and abs(sign.mean()) < 0.05
    assert abs(np.corrcoef(sign[:, 0], sign[:, 1])[0, 1]) < 0.1  # drawn per axis, independently


def test_a_trajectory_is_eq_13():
    traj = SineTrajectory(np.array([0.4, 0.0, 0.2]), np.array([0.1, 0.1, 0.02]), np.array([0.5, 1.0, 0.25]),
                          np.array([1.0, -1.0, 1.0]))
    np.testing.assert_allclose(traj.position(1.0), [0.5, 0.0, 0.2 + 0.02 * math.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(traj.velocity(0.0), [0.05 * math.pi, -0.1 * math.pi, 0.005 * math.pi])


def test_each_episode_draws_a_new_trajectory_in_range(env):
    seen = set()
    for seed in range(20):
        env.reset(seed=seed)
        t = env.trajectory
        assert np.all((t.amplitude[:2] >= 0.05) & (t.amplitude[:2] <= 0.15)) and 0.01 <= t.amplitude[2] <= 0.05
        assert np.all((t.omega >= 0.1) & (t.omega <= 1.0))
        np.testing.assert_allclose(t.p_ini, hand_fk(CENTRE), atol=1e-9)
        seen.add(tuple(t.amplitude))
    assert len(seen) == 20


def test_the_weight_condition_puts_half_a_kilo_at_the_end_effector():
    vanilla, weight = VariableImpedanceEnv(), VariableImpedanceEnv(payload_mass=0.5)
    assert weight.model.body_mass.sum() - vanilla.model.body_mass.sum() == pytest.approx(0.5)
    biases = []
    for e in (vanilla, weight):
        e.data.qpos[:] = CENTRE
        e.data.qvel[:] = 0
        mujoco.mj_forward(e.model, e.data)
        biases.append(e.data.qfrc_bias.copy())
        e.close()
    reach = hand_fk(CENTRE)[0]  # the shoulder axis is at x = 0: the mass hangs `reach` m out
    from_elbow = reach - 0.33 * math.cos(0.7)
    np.testing.assert_allclose(biases[1] - biases[0], [0.0, 0.5 * G * reach, 0.5 * G * from_elbow,
                                                       0.5 * G * 0.13 * math.cos(-1.6), 0.0], atol=1e-6)
    assert VariableImpedanceEnv().kinematics.model.body_mass.sum() == pytest.approx(vanilla.model.body_mass.sum())


def test_inverse_kinematics_reaches_a_static_target(env):
    kin = ArmKinematics(load_model())
    p_ini = hand_fk(CENTRE)
    for offset in ([0.15, 0.15, 0.05], [-0.15, -0.15, -0.05], [0.1, -0.12, 0.03], [0.0, 0.0, 0.0]):
        target = p_ini + np.array(offset)
        q = kin.inverse(target, CENTRE)
        assert np.linalg.norm(hand_fk(q) - target) < 1e-4
        assert np.all(q >= kin.low) and np.all(q <= kin.high)
    # the servo brings the arm to a static target it reached by IK, up to the deliberately imperfect gas-spring
    # offset, which leaves the end-effector a little high (k_p at its maximum)
    target = p_ini + np.array([0.1, -0.1, 0.03])
    env.reset(seed=0)
    env.trajectory = SineTrajectory(target, np.zeros(3), np.ones(3), np.ones(3))  # A = 0: p_tar(t) = target
    for _ in range(200):
        obs, *_ = env.step(np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]))
    error = metres(obs, "p_obs") - target
    assert np.linalg.norm(error) < 0.03 and error[2] > 0.01


def test_the_gas_spring_follows_its_geometry():
    spring = GasSpring(force=220.0, anchor=0.05, attach=0.10)
    # arm horizontal: the spring's lever arm is a b / √(a² + b²) (a right angle between anchor and attachment)
    assert spring.torque(0.0) == pytest.approx(220 * 0.05 * 0.10 / math.hypot(0.05, 0.10))
    assert spring.torque(0.7) < spring.torque(0.0)  # it lifts less as the arm rises


def test_the_interaction_condition_cycles_four_patterns_and_its_target_follows():
    env = VariableImpedanceEnv(interaction=True)
    patterns = []
    for episode in range(5):
        env.reset(seed=episode)
        patterns.append(env.human.pattern)
    assert patterns == [0, 1, 2, 3, 0] and env.trajectory is None
    human = ScriptedHuman(0, np.zeros(3))
    assert np.linalg.norm(human.force(3.0, np.array([1.0, 1.0, 1.0]), np.zeros(3))) == pytest.approx(30.0)
    env.close()
    env = VariableImpedanceEnv(interaction=True)
    env.reset(seed=0)  # its first episode: pattern 0, forward and back
    p_tar = env.p_tar.copy()
    obs, *_ = env.step(np.zeros(6))
    np.testing.assert_allclose(metres(obs, "p_tar"), p_tar, atol=1e-6)  # the end-effector had not moved yet
    for _ in range(100):
        obs, *_ = env.step(np.zeros(6))
    moved = metres(obs, "p_tar") - p_tar
    assert moved[0] > 0.02 and abs(moved[1]) < 0.01  # pattern 0 pulls forward first; the target went along
    env.close()


def test_a_seed_fixes_the_episode(env):
    def rollout(seed: int) -> tuple[np.ndarray, list[float]]:
        other = VariableImpedanceEnv()
        obs, _ = other.reset(seed=seed)
        actions = np.random.default_rng(5).uniform(-1, 1, size=(40, 6))
        observations, rewards = [obs], []
        for a in actions:
            obs, r, *_ = other.step(a)
            observations.append(obs)
            rewards.append(r)
        other.close()
        return np.array(observations), rewards

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    assert not np.allclose(a[0][-1], c[0][-1])


def test_episodes_last_1000_steps_and_report_their_metrics():
    env = VariableImpedanceEnv(episode_steps=25)
    env.reset(seed=0)
    errors, efforts = [], []
    for step in range(25):
        obs, r, terminated, truncated, info = env.step(np.zeros(6))
        errors.append(info["trace"]["tracking_error"])
        efforts.append(np.abs(obs[OBS_LAYOUT["effort"]].astype(np.float64)).sum())
        assert not terminated and truncated == (step == 24)
    assert info["metrics"]["tracking_error"] == pytest.approx(np.mean(errors))
    assert info["metrics"]["effort"] == pytest.approx(np.mean(efforts), rel=1e-5)
    assert info["metrics"]["exceedance"] == pytest.approx(100 * np.mean(np.array(errors) > 0.05))
    assert VariableImpedanceEnv().episode_steps == 1000


def test_the_arm_renders_offscreen_or_says_why_not(tmp_path):
    from slackrl.errors import SlackrlError
    from slackrl.evaluation.render import render_policy

    out = tmp_path / "fixed.gif"
    try:
        frames = render_policy(None, 0, out, max_steps=2, task="ImpedanceM")  # the baseline: no policy needed
    except SlackrlError as exc:  # no EGL/OSMesa here: the message says which packages give one
        assert "libegl1" in str(exc) and "libosmesa6" in str(exc)
        pytest.skip(f"no offscreen GL: {exc}")
    images = gif_frames(out)
    assert frames == len(images) == 3
    assert len({image.shape for image in images}) == 1
    for image in images:
        assert_drawn(image)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_chatter_torque_is_the_noise_through_the_impedance_by_hand(dtype):
    from slackrl.tasks.impedance import chatter_torque

    jac = np.array([[0.2, 0.3, 0, 0, 0], [0, 0, 0.5, 0, 0], [0, 0, 0, 0.1, 0.4]], dtype=dtype)
    k_p, k_d = np.array([100.0, 50.0, 0.0], dtype=dtype), np.array([10.0, 0.0, 5.0], dtype=dtype)
    n_q = np.array([0, 0, 0.01, 0, 0], dtype=dtype)
    n_v = np.array([1.0, 0, 0, 0, 1.0], dtype=dtype)
    # damper: J n_v = (0.2, 0, 0.4), times k_d = (2, 0, 2), Jᵀ of that = (0.4, 0.6, 0, 0.2, 0.8);
    # spring: J n_q = (0, 0.005, 0), times k_p = (0, 0.25, 0), Jᵀ of that = (0, 0, 0.125, 0, 0)
    tau = chatter_torque(jac, k_p, k_d, n_q, n_v)
    np.testing.assert_allclose(tau, [-0.4, -0.6, -0.125, -0.2, -0.8], rtol=1e-6 if dtype is np.float32 else 1e-12)
    assert tau.dtype == dtype
    np.testing.assert_array_equal(chatter_torque(jac, 0 * k_p, 0 * k_d, n_q, n_v), 0.0)  # no gains, no chatter
    np.testing.assert_allclose(chatter_torque(jac, 2 * k_p, 2 * k_d, n_q, n_v), 2 * tau, rtol=1e-6)  # linear


def test_the_controller_reads_the_state_through_that_noise(monkeypatch):
    import copy

    import slackrl.tasks.impedance as impedance

    env = VariableImpedanceEnv()
    env.reset(seed=4)
    for _ in range(30):
        env.step(np.ones(6))
    generator = copy.deepcopy(env._noise)
    noisy = env._feed_forward()
    draw = generator.standard_normal(10)
    monkeypatch.setattr(impedance, "ANGLE_NOISE", 0.0)
    monkeypatch.setattr(impedance, "VELOCITY_NOISE", 0.0)
    clean = env._feed_forward()
    _, jac = env.kinematics.position_and_jacobian(env.data.qpos)
    expected = impedance.chatter_torque(jac, env.k_p, env.k_d, 0.002 * draw[:5], 0.6 * draw[5:])
    np.testing.assert_allclose(noisy - clean, expected, atol=1e-12)
    assert np.abs(expected).max() > 0.01  # at k_p = 100, k_d = 6.5 the chatter is not negligible
    env.close()


def test_an_ad_hoc_run_gets_the_task_s_own_test_conditions(tmp_path):
    from slackrl.experiments import select_experiment
    from slackrl.train.envs import task_conditions, task_revision

    experiment = select_experiment(tmp_path / "none.toml", None, ["ImpedanceM"], ["slack"], [0], 10, None, [], None)
    (spec,) = experiment.with_task_facts(task_revision, task_conditions).runs()  # as `slackrl train` stamps it
    assert spec.test_conditions == ("fixed", "vanilla", "weight", "interaction")  # Table I's, as the task declares
    assert spec.resolved()["test"]["conditions"] == list(spec.test_conditions) and spec.resolved()["task_revision"] == 2
    assert spec.baseline_config() is not None  # so `slackrl eval` registers the Fixed baseline beside it


def test_scripted_schedules_order_as_documented_on_a_fixed_trajectory():
    from slackrl.tasks.schedules import BEST_CONSTANT, ERROR_SCALED, FIXED, Constant, evaluate

    # docs/impedance.md's table (six trajectories), on its first: the error-scaled schedule beats the best constant
    # (85, 2), which beats every gain at its maximum (the corner optimum before sensor noise), which beats Fixed
    schedules = [FIXED, Constant(100, 10), BEST_CONSTANT, ERROR_SCALED]
    returns = [row["return"] for row in evaluate(schedules, seeds=(100,))]
    assert returns == sorted(returns) and returns[0] < returns[1] < returns[2] < returns[3]
    assert BEST_CONSTANT == Constant(85, 2) and 0 < BEST_CONSTANT.k_p < 100 and 0 < BEST_CONSTANT.k_d < 10


def test_table_1_marks_runs_of_an_older_task_revision():
    import pandas as pd

    from slackrl.report.condition_table import revision_note

    runs = pd.DataFrame({"task": ["VariableImpedance-v0", "VariableImpedance-v0", "Pendulum-v1"],
                         "config": [{"task_revision": 1}, {"task_revision": 2}, {}]})
    note = revision_note(runs, {"VariableImpedance-v0": 2})
    assert note.startswith("VariableImpedance-v0: runs of task revision 1, older than its current revision 2")
    assert "Pendulum" not in note and "\n" not in note
    assert revision_note(runs.iloc[1:], {"VariableImpedance-v0": 2}) == ""  # current runs: nothing to say
    assert VariableImpedanceEnv.revision == 2  # the current revision, as the report reads it
    assert "revision 0" in revision_note(pd.DataFrame({"task": ["VariableImpedance-v0"], "config": [{}]}))
