"""Property-based tests (hypothesis): the config loader never raises anything but ConfigError; the Δ loss is
bounded, and gradient descent on Δ reaches the equilibrium each switch rule implies."""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slackrl.algo.temperature import delta_loss
from slackrl.errors import ConfigError
from slackrl.experiments import load_experiments

VALID = """[experiments.e]
tasks = ["Pendulum-v1"]
methods = ["sac", "slack"]
seeds = [0, 1]
steps = 1000
preset = "sb3"
test_episodes = 5

[experiments.e.config]
learning_starts = 100
gamma = 0.99
hidden = [64, 64]
slack_switch = "error"

[experiments.e.task.Pendulum-v1]
perturb_p = 0.2
"""

TOML_VALUES = st.one_of(
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(alphabet="abcdefgh-_ ", max_size=8).map(lambda s: f'"{s}"'),
    st.sampled_from(["true", "false", "[]", "[1, 2]", '["a"]', "{}", "{a = 1}", "[1.5]", "-0", "1e999"]),
)


@st.composite
def mutated_files(draw):
    lines = VALID.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["value", "delete", "dup", "key", "garbage", "table"]))
        line = lines[i]
        if kind == "value" and "=" in line:
            lines[i] = line.split("=", 1)[0] + "= " + draw(TOML_VALUES)
        elif kind == "delete":
            lines.pop(i)
        elif kind == "dup":
            lines.insert(i, line)
        elif kind == "key" and "=" in line:
            key, value = line.split("=", 1)
            lines[i] = draw(st.sampled_from(["lr", "gamma", "tau", "nonsense", "steps", "episodes", "epsilon_scale",
                                             "target_entropy", "batch_size"])) + " =" + value
        elif kind == "garbage":
            lines.insert(i, draw(st.text(max_size=12)))
        elif kind == "table":
            lines.insert(i, draw(st.sampled_from(["[experiments.f]", "[x]", "[experiments.e.task.Foo-v0]",
                                                  "[experiments.e.config.sub]", "[[experiments]]"])))
        if not lines:
            break
    return "\n".join(lines) + "\n"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=mutated_files())
def test_any_mutation_loads_or_fails_with_a_one_line_config_error(tmp_path, text):
    path = tmp_path / "experiments.toml"
    path.write_bytes(text.encode("utf-8", errors="replace"))
    try:
        experiments = load_experiments(path)
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith(str(path)) and "\n" not in message.strip()
        return
    for experiment in experiments.values():  # what loads is fully valid
        for spec in experiment.runs():
            spec.config.validate()
            assert spec.budget.amount > 0


finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=500, deadline=None)
@given(log_pi=finite, frac=st.floats(0, 1), h_star=st.floats(-10, 1), eps=st.floats(0, 2), alpha=st.floats(1e-4, 20),
       switch=st.sampled_from(["error", "delta"]))
def test_delta_loss_is_bounded_and_its_gradient_points_to_the_equilibrium(log_pi, frac, h_star, eps, alpha, switch):
    bound = 3 * math.log(2) - h_star
    delta_value = frac * bound
    delta = torch.tensor([delta_value], dtype=torch.float64, requires_grad=True)
    loss = delta_loss(torch.tensor([log_pi], dtype=torch.float64), delta, h_star, eps,
                      torch.tensor(alpha, dtype=torch.float64), switch)
    assert math.isfinite(loss.item()) and loss.item() >= 0
    assert loss.item() <= max(abs(log_pi) + abs(h_star) + bound, alpha * bound) + 1e-9
    loss.sum().backward()
    grad = delta.grad.item()
    error = log_pi + h_star + delta_value  # the constraint error e = ln π + H* + Δ
    if switch == "error":
        # Fig. 1: descent on Δ lowers e wherever e ≥ −ε and raises it below, so e settles at −ε
        assert (grad > 0) == (error >= -eps) and (grad < 0) == (error < -eps)
    elif delta_value <= eps:
        assert grad > 0  # the literal reading: a slack this small only ever shrinks
    elif error != 0:
        assert math.copysign(1.0, grad) == math.copysign(1.0, error)  # larger slack: towards e = 0


def _descend(log_pi: torch.Tensor, delta: torch.Tensor, h_star: torch.Tensor, eps: torch.Tensor,
             alpha: torch.Tensor, switch: str, lr: torch.Tensor, steps: int) -> torch.Tensor:
    """Plain gradient descent on Δ (one independent problem per element) with the Δ loss of eq. (12)."""
    delta = delta.clone()
    for _ in range(steps):
        delta.requires_grad_(True)
        (grad,) = torch.autograd.grad(delta_loss(log_pi, delta, h_star, eps, alpha, switch).sum(), delta)
        delta = (delta - lr * grad).detach()
    return delta


def test_descent_on_delta_settles_at_minus_epsilon_under_the_error_switch():
    """The equilibrium of Fig. 1: with ln π held fixed, Δ ends where e = ln π + H* + Δ = −ε."""
    rng = np.random.default_rng(0)
    n = 400
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    eps, alpha, h_star, log_pi = (t(rng.uniform(0.05, 1.0, n)), t(rng.uniform(0.1, 20.0, n)),
                                  t(rng.uniform(-6.0, 0.0, n)), t(rng.uniform(-5.0, 5.0, n)))
    start_error = -eps + t(rng.uniform(-3.0, 3.0, n)) * eps  # from well below −ε to above +ε
    lr = eps / (4 * torch.clamp(alpha, min=1.0))  # every step moves e by at most ε/4
    delta = _descend(log_pi, start_error - log_pi - h_star, h_star, eps, alpha, "error", lr, steps=400)
    error = log_pi + h_star + delta
    assert ((error + eps).abs() <= eps / 4 + 1e-12).all()


def test_descent_on_delta_under_the_literal_switch_tracks_e_zero_or_collapses():
    """The typeset condition (switch on Δ > ε): a slack whose e = 0 point lies above ε settles there; one whose
    e = 0 point lies below ε falls under ε, where α Δ only shrinks it further."""
    rng = np.random.default_rng(1)
    n = 400
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    eps, alpha, h_star = t(rng.uniform(0.05, 1.0, n)), t(rng.uniform(0.1, 20.0, n)), t(rng.uniform(-6.0, 0.0, n))
    offset = rng.uniform(0.5, 3.0, n) * rng.choice([-1.0, 1.0], n)
    zero_error_delta = eps + t(offset) * eps  # where e = 0, at least ε/2 away from ε on either side
    log_pi = -h_star - zero_error_delta
    start = eps + t(rng.uniform(0.1, 4.0, n)) * eps  # every run starts above ε
    lr = eps / (4 * torch.clamp(alpha, min=1.0))
    delta = _descend(log_pi, start, h_star, eps, alpha, "delta", lr, steps=600)
    tracks = torch.as_tensor(offset > 0)
    assert ((delta - zero_error_delta).abs()[tracks] <= lr[tracks] + 1e-12).all()
    assert (delta[~tracks] <= eps[~tracks]).all()
