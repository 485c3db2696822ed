"""Real learning tests: both methods learn Pendulum-v1 within 6000 env steps (sb3 and paper presets), and CartPole-v1
with discrete actions within 4000."""

from __future__ import annotations

import numpy as np
import pytest

from slackrl.config import build_config
from slackrl.evaluation.episodes import evaluate_policy
from slackrl.experiments import Budget
from slackrl.records import ListSink, RunFailed, RunFinished
from slackrl.train.policy import load_policy_bytes
from slackrl.train.trainer import GroupSpec, MemberSpec, train_group


def train_and_test(task: str, steps: int, config, tmp_path) -> dict[str, float]:
    """Train sac and slack (one group, seed 0) for ``steps`` env steps; mean deterministic return over 10 test
    episodes each."""
    sink = ListSink()
    spec = GroupSpec(task, config, Budget("steps", steps), (MemberSpec(1, "sac", 0), MemberSpec(2, "slack", 0)),
                     str(tmp_path))
    train_group(spec, sink)
    finished = {r.run_id: r.policy for r in sink.of_type(RunFinished)}
    assert set(finished) == {1, 2}, [r.error for r in sink.of_type(RunFailed)]
    out = {}
    for run_id, method in ((1, "sac"), (2, "slack")):
        rows = evaluate_policy(load_policy_bytes(finished[run_id], f"run {run_id}'s policy"), 0, 10, "deterministic")
        out[method] = float(np.mean([r[0] for r in rows]))
    return out


COMPILED = pytest.mark.long
"""The same learning runs with compile = "on" (the update under torch.compile), at the same thresholds: minutes each
with their compiling, so `make test-long` runs them."""


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "compile"), [
    ("sb3", "off"), pytest.param("paper", "off", marks=pytest.mark.long),
    pytest.param("sb3", "on", marks=COMPILED), pytest.param("paper", "on", marks=COMPILED)])
def test_both_methods_learn_pendulum_within_6000_steps(tmp_path, preset, compile):
    """sb3: the common SAC; paper: AdaTerm, RMSNorm, squareplus, CAT-soft and L2C2 learn too (about 4 minutes on 2
    cores, so it is marked long: `make test-long`; `make reproduce` trains the paper preset as well)."""
    config = build_config(preset, {"checkpoint_every": 0, "compile": compile})
    returns = train_and_test("Pendulum-v1", 6000, config, tmp_path)
    print(f"{preset} preset, compile {compile}, deterministic mean returns:", returns)
    assert returns["sac"] > -400, returns
    assert returns["slack"] > -400, returns


CARTPOLE = {"hidden": [64, 64], "batch_size": 64, "lr": 1e-3, "learning_starts": 500, "checkpoint_every": 0}
"""Small nets and a larger step size than sb3's: SAC-Discrete learns CartPole in 4000 env steps (about 40 s for
both methods on one loaded core). Mean deterministic returns over 10 test episodes at 4000 steps, seeds 0–7
(bf16 matmuls, an AMX Xeon): SAC-Discrete 245, 205, 257, 305, 306, 168, 268, 255 (mean 251, min 168); slack 263,
271, 319, 289, 234, 182, 347, 266 (mean 271, min 182). At 3000 steps with sb3's lr 3e-4 some seeds stayed below 150."""


@pytest.mark.slow
@pytest.mark.parametrize("compile", ["off", pytest.param("on", marks=COMPILED)])
def test_both_methods_learn_cartpole_within_4000_steps(tmp_path, one_torch_thread, compile):
    """Discrete actions: SAC-Discrete's exact expectations and the slack on them learn CartPole-v1 (500 is perfect)."""
    returns = train_and_test("CartPole-v1", 4000, build_config("sb3", {**CARTPOLE, "compile": compile}), tmp_path)
    print("CartPole-v1 deterministic mean returns:", returns)
    assert returns["sac"] >= 150, returns
    assert returns["slack"] >= 150, returns
