"""Threads per worker from the CPUs a process may use; --threads; OpenMP's wait policy; the compile cache folder."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.train import runtime
from slackrl.train.runtime import CpuAllowance, cgroup_cpu_quota, slurm_cpus, thread_plan, usable_cpus


def cgroup(tmp_path, v2: str | None = None, v1: tuple[str, str] | None = None):
    """A fake /sys/fs/cgroup with a v2 cpu.max or a v1 cpu/cpu.cfs_quota_us and cpu.cfs_period_us."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    if v2 is not None:
        (tmp_path / "cpu.max").write_text(v2 + "\n")
    if v1 is not None:
        (tmp_path / "cpu").mkdir()
        (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text(v1[0] + "\n")
        (tmp_path / "cpu" / "cpu.cfs_period_us").write_text(v1[1] + "\n")
    return tmp_path


def test_the_cgroup_quota_is_read_from_either_cgroup_version(tmp_path):
    assert cgroup_cpu_quota(cgroup(tmp_path / "a", v2="150000 100000")) == 1.5
    assert cgroup_cpu_quota(cgroup(tmp_path / "b", v2="max 100000")) is None  # no limit
    assert cgroup_cpu_quota(cgroup(tmp_path / "c", v1=("300000", "100000"))) == 3.0
    assert cgroup_cpu_quota(cgroup(tmp_path / "d", v1=("-1", "100000"))) is None  # v1's "no limit"
    assert cgroup_cpu_quota(tmp_path / "missing") is None
    assert cgroup_cpu_quota(cgroup(tmp_path / "e", v2="garbage")) is None


def test_slurm_cpus_per_task_is_read_only_when_a_positive_integer():
    assert slurm_cpus({"SLURM_CPUS_PER_TASK": "4"}) == 4
    assert slurm_cpus({}) is None and slurm_cpus({"SLURM_CPUS_PER_TASK": "0"}) is None
    assert slurm_cpus({"SLURM_CPUS_PER_TASK": "two"}) is None


def test_the_fewest_cpus_any_limit_leaves_win(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    root = cgroup(tmp_path / "q", v2="250000 100000")
    assert usable_cpus(tmp_path / "none", {}) == CpuAllowance(8, "affinity mask")
    assert usable_cpus(root, {}) == CpuAllowance(2, "cgroup CPU quota")  # 2.5 CPUs of time: 2 busy threads
    assert usable_cpus(root, {"SLURM_CPUS_PER_TASK": "1"}) == CpuAllowance(1, "Slurm allocation")
    half = cgroup(tmp_path / "h", v2="50000 100000")
    assert usable_cpus(half, {}) == CpuAllowance(1, "cgroup CPU quota")  # never 0


def test_threads_are_the_usable_cpus_shared_among_the_workers_unless_given():
    eight = CpuAllowance(8, "affinity mask")
    assert thread_plan(2, None, eight) == (4, "2 worker(s) × 4 torch thread(s): 8 usable CPU(s), set by the affinity mask")
    assert thread_plan(3, None, eight)[0] == 2 and thread_plan(16, None, eight)[0] == 1
    assert thread_plan(2, 5, eight) == (5, "2 worker(s) × 5 torch thread(s) (--threads 5)")


@pytest.mark.slow
def test_train_prints_its_thread_choice_and_refuses_a_bad_thread_count(tmp_path, one_torch_thread):
    db = str(tmp_path / "t.db")
    bad = CliRunner().invoke(app, ["train", "--task", "Pendulum-v1", "--steps", "5", "--db", db, "--threads", "0",
                                   "--quiet"])
    assert bad.exit_code != 0 and "--threads 0: expected a positive integer" in bad.output
    assert not os.path.exists(db)  # refused before anything was written
    ok = CliRunner().invoke(app, ["train", "--task", "Pendulum-v1", "--method", "sac", "--steps", "5", "--db", db,
                                  "--threads", "1", "--quiet"])
    assert ok.exit_code == 0, ok.output
    assert "1 worker(s) × 1 torch thread(s) (--threads 1)" in ok.output


@pytest.mark.slow
def test_openmp_threads_wait_passively_unless_the_user_chose_a_policy():
    code = "from slackrl.train.runtime import prefer_passive_waits; import os; print(prefer_passive_waits(), os.environ.get('OMP_WAIT_POLICY'))"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "PASSIVE"]
    out = subprocess.run([sys.executable, "-c", code], env=env | {"OMP_WAIT_POLICY": "active"}, capture_output=True,
                         text=True, check=True)
    assert out.stdout.split() == ["False", "active"]
    late = "import torch\n" + code  # after torch has loaded OpenMP the variable would not be read: left alone
    out = subprocess.run([sys.executable, "-c", late], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "None"]


def test_the_compile_cache_goes_under_the_storage_folder_unless_the_user_set_one(tmp_path, monkeypatch):
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setattr(runtime, "_cache_set_here", None)
    assert runtime.use_compile_cache(tmp_path / "a") == tmp_path / "a" / "compile-cache"
    assert runtime.use_compile_cache(tmp_path / "b") == tmp_path / "b" / "compile-cache"  # ours: follows the run
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert runtime.use_compile_cache(tmp_path / "c") == tmp_path / "mine"
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")


def test_inductors_own_default_in_the_variable_does_not_count_as_the_users_choice(tmp_path):
    # importing torch._dynamo writes inductor's fallback folder (/tmp/torchinductor_<user>) into
    # TORCHINDUCTOR_CACHE_DIR; the run's storage folder must still win over it, as over an unset variable
    code = ("import os, sys, torch._dynamo\n"
            "from slackrl.train.runtime import inductor_default_cache, use_compile_cache\n"
            "print(os.environ['TORCHINDUCTOR_CACHE_DIR'] == inductor_default_cache())\n"
            "print(use_compile_cache(sys.argv[1]))\n")
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")], env=env, capture_output=True,
                         text=True, check=True)
    assert out.stdout.split() == ["True", str(tmp_path / "run" / "compile-cache")]
