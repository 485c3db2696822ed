"""precision = "auto": its decision (probe mocked both ways), the warning for slow bf16, and what is stored."""

from __future__ import annotations

import dataclasses
import json
import warnings

import pytest
import torch
from typer.testing import CliRunner

from slackrl import results
from slackrl.algo import precision
from slackrl.algo.precision import resolve_precision
from slackrl.cli import app
from slackrl.config import build_config
from slackrl.errors import SlackrlWarning
from slackrl.experiments import Budget, Experiment
from slackrl.store import StoreWriter, connect


@pytest.fixture
def cpu(monkeypatch):
    """Set what this CPU reports: ``cpu(capability, slowdown)``; the probe's cache is bypassed."""

    def set_cpu(capability: str, slowdown: float) -> None:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(precision, "cpu_bf16_slowdown", lambda: slowdown)

    precision._warn_slow_bf16.cache_clear()
    yield set_cpu
    precision._warn_slow_bf16.cache_clear()


@pytest.mark.parametrize(
    "capability, slowdown, expected",
    [
        ("AVX512", 0.6, "bf16"),  # AMX / AVX512-BF16: bf16 matmuls faster than fp32
        ("AVX512", 4.0, "fp32"),  # AVX-512 without native bf16 (or kernels limited to AVX2 by oneDNN)
        ("AVX2", 0.6, "fp32"),  # an AVX2-only capability never counts, whatever a probe says
        ("DEFAULT", 0.5, "fp32"),
    ],
)
def test_auto_on_cpu_takes_bf16_only_where_it_is_native_and_fast(cpu, capability, slowdown, expected):
    cpu(capability, slowdown)
    assert resolve_precision("auto", "cpu") == expected


def test_auto_on_cuda_follows_the_devices_bf16_support(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision("auto", "cuda") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", "cuda") == "fp32"


def test_explicit_choices_are_kept_and_slow_bf16_warns_once_with_the_slowdown(cpu):
    cpu("AVX2", 19.0)
    assert resolve_precision("fp32", "cpu") == "fp32"
    with pytest.warns(SlackrlWarning, match=r"19\.0x slower than fp32"):
        assert resolve_precision("bf16", "cpu") == "bf16"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_precision("bf16", "cpu") == "bf16"  # once per process
    cpu("AVX512", 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_precision("bf16", "cpu") == "bf16"  # native: no warning


def test_the_probe_measures_a_positive_ratio():
    ratio = precision.cpu_bf16_slowdown()
    assert 0 < ratio < 1000


def test_auto_is_the_default_and_the_hash_covers_what_was_asked():
    asked = Experiment("p", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    assert asked.config.precision == "auto"
    assert json.loads(json.dumps(asked.resolved()))["train"]["precision"] == "auto"
    fp32 = dataclasses.replace(asked, config=build_config("sb3", {"precision": "fp32"}))
    assert fp32.config_hash != asked.config_hash


def _finish(writer: StoreWriter, run_id: int) -> None:
    from slackrl.records import RunFinished, RunStarted

    writer.write([RunStarted(run_id, precision="fp32"), RunFinished(run_id, policy_path="p.pt")])


def test_finished_runs_of_the_old_fp32_default_are_not_trained_again():
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    new = Experiment("e", ("Pendulum-v1",), ("sac",), (0, 1), Budget("steps", 10))
    old = dataclasses.replace(new, overrides={"precision": "fp32"})  # what the old default resolved to
    old_rows = writer.register(old, old.runs())
    _finish(writer, old_rows[0].run_id)  # seed 0 finished under the old default; seed 1 never finished
    rows = writer.register(new, new.runs())
    assert rows[0].run_id == old_rows[0].run_id and rows[0].status == "finished"
    assert rows[1].run_id not in {r.run_id for r in old_rows} and rows[1].status == "pending"
    assert conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 3
    # an explicit fp32 is its own config, and an explicit bf16 never adopts fp32 runs
    bf16 = dataclasses.replace(new, overrides={"precision": "bf16"})
    assert writer.register(bf16, bf16.runs())[0].status == "pending"


def test_the_resolved_precision_is_stored_and_shown(tmp_path):
    db = str(tmp_path / "p.db")
    result = CliRunner().invoke(app, ["train", "--task", "Pendulum-v1", "--method", "sac", "--steps", "250",
                                      "--set", "learning_starts=200", "--set", "hidden=[16,16]", "--set",
                                      "batch_size=16", "--db", db, "--quiet", "--workers", "1"])
    assert result.exit_code == 0, result.output
    run = results.runs(db).iloc[0]
    assert run.config["train"]["precision"] == "auto"
    assert run.precision == resolve_precision("auto", "cpu")
    table = CliRunner().invoke(app, ["runs", "--db", db], terminal_width=250)
    assert f"auto → {run.precision}" in table.output


COLOR_RELEASE = ("exploration_color",)
"""The field of the newest release: the exploration noise's colour (every run before explored with white noise)."""
REWARD_SCALE_RELEASE = (*COLOR_RELEASE, "reward_scale")
"""The fields of the releases since the one that scaled rewards (every run before learnt from the task's rewards)."""
CRITICS_RELEASE = (*REWARD_SCALE_RELEASE, "critics")
"""The fields of the releases since the one that counted the critics (every run before had SAC's twins)."""
N_STEP_RELEASE = (*CRITICS_RELEASE, "n_step_entropy", "n_step")
"""The fields of the releases since the one that gave the critics n-step targets: that one, the one that gave n-step
targets their entropy bonuses in between, and the newest."""
NU_RELEASE = (*N_STEP_RELEASE, "adaterm_beta_dof", "catsoft_beta_dof", "l2c2_policy_distance", "compile")
"""The fields of the release that kept ν in float64 and gave L2C2 its Hellinger distance, and of those since."""


def test_runs_of_the_release_before_n_step_targets_are_adopted_unless_they_set_n_step():
    """Every run of that release was one-step: its runs are this release's at n_step = 1, and only there."""
    from slackrl.experiments import config_hash

    base = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    for n_step, adopted in ((1, True), (3, False)):
        spec = dataclasses.replace(base, config=build_config("sb3", {"n_step": n_step}))
        old = spec.resolved()
        for name in (*CRITICS_RELEASE, "n_step", "n_step_entropy"):
            del old["train"][name]
        assert (config_hash(old) in spec.earlier_config_hashes) is adopted, n_step


def test_n_step_runs_of_the_release_without_the_bonuses_in_between_are_adopted_only_without_them():
    """That release's n-step targets kept only the bootstrap's entropy bonus: its n_step = 3 runs are this release's
    with n_step_entropy off, not on; at n_step = 1 the field acts not at all, so either value is that release's run."""
    from slackrl.experiments import config_hash

    base = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    for n_step, entropy, adopted in ((3, False, True), (3, True, False), (1, True, True), (1, False, True)):
        spec = dataclasses.replace(base, config=build_config("sb3", {"n_step": n_step, "n_step_entropy": entropy}))
        old = spec.resolved()
        for name in (*CRITICS_RELEASE, "n_step_entropy"):
            del old["train"][name]
        assert (config_hash(old) in spec.earlier_config_hashes) is adopted, (n_step, entropy)


def test_runs_of_the_release_before_the_critics_field_are_adopted_only_at_two_critics():
    """Every run of that release had SAC's twin critics: its runs are this release's at critics = 2, and only there."""
    from slackrl.experiments import config_hash

    base = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    for critics, adopted in ((2, True), (1, False), (4, False)):
        spec = dataclasses.replace(base, config=build_config("sb3", {"critics": critics}))
        old = spec.resolved()
        for name in CRITICS_RELEASE:
            del old["train"][name]
        assert (config_hash(old) in spec.earlier_config_hashes) is adopted, critics


@pytest.mark.parametrize("field, release, values", [
    ("reward_scale", REWARD_SCALE_RELEASE, ((1.0, True), (10.0, False), (0.1, False))),
    ("exploration_color", COLOR_RELEASE, ((0.0, True), (1.0, False), (2.0, False))),
])
def test_runs_of_the_release_before_a_float_field_are_adopted_only_at_its_old_value(field, release, values):
    """Every run of the release before the reward scale learnt from the task's own rewards, and every run of the one
    before the colour explored with white noise: their runs are this release's at reward_scale = 1 and
    exploration_color = 0, and only there."""
    from slackrl.experiments import config_hash

    base = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    for value, adopted in values:
        spec = dataclasses.replace(base, config=build_config("sb3", {field: value}))
        old = spec.resolved()
        for name in release:
            del old["train"][name]
        assert (config_hash(old) in spec.earlier_config_hashes) is adopted, value


def test_runs_of_the_release_before_float64_nu_are_adopted_only_where_they_train_alike():
    """That release kept ν in float32, where it did not move, and measured L2C2's policy change by the KL: its runs
    with Adam and Polyak averaging (and L2C2 off, or on with the KL) are this release's; AdaTerm, AT-/CAT-soft and
    L2C2 with the Hellinger distance are other runs."""
    from slackrl.experiments import config_hash

    def release_before(spec):
        old = spec.resolved()
        for name in NU_RELEASE:
            del old["train"][name]
        return config_hash(old)

    base = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    same = [{}, {"l2c2": True, "l2c2_policy_distance": "kl"}, {"adaterm_beta_dof": 0.5}, {"tsoft_nu": 2.0}]
    other = [{"optimizer": "adaterm"}, {"target_update": "at-soft"}, {"target_update": "cat-soft"}, {"l2c2": True}]
    for overrides, adopted in [(o, True) for o in same] + [(o, False) for o in other]:
        spec = dataclasses.replace(base, config=build_config("sb3", overrides))
        assert (release_before(spec) in spec.earlier_config_hashes) is adopted, overrides


def test_a_run_registered_by_the_previous_release_is_found_again():
    """The stored config JSON of the release before the L2C2/CAT-soft fields (no perturb_squash, precision fp32,
    nor the later target_entropy_fraction): the same run under today's defaults adopts it when finished."""
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    spec = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    old = spec.resolved()
    for name in ("catsoft_consolidation", "l2c2", "l2c2_sigma", "l2c2_lambda_max", "l2c2_lambda_min", "l2c2_critic_scale",
                 "target_entropy_fraction", "catsoft_sigma2_init",  # these two came later still, and then the ν rates
                 *NU_RELEASE):
        del old["train"][name]
    del old["test"]["perturb_squash"]
    old["train"]["precision"] = "fp32"
    from slackrl.experiments import config_hash

    conn.execute("INSERT INTO experiments (name, description, config, created_at, updated_at) VALUES ('e', '', '{}', 't', 't')")
    conn.execute("INSERT INTO runs (experiment, task, method, seed, config_hash, config, package_version, status,"
                 " created_at) VALUES ('e', 'Pendulum-v1', 'sac', 0, ?, ?, '0', 'finished', 't')",
                 (config_hash(old), json.dumps(old)))
    assert config_hash(old) in spec.earlier_config_hashes
    rows = writer.register(Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)), [spec])
    assert rows[0].run_id == 1 and rows[0].status == "finished"
    l2c2 = dataclasses.replace(spec, config=build_config("sb3", {"l2c2": True}))
    assert config_hash(old) not in l2c2.earlier_config_hashes  # L2C2 on trains another run


def test_an_at_soft_run_of_the_release_before_catsoft_sigma2_init_is_not_adopted():
    """That release started AT-soft's σ² at the first deviation: its at-soft/cat-soft runs are other runs; its
    Polyak runs are the same."""
    from slackrl.experiments import config_hash

    def previous_release_hash(spec):
        old = spec.resolved()
        for name in ("target_entropy_fraction", "catsoft_sigma2_init", *NU_RELEASE):
            del old["train"][name]
        return config_hash(old)

    polyak = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    assert previous_release_hash(polyak) in polyak.earlier_config_hashes
    for rule in ("at-soft", "cat-soft"):
        spec = dataclasses.replace(polyak, config=build_config("sb3", {"target_update": rule}))
        assert previous_release_hash(spec) not in spec.earlier_config_hashes, rule
