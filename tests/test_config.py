"""Config loading, presets, overrides, hashes and every bad input's one-line error."""

from __future__ import annotations

import textwrap

import pytest

from slackrl.config import TASK_ALIASES, TrainConfig, build_config, parse_set_option
from slackrl.errors import ConfigError
from slackrl.experiments import Budget, get_experiment, load_experiments

VALID = """
[experiments.small]
tasks = ["Pendulum-v1", "HopperM"]
methods = ["sac", "slack"]
seeds = [0, 1]
steps = 1000
test_episodes = 5

[experiments.small.config]
learning_starts = 100
hidden = [64, 64]

[experiments.small.task.HopperM]
episodes = 3
perturb_p = 0.1
"""


def write(tmp_path, text: str):
    path = tmp_path / "experiments.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_valid_file_expands_tasks_methods_seeds(tmp_path):
    exp = get_experiment(write(tmp_path, VALID), "small")
    specs = exp.runs()
    assert len(specs) == 8
    assert {s.task for s in specs} == {"Pendulum-v1", "Hopper-v4"}  # the alias resolves
    hopper = [s for s in specs if s.task == "Hopper-v4"]
    assert all(s.budget == Budget("episodes", 3) and s.perturb_p == 0.1 for s in hopper)
    pendulum = [s for s in specs if s.task == "Pendulum-v1"]
    assert all(s.budget == Budget("steps", 1000) and s.perturb_p == 0.2 for s in pendulum)
    assert all(s.config.hidden == (64, 64) and s.config.learning_starts == 100 for s in specs)
    assert len({s.config_hash for s in specs}) == 8


def test_presets_and_overrides():
    sb3 = build_config("sb3")
    assert (sb3.lr, sb3.batch_size, sb3.buffer_size, sb3.hidden, sb3.tau, sb3.gamma, sb3.squash) == (
        3e-4, 256, 1_000_000, (256, 256), 0.005, 0.99, "tanh")
    paper = build_config("paper", {"lr": 5e-4})
    assert (paper.optimizer, paper.norm, paper.squash, paper.target_update, paper.l2c2, paper.lr) == (
        "adaterm", "rmsnorm", "squareplus", "cat-soft", True, 5e-4)
    # the seed's stated values: α₀ = 1, H* = −|A| (None), ε = 0.05 |A|
    assert (paper.init_alpha, paper.target_entropy, paper.epsilon_scale) == (1.0, None, 0.05)


def test_perturbation_squash_defaults_to_the_runs_own(tmp_path):
    text = VALID.replace("[experiments.small.task.HopperM]", '[experiments.small.task.HopperM]\nperturb_squash = "tanh"')
    specs = get_experiment(write(tmp_path, text.replace("[experiments.small]", '[experiments.small]\npreset = "paper"')),
                           "small").runs()
    squashes = {s.task: s.resolved()["test"]["perturb_squash"] for s in specs}
    assert squashes == {"Pendulum-v1": "squareplus", "Hopper-v4": "tanh"}


def test_config_hash_ignores_field_order_and_sees_every_field(tmp_path):
    a = write(tmp_path, VALID)
    reordered = VALID.replace("learning_starts = 100\nhidden = [64, 64]", "hidden = [64, 64]\nlearning_starts = 100")
    assert reordered != VALID
    b = tmp_path / "b.toml"
    b.write_text(reordered)
    hashes_a = [s.config_hash for s in get_experiment(a, "small").runs()]
    hashes_b = [s.config_hash for s in get_experiment(b, "small").runs()]
    assert hashes_a == hashes_b
    for field, value in [("gamma", 0.98), ("tau", 0.01), ("slack_switch", "delta"), ("precision", "bf16")]:
        changed = tmp_path / f"{field}.toml"
        changed.write_text(VALID.replace("learning_starts = 100", f"learning_starts = 100\n{field} = {value!r}".replace("'", '"')))
        assert [s.config_hash for s in get_experiment(changed, "small").runs()][0] != hashes_a[0], field


def test_shipped_experiments_load_and_match_the_bundled_copy():
    from importlib import resources
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1] / "experiments.toml"
    bundled = Path(str(resources.files("slackrl") / "experiments.toml"))
    assert repo.read_text() == bundled.read_text()
    experiments = load_experiments(repo)
    assert {"demo", "paper", "paper-small"} <= set(experiments)
    paper = experiments["paper"]
    paper_tasks = ("HopperM", "HalfCheetahM", "AntM", "HopperB", "HalfCheetahB", "AntB")  # the paper's six
    assert set(paper.tasks) == {TASK_ALIASES[t] for t in paper_tasks} and len(paper.seeds) == 12
    assert paper.budget == Budget("episodes", 2000) and paper.preset == "paper" and paper.test_episodes == 100
    for name in ("impedance", "impedance-small"):  # the robot study: Table I's tests on both methods
        runs = experiments[name].runs()
        assert {r.task for r in runs} == {"VariableImpedance-v0"} and {r.method for r in runs} == {"sac", "slack"}
        assert all(r.test_conditions == ("fixed", "vanilla", "weight", "interaction") for r in runs)
    assert len(experiments["impedance"].seeds) == 5 and experiments["impedance"].test_episodes == 10
    for name, preset in (("precision", "sb3"), ("precision-paper", "paper")):  # benchmarks/precision.py's inputs
        runs = experiments[name].runs()
        assert experiments[name].preset == preset and len(experiments[name].seeds) == 8
        assert {r.config.precision for r in runs} == {"fp32", "bf16"}


@pytest.mark.parametrize(
    "text, message",
    [
        ("[experiments.x\ntasks = 1", "malformed TOML"),
        (VALID.replace("learning_starts", "learning_start"), "unknown key 'learning_start' (did you mean 'learning_starts'?)"),
        (VALID.replace("test_episodes = 5", "test_episode = 5"), "unknown key 'test_episode' (did you mean 'test_episodes'?)"),
        (VALID.replace('"sac", "slack"', '"sac", "slak"'), "unknown method 'slak'"),
        (VALID.replace("steps = 1000", "steps = 0"), "steps = 0 is out of range"),
        (VALID.replace("steps = 1000", "steps = -5"), "steps = -5 is out of range"),
        (VALID.replace("steps = 1000", "steps = 1000\nepisodes = 3"), "either 'steps' or 'episodes'"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\ngamma = 1.5"), "gamma = 1.5 is out of range"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nepsilon_scale = -0.1"), "epsilon_scale = -0.1 is out of range"),
        (VALID.replace("learning_starts = 100", 'learning_starts = "many"'), "learning_starts = 'many': expected an integer"),
        (VALID.replace("learning_starts = 100", 'learning_starts = 100\noptimizer = "sgd"'), "optimizer = 'sgd': expected one of"),
        (VALID.replace('tasks = ["Pendulum-v1", "HopperM"]', 'tasks = ["Pendulum-v1", "HopperM"]\npreset = "papr"'),
         "preset = 'papr'"),
        (VALID.replace("seeds = [0, 1]", "seeds = [0, 1.5]"), "expected a non-empty list of ints"),
        ("[other]\nx = 1\n", "unknown top-level key 'other'"),
        (VALID.replace("learning_starts = 100", 'learning_starts = 100\ntarget_update = "catsoft"'),
         "target_update = 'catsoft': expected one of 'polyak', 'tsoft', 'at-soft', 'cat-soft' (did you mean 'cat-soft'?)"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nl2c2_lambda_min = -0.5"),
         "l2c2_lambda_min = -0.5 is out of range: expected a positive number"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nreward_scale = 0"),
         "reward_scale = 0.0 is out of range: expected a positive number"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nl2c2_critic_scale = -1"),
         "l2c2_critic_scale = -1.0 is out of range: expected a number ≥ 0"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nl2c2_lambda_max = 0.05"),
         "l2c2_lambda_max = 0.05 is out of range: expected a number > l2c2_sigma · l2c2_lambda_min"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\ncatsoft_consolidation = -1.0"),
         "catsoft_consolidation = -1.0 is out of range: expected a number ≥ 0"),
        (VALID.replace("learning_starts = 100", 'learning_starts = 100\nl2c2_policy_distance = "helinger"'),
         "l2c2_policy_distance = 'helinger': expected one of 'hellinger', 'kl' (did you mean 'hellinger'?)"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nadaterm_beta_dof = -0.1"),
         "adaterm_beta_dof = -0.1 is out of range: expected a number in [0, 1]"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\ncatsoft_beta_dof = 1.5"),
         "catsoft_beta_dof = 1.5 is out of range: expected a number in [0, 1]"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nn_step = 0"),
         "n_step = 0 is out of range: expected an integer in [1, 1000]"),
        (VALID.replace("learning_starts = 100", "learning_starts = 100\nn_step = 3\nl2c2 = true"),
         "n_step = 3 is out of range: expected 1 with l2c2 on"),
        (VALID.replace("test_episodes = 5", 'test_episodes = 5\nperturb_squash = "tahn"'),
         "perturb_squash = 'tahn': expected one of 'tanh', 'squareplus' (did you mean 'tanh'?)"),
    ],
)
def test_bad_files_fail_with_one_line_naming_file_and_field(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_experiments(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_experiment_suggests_the_nearest(tmp_path):
    with pytest.raises(ConfigError, match="unknown experiment 'smal' \\(did you mean 'small'\\?\\)"):
        get_experiment(write(tmp_path, VALID), "smal")


def test_missing_file():
    with pytest.raises(ConfigError, match="file not found"):
        load_experiments("/nonexistent/experiments.toml")


def test_set_option_parses_toml_values_and_rejects_unknown_keys():
    assert parse_set_option("learning_starts=1000") == ("learning_starts", 1000)
    assert parse_set_option("lr=1e-3") == ("lr", 1e-3)
    assert parse_set_option("hidden=[64, 64]") == ("hidden", (64, 64))
    assert parse_set_option("optimizer=adaterm") == ("optimizer", "adaterm")
    assert parse_set_option("target_entropy=-2") == ("target_entropy", -2.0)
    with pytest.raises(ConfigError, match="did you mean 'batch_size'"):
        parse_set_option("batchsize=3")
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_set_option("lr")
    with pytest.raises(ConfigError, match="expected an integer"):
        parse_set_option("batch_size=big")


def test_variants_repeat_every_run_with_their_overrides(tmp_path):
    text = VALID + '\n[experiments.small.variants.base]\n\n[experiments.small.variants.adam]\noptimizer = "adam"\nlr = 1e-3\n'
    exp = get_experiment(write(tmp_path, text.replace("[experiments.small]", '[experiments.small]\npreset = "paper"')), "small")
    specs = exp.runs()
    assert len(specs) == 16 and {s.variant for s in specs} == {"base", "adam"}
    adam = [s for s in specs if s.variant == "adam"]
    base = [s for s in specs if s.variant == "base"]
    assert all(s.config.optimizer == "adam" and s.config.lr == 1e-3 for s in adam)
    assert all(s.config.optimizer == "adaterm" for s in base)
    assert len({s.config_hash for s in specs}) == 16
    with pytest.raises(ConfigError, match="variant 'adam'.*unknown key 'optimiser'"):
        load_experiments(write(tmp_path, text.replace('optimizer = "adam"', 'optimiser = "adam"')))


def test_shipped_ablation_switches_each_component():
    from pathlib import Path

    ablation = load_experiments(Path(__file__).resolve().parents[1] / "experiments.toml")["ablation"]
    configs = {s.variant: s.config for s in ablation.runs()}
    full = configs["paper"]
    assert (full.optimizer, full.norm, full.squash, full.target_update, full.l2c2, full.slack_switch) == (
        "adaterm", "rmsnorm", "squareplus", "cat-soft", True, "error")
    assert configs["adam"].optimizer == "adam" and configs["no-norm"].norm == "none"
    assert configs["layernorm"].norm == "layernorm" and configs["tanh"].squash == "tanh"
    assert configs["polyak"].target_update == "polyak" and configs["switch-delta"].slack_switch == "delta"
    assert configs["tsoft"].target_update == "tsoft" and configs["at-soft"].target_update == "at-soft"
    assert configs["no-l2c2"].l2c2 is False
    fixed = configs["at-soft-fixed-nu"]
    assert fixed.target_update == "at-soft" and fixed.catsoft_beta_dof == 1.0  # between t-soft and AT-soft
    two = {"adam": {"optimizer", "lr"}, "at-soft-fixed-nu": {"target_update", "catsoft_beta_dof"}}
    for name, config in configs.items():  # each variant changes what its name says and nothing else
        changed = {f for f in TrainConfig.__dataclass_fields__ if getattr(config, f) != getattr(full, f)}
        assert changed == two.get(name, changed) and len(changed) == (0 if name == "paper" else len(two.get(name, "x"))), \
            (name, changed)
