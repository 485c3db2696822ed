"""The throughput benchmark's arithmetic and memory probe, on hand-made samples (no training)."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
throughput_py = pytest.importorskip("throughput")


def linear_run(t_start: float, rate: float, first: int, last: int, every: int) -> list[tuple[float, int]]:
    """Samples (time, env step) of a run going at ``rate`` steps/s, one sample each ``every`` steps."""
    return [(t_start + (s - first) / rate, s) for s in range(first, last + 1, every)]


WINDOW = throughput_py.Window(start=1500, end=4500)


def test_side_by_side_runs_are_summed_over_their_common_window():
    # 100 and 50 steps/s from t = 0; the second's samples are offset by half a sample interval
    runs = [linear_run(0.0, 100.0, 1000, 4500, 100), linear_run(1.0, 50.0, 1050, 4500, 50)]
    out = throughput_py.throughput(runs, WINDOW)
    assert out["how"].startswith("common window")
    assert out["env_rate"] == pytest.approx(150.0)
    assert out["per_run_median"] == pytest.approx(75.0)


def test_steps_outside_the_window_do_not_count():
    # 1000 steps/s before the window opens (random actions, no updates), 20 steps/s inside it
    fast = [(s / 1000.0, s) for s in range(0, 1501, 100)]
    slow = [(1.5 + (s - 1500) / 20.0, s) for s in range(1600, 4501, 100)]
    out = throughput_py.throughput([fast + slow], WINDOW)
    assert out["env_rate"] == pytest.approx(20.0)


def test_runs_one_after_another_fall_back_to_the_span():
    # two groups that could not train side by side: 3000 steps each at 100 steps/s, the second after the first
    first = linear_run(0.0, 100.0, 1500, 4500, 100)
    second = linear_run(30.0, 100.0, 1500, 4500, 100)
    out = throughput_py.throughput([first, second], WINDOW)
    assert out["how"].startswith("span")
    assert out["env_rate"] == pytest.approx(6000 / 60.0)


def test_no_samples_in_the_window_is_nan_not_an_error():
    out = throughput_py.throughput([[(0.0, 10), (1.0, 20)]], WINDOW)
    assert out["runs"] == 0 and out["env_rate"] != out["env_rate"]


def test_sb3_best_is_the_faster_layout_of_the_same_isa():
    results = {("native", "sb3-1proc"): {"updates_rate": 80.0}, ("native", "sb3-nproc"): {"updates_rate": 130.0},
               ("avx2", "sb3-1proc"): {"updates_rate": 70.0}}
    assert throughput_py.reference(results, "native", "sb3-best") == ("sb3-nproc", 130.0)
    assert throughput_py.reference(results, "avx2", "sb3-best") == ("sb3-1proc", 70.0)
    assert throughput_py.reference(results, "avx2", "slackrl-m1") == (None, None)


def test_every_other_round_runs_the_cases_in_reverse():
    order = throughput_py.round_schedule(["a", "b", "c"], ["native", "avx2"], 3)
    assert order == [("native", "a"), ("native", "b"), ("native", "c"), ("avx2", "a"), ("avx2", "b"), ("avx2", "c"),
                     ("native", "c"), ("native", "b"), ("native", "a"), ("avx2", "c"), ("avx2", "b"), ("avx2", "a"),
                     ("native", "a"), ("native", "b"), ("native", "c"), ("avx2", "a"), ("avx2", "b"), ("avx2", "c")]


def test_ratio_over_rounds_is_the_median_of_each_rounds_ratio():
    # the machine ran ~30 % slower in round 2: per round 128/100, 100/70, 150/110 = 1.28, 1.43, 1.36
    ratio, per_round = throughput_py.paired_ratio([128.0, 100.0, 150.0], [100.0, 70.0, 110.0])
    assert per_round == pytest.approx([1.28, 10 / 7, 15 / 11])
    assert ratio == pytest.approx(15 / 11)  # the ratio of the medians would be 128 / 100


def test_rounds_that_cannot_be_paired_fall_back_to_the_ratio_of_medians():
    ratio, per_round = throughput_py.paired_ratio([150.0, 60.0], [100.0, 50.0, 120.0])
    assert per_round == [] and ratio == pytest.approx(105.0 / 100.0)


def test_a_target_is_judged_on_the_paired_rounds():
    def case(rates: list[float]) -> dict:
        return {"round_rates": rates, "updates_rate": sorted(rates)[1], "isa": "AVX2", "over": 300 * 2**20,
                "worst": {"role": "driver"}}

    results = {("avx2", "slackrl-m1"): case([128.0, 100.0, 150.0]), ("avx2", "sb3-1proc"): case([100.0, 70.0, 110.0])}
    labels = {"slackrl-m1": "slackrl, M = 1", "sb3-1proc": "SB3 SAC, 1 process"}
    args = throughput_py.parse_args(["--cases", "slackrl-m1,sb3-1proc"])
    line = next(x for x in throughput_py.target_lines(args, labels, results, ["avx2"]) if "one member" in x)
    assert line.startswith("- **PASS** [AVX2] one member fp32 ≥ 1.3 × SB3 1 process: 1.36×")  # 1.28× unpaired
    assert "1.28×, 1.43×, 1.36×" in line


def test_children_peak_rss_counts_a_reaped_child():
    # a fresh interpreter, so that no earlier child of this test process sets the maximum
    script = (
        "import multiprocessing as mp\n"
        "from memory import children_peak_rss, reap_children, MB\n"
        "def hold():\n"
        "    b = bytearray(200 * MB)\n"
        "    b[::4096] = b'x' * len(b[::4096])\n"
        "if __name__ == '__main__':\n"
        "    mp.get_context('fork').Process(target=hold).start()\n"
        "    assert reap_children(60)\n"
        "    print(children_peak_rss() // MB)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=BENCH, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert 200 <= int(out.stdout) < 200 + 100


# ----------------------------------------------------------------------------- the GPU script, on a CPU
GPU_SCRIPT = [sys.executable, str(BENCH / "gpu.py")]


@pytest.mark.slow
def test_the_gpu_script_refuses_what_it_cannot_run_here():
    import torch

    if not torch.cuda.is_available():
        out = subprocess.run(GPU_SCRIPT + ["--no-markdown"], capture_output=True, text=True)
        assert out.returncode == 2 and "--device cuda: no CUDA device is available" in out.stderr
    out = subprocess.run(GPU_SCRIPT + ["--device", "cpu", "--variants", "cudagraphs", "--no-markdown"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "--variants cudagraphs needs --device cuda" in out.stderr
    out = subprocess.run(GPU_SCRIPT + ["--device", "cpu", "--variants", "eager,graphs"], capture_output=True, text=True)
    assert out.returncode == 2 and "--variants graphs: expected some of eager, compiled, cudagraphs" in out.stderr


@pytest.mark.slow
def test_the_gpu_script_runs_on_a_cpu_up_to_the_cuda_graphs(tmp_path):
    """Everything `make bench-gpu` does but on the CPU and small: train, eval and report end to end, and the eager
    update timed and profiled (aten calls counted, as CUDA kernel launches are on a GPU)."""
    out = subprocess.run(GPU_SCRIPT + ["--device", "cpu", "--task", "Pendulum-v1", "--steps", "60", "--test-episodes",
                                       "1", "--members", "2", "--updates", "2", "--profiled", "1", "--variants", "eager",
                                       "--markdown", str(tmp_path / "b.md")], capture_output=True, text=True,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    text = (tmp_path / "b.md").read_text()
    assert "train: 2-member Pendulum-v1 group, 60 env steps on cpu" in text and "report:" in text
    row = next(line for line in text.splitlines() if line.startswith("| eager |"))
    calls = float(row.split("|")[3])
    assert calls > 100  # an update is hundreds of aten calls: the count is the profiler's, not a placeholder



def test_the_report_says_whether_compile_auto_picked_the_faster_of_each_pair():
    labels = {n: n for n in throughput_py.CASES}
    results = {("native", "slackrl-m1"): {"updates_rate": 100.0, "isa": "AVX2"},
               ("native", "slackrl-m1-compiled"): {"updates_rate": 85.0, "isa": "AVX2", "auto_compile": "off"},
               ("native", "slackrl-m1-paper"): {"updates_rate": 40.0, "isa": "AVX2"},
               ("native", "slackrl-m1-paper-compiled"): {"updates_rate": 52.0, "isa": "AVX2", "auto_compile": "off"}}
    lines = throughput_py.auto_lines(labels, results, "native")
    assert len(lines) == 2  # the sweep pair was not measured
    assert lines[0].startswith("- **PASS** [AVX2] compile = \"auto\" for slackrl-m1: picks 'off'")
    assert lines[1].startswith("- **FAIL** [AVX2] compile = \"auto\" for slackrl-m1-paper: picks 'off'")
    assert "'on' is the faster" in lines[1]


def test_a_compiled_process_may_hold_more_memory_above_its_buffers():
    assert throughput_py.headroom({"compile": "on"}) == 550 * throughput_py.MB
    assert throughput_py.headroom({"compile": "off"}) == throughput_py.headroom({}) == 400 * throughput_py.MB


def test_an_inductor_option_is_set_from_its_text_and_an_unknown_one_is_refused():
    import torch._inductor.config as inductor_config
    from compiled_update import set_inductor_options

    saved = (inductor_config.cpp_wrapper, inductor_config.cpp.simdlen)
    try:
        applied = set_inductor_options(["cpp_wrapper=true", "cpp.simdlen=256"])
        assert applied == {"cpp_wrapper": True, "cpp.simdlen": 256}
        assert inductor_config.cpp_wrapper is True and inductor_config.cpp.simdlen == 256
    finally:
        inductor_config.cpp_wrapper, inductor_config.cpp.simdlen = saved
    with pytest.raises(SystemExit, match="has no 'cpp.no_such_option'"):
        set_inductor_options(["cpp.no_such_option=1"])
    with pytest.raises(SystemExit, match="expected KEY=VALUE"):
        set_inductor_options(["cpp_wrapper"])


def test_the_impedance_check_trains_with_each_config_override_it_is_given():
    from impedance import command_line, train_arguments

    args = command_line().parse_args(["--episodes", "5", "--set", "squash=squareplus", "--set", "l2c2=true"])
    assert train_arguments(args) == ["--episodes", "5", "--set", "squash=squareplus", "--set", "l2c2=true"]
    assert train_arguments(command_line().parse_args(["--group-size", "3"])) == ["--group-size", "3"]
    assert train_arguments(command_line().parse_args(["--preset", "paper"])) == ["--preset", "paper"]
    with pytest.raises(SystemExit):
        command_line().parse_args(["--preset", "zoo"])


def test_the_impedance_check_needs_both_methods_at_the_best_constant_and_says_how_far_each_got():
    import pandas as pd
    from impedance import vanilla_check

    def table(sac: float, slack: float) -> pd.DataFrame:
        return pd.DataFrame({"test": ["vanilla"] * 3 + ["weight"], "method": ["fixed", "sac", "slack", "sac"],
                             "episode_return_mean": [-54.10, sac, slack, 99.0]})

    ok, text = vanilla_check(table(18.00, 27.33), 46.99)  # the 60-episode run: (18 + 54.1) / (46.99 + 54.1) = 71 %
    assert not ok and "SAC 71%" in text and "Proposal 81%" in text and "SAC 18.00, Proposal 27.33;" in text
    assert vanilla_check(table(47.0, 50.0), 46.99)[0]
    assert not vanilla_check(table(47.0, 46.0), 46.99)[0]
    ok, text = vanilla_check(table(47.0, 50.0).iloc[[0, 1]], 46.99)
    assert not ok and text == "no Vanilla tests of slack"


def test_the_impedance_check_gives_each_seeds_share_of_the_gap_against_its_own_trajectories():
    import pandas as pd
    from impedance import gap_closed_per_seed

    returns = {"fixed": [-50, -30, 0, 0], "sac": [10, 30, 25, 25], "slack": [40, 40, 60, 40]}
    tests = pd.DataFrame([{"kind": "vanilla", "method": m, "seed": seed, "episode": episode, "episode_return": r}
                          for m, values in returns.items()
                          for (seed, episode), r in zip([(0, 0), (0, 1), (1, 0), (1, 1)], values)]
                         + [{"kind": "weight", "method": "sac", "seed": 0, "episode": 0, "episode_return": 999.0}])
    best = pd.Series([50.0, 50.0, 40.0, 60.0],
                     index=pd.MultiIndex.from_tuples([(0, 0), (0, 1), (1, 0), (1, 1)], names=["seed", "episode"]))
    # seed 0: (20 + 40) / (50 + 40) = 67 %, (40 + 40) / 90 = 89 %; seed 1: 25 / 50 = 50 %, 50 / 50 = 100 %
    assert gap_closed_per_seed(tests, best).endswith(": SAC 67%, 50%; Proposal 89%, 100%")
    assert gap_closed_per_seed(tests[tests["method"] != "slack"], best).endswith("; Proposal no Vanilla tests")


def test_holding_one_gain_replaces_only_its_three_actions_with_the_step_towards_the_held_value():
    import numpy as np
    from impedance import GainsHeld

    from slackrl.tasks.impedance import OBS_LAYOUT

    class Policy:
        def __call__(self, obs):
            return np.full(6, 0.25)

        def log_prob(self, replaced_by):
            return -1.5

    obs = np.zeros(32)
    obs[OBS_LAYOUT["k_p"]], obs[OBS_LAYOUT["k_d"]] = 0.5, 0.5  # k_p 50, k_d 5 on every axis
    # a step may move k_d by 5 % of 10 = 0.5 and k_p by 5: k_d 5 -> 4.8 is -0.4 of a step, 5 -> 2 is beyond one
    # step (clipped at -1); k_p 50 -> 52 is +0.4 of a step
    assert np.allclose(GainsHeld(Policy(), k_d=4.8)(obs), [0.25] * 3 + [-0.4] * 3)
    assert np.allclose(GainsHeld(Policy(), k_d=2.0)(obs), [0.25] * 3 + [-1.0] * 3)
    assert np.allclose(GainsHeld(Policy(), k_p=52.0)(obs), [0.4] * 3 + [0.25] * 3)
    assert GainsHeld(Policy(), k_d=2.0).log_prob(None) == -1.5  # scored by the wrapped policy


def test_a_deviation_replaces_the_damping_actions_of_its_window_only_and_starts_again_each_episode():
    import numpy as np
    from impedance import GainsHeld

    from slackrl.tasks.impedance import OBS_LAYOUT

    class Policy:
        def __init__(self):
            self.seeds = []

        def __call__(self, obs):
            return np.full(6, 0.25)

        def start_episode(self, seed):
            self.seeds.append(seed)

    obs = np.zeros(32)
    obs[OBS_LAYOUT["k_p"]], obs[OBS_LAYOUT["k_d"]] = 0.5, 0.5  # k_d 5: the step towards 2 is clipped at -1
    own, towards = [0.25] * 6, [0.25] * 3 + [-1.0] * 3
    inner = Policy()
    deviated = GainsHeld(inner, k_d=2.0, steps=range(1, 3))
    for episode_seed in (7, 8):
        deviated.start_episode(episode_seed)
        assert [list(deviated(obs)) for _ in range(4)] == [own, towards, towards, own]
    assert inner.seeds == [7, 8]  # the wrapped policy hears of each episode too


def test_the_damping_field_of_a_policy_that_always_raises_k_d_sits_at_the_upper_bound_pushing_into_it():
    import numpy as np
    from impedance import damping_field, damping_field_table

    class Policy:
        def __call__(self, obs):
            return np.array([0.0] * 3 + [1.0] * 3)

    k_d, action = damping_field(Policy(), "ImpedanceM", 0, 1)
    # k_d starts at 5 and rises by a step of 0.5 per control step: 10 from the eleventh of the 1000 steps on
    assert k_d.shape == action.shape == (3000,) and np.allclose(k_d[:3 * 11:3], [5 + 0.5 * t for t in range(10)] + [10])
    row = damping_field_table({"slack": (k_d, action)}).splitlines()[2].split("|")
    assert row[6].strip() == "99.0, +1.00"  # above 9.5: 990 of the 1000 steps, all raising k_d
    assert row[2].strip() == "0.0, –" and row[8].strip() == "100"  # never near 0; at the bound always pushing


def test_under_target_gains_the_damping_field_gives_the_change_the_target_asks_for():
    import numpy as np
    from impedance import GainsHeld, damping_field, task_action_mode

    class Policy:
        def __call__(self, obs):
            return np.array([0.0] * 3 + [-0.6] * 3)  # k_d's target: 2 N s/m

    k_d, change = damping_field(Policy(), "VariableImpedanceTarget-v0", 0, 1)
    # k_d starts at 5 and closes 5 % of its distance to 2 per step: 2 + 3 · 0.95^t; the change asked for is the
    # distance over the maximum, (2 − k_d) / 10, in units of the largest step (−0.3 at the start)
    expected = 2.0 + 3.0 * 0.95 ** np.arange(4)
    np.testing.assert_allclose(k_d[:12:3], expected, atol=1e-4)
    np.testing.assert_allclose(change[:12:3], (2.0 - expected) / 10.0, atol=1e-5)
    assert task_action_mode("ImpedanceM") == "rate" and task_action_mode("VariableImpedanceTarget-v0") == "target"
    held = GainsHeld(Policy(), k_p=85.0, action_mode="target")  # its k_p actions name 85 of 100 N/m
    np.testing.assert_allclose(held(np.zeros(32, dtype=np.float32)), [0.7] * 3 + [-0.6] * 3)


def test_the_impedance_check_leaves_out_the_two_gain_diagnoses_for_a_task_that_holds_one():
    from impedance import HELD_GAIN_NOTE, holds_a_gain, section

    assert holds_a_gain("VariableImpedanceDampingOnly-v0") and holds_a_gain("VariableImpedanceStiffnessOnly-v0")
    assert not holds_a_gain("ImpedanceM") and not holds_a_gain("VariableImpedanceTarget-v0")
    entry = section("impedance-small-damping-only", "python benchmarks/impedance.py", "3 seeds", "| table |",
                    "verdict", False, "| curve |", "", "", task="VariableImpedanceDampingOnly-v0", note=HELD_GAIN_NOTE)
    assert HELD_GAIN_NOTE in entry and "| table |" in entry and "| curve |" in entry
    assert "Where the Vanilla return is lost" not in entry and "The Weight test, diagnosed" not in entry
    full = section("impedance-small", "python benchmarks/impedance.py", "3 seeds", "| table |", "verdict", False,
                   "| curve |", "| gains |", "| weight |")
    assert "Where the Vanilla return is lost" in full and "| weight |" in full and HELD_GAIN_NOTE not in full


def test_only_the_papers_task_under_its_experiments_own_learner_speaks_for_the_robot_study():
    from impedance import command_line, is_the_study

    plain, budget = command_line().parse_args([]), command_line().parse_args(["--episodes", "120"])
    assert is_the_study(["ImpedanceM"], plain) and is_the_study(["VariableImpedance-v0"], budget)
    assert not is_the_study(["ImpedanceM"], command_line().parse_args(["--set", "gamma=0.995"]))
    assert is_the_study(["ImpedanceM"], command_line().parse_args(["--set", "checkpoint_every=10"]))
    assert not is_the_study(["ImpedanceM"], command_line().parse_args(["--set", "checkpoint_every=10",
                                                                        "--set", "batch_size=1024"]))
    assert not is_the_study(["ImpedanceM"], command_line().parse_args(["--preset", "paper"]))
    for variant in ("VariableImpedanceDampingOnly-v0", "VariableImpedanceStiffnessOnly-v0", "VariableImpedanceTarget-v0"):
        assert not is_the_study([variant], plain), variant


def test_the_worker_memory_breakdown_reads_each_stage_of_a_fresh_worker():
    from worker_memory import table

    done = subprocess.run([sys.executable, str(BENCH / "worker_memory.py"), "--preset", "sb3", "--members", "1",
                           "--updates", "3", "--modes", "eager", "--no-markdown"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.split("|")[1].strip(): float(line.split("|")[2]) for line in done.stdout.splitlines()
            if line.startswith("| ") and line.split("|")[2].strip().replace(".", "").isdigit()}
    assert list(rows)[0] == "torch imported" and "peak over the next 3 updates" in rows
    assert rows["torch imported"] > 50  # torch's own libraries, in any build
    # the peaks are of their own stages (VmHWM reset before each), and an update allocates what the learner lacks
    assert rows["peak over the next 3 updates"] > rows["learner of 1 member(s) built"] > rows["torch imported"]
    # a stage a mode lacks is a dash, not a number
    lines = table({"eager": [("a", 1.0), ("c", 4.0)], "compiled": [("a", 2.0), ("b", 3.0), ("c", 5.0)]})
    assert lines[2:] == ["| a | 1 | 2 |", "| b | — | 3 |", "| c | 4 | 5 |"]
    bad = subprocess.run([sys.executable, str(BENCH / "worker_memory.py"), "--modes", "jit"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode != 0 and "--modes 'jit': expected some of eager, compiled" in bad.stderr


def test_the_damping_of_a_traced_episode_is_its_mean_and_its_share_of_axis_steps_next_to_a_bound():
    from types import SimpleNamespace

    from impedance import damping

    # k_d on x: 0.2 and 9.8 (within 0.5, one step, of the bounds 0 and 10), y: 2 and 2, z: 5 and 0.5 (not within)
    episode = SimpleNamespace(trace={"k_d_x": [0.2, 9.8], "k_d_y": [2.0, 2.0], "k_d_z": [5.0, 0.5]})
    mean, at_bound = damping(episode)
    assert mean == pytest.approx((0.2 + 9.8 + 2 + 2 + 5 + 0.5) / 6)
    assert at_bound == pytest.approx(100 * 2 / 6)


def test_the_critic_view_rates_the_step_towards_the_best_damping_by_a_hand_made_critic():
    from types import SimpleNamespace

    import numpy as np
    from impedance import critic_view, share_towards

    from slackrl.tasks.impedance import OBS_LAYOUT

    def critic(s, a):  # knows the damping's optimum: Q = -sum over axes of (k_d after the step - 2)^2, k_p ignored
        k_d_after = s[..., OBS_LAYOUT["k_d"]] * 10 + 0.5 * a[..., 3:]
        return (-((k_d_after - 2) ** 2).sum(-1))[:, None].expand(-1, 2, -1)

    obs = np.zeros(32, dtype=np.float32)
    obs[OBS_LAYOUT["k_p"]], obs[OBS_LAYOUT["k_d"]] = 0.5, 0.5  # k_p 50, k_d 5 on every axis
    own = np.full(6, 0.2, dtype=np.float32)
    view = critic_view(SimpleNamespace(critic=critic), [(obs, own)], {"discounted return that followed": np.array([-20.0])})
    # own: k_d 5 -> 5.1, Q = -3 * 3.1^2 = -28.83; towards 2 (clipped at -1): k_d 4.5, Q = -3 * 2.5^2 = -18.75
    assert view["Q of its action"] == pytest.approx(-28.83, abs=1e-4)
    assert view["Q where the return is known"] == view["Q of its action"]
    assert view["discounted return that followed"] == -20.0
    assert view["k_d: Q gain of the step towards 2"] == pytest.approx(10.08, abs=1e-4)
    assert view["k_d: % of steps it rates higher"] == 100.0
    assert view["k_d: % of axis-steps ∂Q/∂a points towards 2"] == 100.0  # dQ/da = -(5.1 - 2) < 0, and 2 < 5
    assert view["k_p: Q gain of the step towards 85"] == 0.0 and view["k_p: % of steps it rates higher"] == 0.0
    assert view["k_p: % of axis-steps ∂Q/∂a points towards 85"] == 0.0  # a zero gradient points nowhere
    scaled = critic_view(SimpleNamespace(critic=lambda s, a: 10 * critic(s, a)), [(obs, own)],
                         {"discounted return that followed": np.array([-20.0])}, reward_scale=10.0)
    assert scaled == pytest.approx(view)  # a critic of rewards scaled by 10, read back in the task's units
    # axis-steps within one step of the target count for neither side
    # k_d 1 pushed up: towards 2; 3 pushed up: away; 2.2, within one step of 2, counts for neither side
    assert share_towards(np.array([[1.0, 1.0, 1.0]]), np.array([[1.0, 3.0, 2.2]]), 2.0, 0.5) == 50.0
    assert share_towards(np.array([[1.0, -1.0, 1.0]]), np.array([[1.0, 3.0, 2.2]]), 2.0, 0.5) == 100.0


def test_the_return_that_followed_each_step_is_discounted_from_the_next_observations_rewards():
    from types import SimpleNamespace

    import numpy as np
    from impedance import discounted_returns

    from slackrl.tasks.impedance import OBS_LAYOUT

    obs = [np.zeros(32, dtype=np.float32) for _ in range(4)]  # no effort, on target: eq. 14 gives exp(0) = 1
    obs[2][OBS_LAYOUT["p_obs"]] = (1.5, 0.0, 0.0)  # 1.5 thresholds off target after the second step: 1 - 1 = 0
    seen = [(o, np.zeros(6)) for o in obs] * 2  # the same episode twice
    episode = SimpleNamespace(length=4, episode_return=3.0)  # rewards 1, 0, 1 and, what that leaves, 1
    returns = discounted_returns(seen, [episode, episode], gamma=0.5, steps_left=3)
    expected = [1 + 0 + 0.25 + 0.125, 0 + 0.5 + 0.25, np.nan, np.nan]  # fewer than 3 steps of episode remain
    np.testing.assert_allclose(returns, expected * 2)
    # a bonus of 0.1 on every step after the first: 0.1 (0.5 + 0.25 + 0.125) from the first, 0.1 (0.5 + 0.25) next
    soft = discounted_returns(seen, [episode, episode], gamma=0.5, steps_left=3, bonuses=[0.1, 0.0])
    np.testing.assert_allclose(soft[:2], [1.375 + 0.0875, 0.75 + 0.075])
    np.testing.assert_allclose(soft[4:6], [1.375, 0.75])


def test_the_critic_diagnosis_reads_a_kept_final_checkpoint(tmp_path, one_torch_thread):
    from impedance import critic_diagnosis

    from slackrl.experiments import Budget, Experiment
    from slackrl.store import results
    from slackrl.sweep.scheduler import SweepOptions, run_experiment

    experiment = Experiment("critic", ("ImpedanceM",), ("slack",), (0,), Budget("episodes", 1),
                            overrides={"hidden": [16], "batch_size": 16, "learning_starts": 900}, test_episodes=1)
    db = tmp_path / "db.sqlite"
    run_experiment(experiment, str(db), SweepOptions(workers=1, device="cpu", results_dir=str(tmp_path)))
    assert critic_diagnosis(results.runs(db), 1) == ""  # nothing kept: nothing to ask
    run_experiment(dataclasses.replace(experiment, name="kept"), str(db),
                   SweepOptions(workers=1, device="cpu", results_dir=str(tmp_path), keep_checkpoints=True))
    (row,) = [line for line in critic_diagnosis(results.runs(db, "kept"), 1).splitlines() if line.startswith("| Pro")]
    cells = [float(c) for c in row.strip("|").split("|")[1:]]
    assert cells[0] == 1.0  # the checkpoint of its one episode, its final state
    assert all(math.isfinite(c) for c in cells)
    assert all(0.0 <= cells[i] <= 100.0 for i in (6, 7, 9, 10))  # the shares of steps and axis-steps
    (kept,) = results.runs(db, "kept")["checkpoint_path"]
    Path(kept).unlink()  # deleted since: the run is skipped, with a word on stderr
    assert critic_diagnosis(results.runs(db, "kept"), 1) == ""


@pytest.fixture(scope="module")
def one_trained_impedance_run(tmp_path_factory):
    """The runs table of one tiny proposal run on ImpedanceM (one episode, 16 hidden units), for the diagnoses."""
    import torch

    from slackrl.experiments import Budget, Experiment
    from slackrl.store import results
    from slackrl.sweep.scheduler import SweepOptions, run_experiment

    experiment = Experiment("deviation", ("ImpedanceM",), ("slack",), (0,), Budget("episodes", 1),
                            overrides={"hidden": [16], "batch_size": 16, "learning_starts": 900}, test_episodes=2)
    folder = tmp_path_factory.mktemp("impedance")
    db = folder / "db.sqlite"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the one_torch_thread fixture, for the whole module's use
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(torch, "set_num_threads", lambda n: None)
        run_experiment(experiment, str(db), SweepOptions(workers=1, device="cpu", results_dir=str(folder)))
    torch.set_num_threads(threads)
    return results.runs(db)


def proposal_rows(table: str) -> dict[str, list[float]]:
    """A diagnosis table's proposal rows by their variant (the second cell): each later cell's mean."""
    return {line.split("|")[2].strip(): [float(cell.split()[0]) for cell in line.split("|")[3:-1]]
            for line in table.splitlines() if line.startswith("| Pro")}


def test_a_deviation_of_no_steps_changes_nothing_and_one_of_the_whole_episode_is_the_held_damping(
        one_trained_impedance_run):
    from impedance import deviation_diagnosis, gains_diagnosis

    none, whole = (row[0] for row in proposal_rows(deviation_diagnosis(one_trained_impedance_run, 2, starts=(0,),
                                                                        lengths=(0, 1000))).values())
    assert none == 0.0  # the same trajectory step for step: noise and target do not depend on the gains
    gains = proposal_rows(gains_diagnosis(one_trained_impedance_run, 2))  # the damping held for the whole episode
    own, held_k_d = gains["Vanilla, the policy's own gains"][0], gains["Vanilla, its k_p with k_d held at 2"][0]
    assert whole == pytest.approx(held_k_d - own, abs=0.011)


def test_a_deviation_from_a_copy_of_the_environment_changes_the_return_as_a_replay_from_the_first_step(
        one_trained_impedance_run):
    from impedance import GainsHeld, deviation_changes

    from slackrl.evaluation.episodes import evaluate_act, policy_act
    from slackrl.train.policy import load_policy

    run = one_trained_impedance_run[one_trained_impedance_run["method"] == "slack"].iloc[0]
    act = policy_act(load_policy(run.policy_path))
    changes = deviation_changes(act, "ImpedanceM", int(run.seed), 2, 3.0, starts=(3, 40), lengths=(5, 100))
    own = [r.episode_return for r in evaluate_act(act, "ImpedanceM", int(run.seed), 2, "vanilla")]
    for length in (5, 100):
        replayed = {start: [r.episode_return - base for r, base in zip(evaluate_act(
            GainsHeld(act, k_d=3.0, steps=range(start, start + length)), "ImpedanceM", int(run.seed), 2, "vanilla"),
            own)] for start in (3, 40)}
        branched = changes[length]  # per trajectory, its starts in turn
        assert branched == pytest.approx([replayed[3][0], replayed[40][0], replayed[3][1], replayed[40][1]],
                                         abs=1e-9)
        assert any(abs(change) > 1e-6 for change in branched)  # the deviations do change the return


def test_the_weight_diagnosis_holds_each_gain_in_turn_under_the_payload(one_trained_impedance_run):
    from impedance import gains_diagnosis, weight_diagnosis

    rows = proposal_rows(weight_diagnosis(one_trained_impedance_run, 2))
    assert rows["Vanilla"] == proposal_rows(gains_diagnosis(one_trained_impedance_run, 2))[
        "Vanilla, the policy's own gains"]  # the same policy on the same trajectories, by another table
    for held in ("Weight, its k_p with k_d held at 2", "Weight, its k_d with k_p held at 85"):
        assert rows[held][0] != rows["Weight"][0]
    assert rows["Weight, its k_p with k_d held at 2"][3] == pytest.approx(2.0, abs=0.1)  # k_d [N s/m]
    assert rows["Weight, its k_p with k_d held at 2"][4] == 0.0  # never near a bound


def test_the_clock_keeps_each_runs_first_episode_end_as_its_start_up():
    from slackrl.records import EpisodeEnded, RunStarted

    def ended(run_id: int, step: int, wall: float) -> EpisodeEnded:
        return EpisodeEnded(run_id=run_id, episode=step // 20, env_step=step, episode_return=0.0, length=20,
                            wall_time=wall)

    samples: dict = {}
    first: dict = {}
    clock = throughput_py.episode_clock(samples, first)
    clock([RunStarted(run_id=1), RunStarted(run_id=2)])
    clock([ended(1, 20, 61.5), ended(2, 25, 0.4)])
    clock([ended(1, 40, 61.9), ended(2, 45, 0.8)])
    assert first == {1: 61.5, 2: 0.4}  # the first episode's wall time, not a later one's
    assert [step for _, step in samples[1]] == [20, 40]


def test_the_cold_compile_is_the_compiled_cases_start_up_beyond_its_eager_twins():
    labels = {n: n for n in throughput_py.CASES}
    results = {("native", "slackrl-m1-paper"): {"first_episode_s": 1.5, "isa": "AVX2"},
               ("native", "slackrl-m1-paper-compiled"): {"first_episode_s": 53.0, "isa": "AVX2"},
               ("native", "slackrl-sweep-paper"): {"first_episode_s": 2.0, "isa": "AVX2"},
               ("native", "slackrl-sweep-paper-compiled"): {"first_episode_s": 130.0, "isa": "AVX2"},
               ("native", "slackrl-m1-compiled"): {"first_episode_s": 40.0, "isa": "AVX2"}}  # no eager twin here
    lines = throughput_py.compile_time_lines(labels, results, "native")
    assert lines == [
        "- **PASS** [AVX2] cold compile ≤ 120 s, slackrl-m1-paper-compiled: the first episode ended 53.0 s after the"
        " trainer started, 1.5 s eager: about 52 s of compiling",
        "- **FAIL** [AVX2] cold compile ≤ 120 s, slackrl-sweep-paper-compiled: the first episode ended 130.0 s after"
        " the trainer started, 2.0 s eager: about 128 s of compiling"]


def test_a_round_without_a_start_up_does_not_decide_the_median():
    nan = float("nan")
    assert throughput_py.finite_median([nan, 5.0, 3.0]) == throughput_py.finite_median([3.0, 5.0, nan]) == 4.0
    assert math.isnan(throughput_py.finite_median([nan, nan]))
    rounds = [{"over": 1, "env_rate": 10.0, "updates_rate": 10.0, "first_episode_s": s} for s in (40.0, nan, 44.0)]
    assert throughput_py.combine_rounds(rounds)["first_episode_s"] == 42.0


def test_successive_halving_spends_the_budget_as_counted_by_hand_and_keeps_the_best_arm():
    from constant_search import successive_halving

    pulls = []

    def pull(arm: int) -> float:
        pulls.append(arm)
        return float(arm)

    # 25 arms, 60 pulls: rounds of 25 × 1, 13 × 1, 7 × 1, 4 × 1, then 2 × 5 (11 left, ⌊11/2⌋ each) = 59
    pick, spent = successive_halving(list(range(25)), 60, pull)
    assert (pick, spent, len(pulls)) == (24, 59, 59)
    assert Counter(pulls)[24] == Counter(pulls)[23] == 9 and Counter(pulls)[0] == 1
    with pytest.raises(ValueError, match="budget 3: expected at least one pull per arm"):
        successive_halving(list(range(4)), 3, pull)


def test_successive_halving_finds_a_noisy_best_arm_with_enough_pulls_and_not_with_too_few():
    from constant_search import successive_halving

    rng = np.random.default_rng(0)
    means = np.linspace(0.0, 1.0, 8)  # the best arm leads the next by 1/7

    def pull(arm: int) -> float:
        return float(means[arm] + rng.normal(0.0, 0.5))

    many = Counter(successive_halving(list(range(8)), 800, pull)[0] for _ in range(50))
    few = Counter(successive_halving(list(range(8)), 8, pull)[0] for _ in range(50))
    assert many[7] >= 40  # 1/7 against an SE of about 0.5/√90
    assert few[7] < 30  # one pull each: the pick is close to a draw among the upper arms


def test_the_constant_search_scores_each_pick_against_fixed_and_the_bar_on_the_checks_trajectories():
    from constant_search import main, study

    from slackrl.tasks.schedules import BEST_CONSTANT, FIXED

    # two arms, two episodes: each search tries each arm once and picks one of them, whose share of the gap from
    # Fixed to the best constant is 0 or 1 by definition; the table's mean share and count must agree with its picks
    table = study([2], 2, 1, grid=[FIXED, BEST_CONSTANT])
    fixed = float(table.split("Fixed ")[1].split(",")[0])
    bar = float(table.split("(85, 2) ")[1].split(",")[0])
    assert bar - fixed > 50  # the best constant far above Fixed (on the check's 30 trajectories: 47.0 and −54.1)
    row = [cell.strip() for cell in table.strip().splitlines()[-1].split("|")[1:-1]]
    picks = {(k_p, k_d): int(n) for k_p, k_d, n in re.findall(r"\((\d+), (\d+)\): (\d+)", row[2])}
    best_picks = picks.get(("85", "2"), 0)
    assert best_picks + picks.get(("50", "5"), 0) == 2
    assert row[4].startswith(f"{best_picks / 2:.0%} ") and row[5] == f"{best_picks} of 2"
    assert main(["--episodes", "10"]) == 2
