"""What a new user meets first: `make` lists the targets, `slackrl tasks` lists the tasks, and usage errors answer
before torch, gymnasium or a simulator loads."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from slackrl.cli import app

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "gymnasium", "mujoco", "pybullet")
runner = CliRunner()


def modules_after(code: str) -> set[str]:
    """The heavy modules a fresh interpreter has imported after running ``code``."""
    probe = f"{code}\nimport sys\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, check=True)
    return set(out.stdout.split())


def test_importing_the_cli_imports_no_torch_gymnasium_or_simulator():
    assert modules_after("import slackrl.cli") == set()


def test_a_usage_error_is_found_before_torch_loads(tmp_path):
    """A bad --set value of a named experiment, and a bad --perturb-squash: one line, exit 2, nothing heavy loaded."""
    db = tmp_path / "x.db"
    code = ("from slackrl.cli import app\n"
            "for args in (['train', '-e', 'demo', '--set', 'lr=abc', '--db', {db!r}],"
            " ['eval', '--perturb-squash', 'tanx', '--db', {db!r}]):\n"
            "    try:\n        app(args)\n    except SystemExit as exit:\n        assert exit.code == 2, (args, exit.code)\n"
            ).format(db=str(db))
    assert modules_after(code) == set()
    bad = runner.invoke(app, ["train", "-e", "demo", "--set", "lr=abc", "--db", str(db)])
    assert bad.exit_code == 2 and "--set lr = 'abc': expected a number" in bad.output


def test_an_unknown_task_is_named_first_with_close_ids_and_aliases(tmp_path):
    result = runner.invoke(app, ["train", "--task", "hoper-v4", "--db", str(tmp_path / "x.db")])  # and no budget
    assert result.exit_code == 2
    assert "unknown task 'hoper-v4' (did you mean 'Hopper-v4'" in result.output and "`slackrl tasks`" in result.output
    assert modules_after("from slackrl.train.envs import check_task\ntry:\n    check_task('NoSuchTask-v0')\n"
                         "except Exception:\n    pass") == {"gymnasium"}  # no simulator imported to say so


def test_tasks_lists_ids_aliases_spaces_and_needs():
    result = runner.invoke(app, ["tasks", "Pendulum-v1", "HopperM", "CartPole-v1"])
    assert result.exit_code == 0, result.output
    rows = {line.split("│")[1].strip(): [c.strip() for c in line.split("│")[2:-1]]
            for line in result.output.splitlines() if line.startswith("│")}
    assert rows["Pendulum-v1"][:4] == ["", "Box(1)", "1", "Other"]
    assert rows["Hopper-v4"][:4] == ["HopperM", "Box(3)", "3", "MuJoCo"] and "mujoco" in rows["Hopper-v4"][4]
    assert rows["CartPole-v1"][:3] == ["", "Discrete(2)", "2"]
    unknown = runner.invoke(app, ["tasks", "Pendulm-v1"])
    assert unknown.exit_code == 2 and "did you mean 'Pendulum-v1'" in unknown.output


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_alone_lists_every_described_target():
    described = re.findall(r"^([a-zA-Z_-]+):.*?## (.*)$", (ROOT / "Makefile").read_text(), re.MULTILINE)
    out = subprocess.run(["make", "-s", "--no-print-directory"], capture_output=True, text=True, cwd=ROOT, check=True)
    listed = [line.split(None, 2) for line in out.stdout.splitlines()]
    assert [(target, text) for _, target, text in listed] == described and ("help", described[0][1]) == described[0]
