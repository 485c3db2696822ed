"""The compiled update (``compile = "on"``) against the eager one, its graphs, its resume; what 'auto' resolves to.

The compiled tests share one inductor cache (a module-scoped folder), so the paper preset's seven graphs are built
once (about a minute on 2 cores) and loaded by the later tests. The eager update is the reference: the compiled
one reorders float32 arithmetic (fused kernels), so after 200 updates its parameters agree within a tolerance, not
bit for bit.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from slackrl.algo.buffer import Batch, ReplayBuffer
from slackrl.algo.compiled import elementwise_heavy, resolve_compile
from slackrl.algo.learner import Learner
from slackrl.config import build_config
from slackrl.errors import ConfigError
from slackrl.records import EpisodeEnded, RunStarted
from slackrl.train.trainer import MemberSpec
from tests.helpers import fill_buffer
from tests.resume_check import check_resume_equals_uninterrupted

# The paper preset (RMSNorm, squareplus, L2C2, AdaTerm, CAT-soft) on tiny networks, Pendulum's shapes (|S| 3, |A| 1).
TINY = {"hidden": [16, 16], "batch_size": 8, "learning_starts": 30, "precision": "fp32", "checkpoint_every": 0}
OBS, ACT, SEEDS, METHODS = 3, 1, (4, 5), ("slack", "sac")
PARAMETER_TOLERANCE = dict(rtol=1e-3, atol=1e-4)
"""Compiled against eager after 200 float32 updates: fused kernels round differently (a few ulp per update) and
AdaTerm's and Adam's normalised steps carry those differences along without damping them."""


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """One inductor cache for the module's compiled tests (TORCHINDUCTOR_CACHE_DIR set by the user wins in
    slackrl, so the trainer's own storage folder does not replace it)."""
    folder = tmp_path_factory.mktemp("compile-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCHINDUCTOR_CACHE_DIR", str(folder))
        yield folder


def random_batches(n: int, members: int = 2, batch: int = 8, seed: int = 0) -> list[Batch]:
    rng = np.random.default_rng(seed)

    def t(x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32))

    return [Batch(t(rng.normal(size=(members, batch, OBS))), t(rng.uniform(-1, 1, (members, batch, ACT))),
                  t(rng.normal(size=(members, batch))), t(rng.normal(size=(members, batch, OBS))),
                  t(rng.uniform(size=(members, batch)) < 0.1)) for _ in range(n)]


def learner(compile: str) -> Learner:
    return Learner(build_config("paper", {**TINY, "compile": compile}), OBS, ACT, SEEDS, METHODS)


def active_at(i: int) -> np.ndarray:
    """Every member active, except every 7th update, where member 1 waits (the masked path)."""
    return np.array([True, i % 7 != 3])


def parameters(learner: Learner) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v.detach().clone() for name in ("actor", "critic", "critic_target", "temperature")
            for k, v in getattr(learner, name).state_dict().items()}


# ----------------------------------------------------------------------------- what compile resolves to
def test_auto_compiles_on_a_gpu_and_for_the_element_wise_heavy_update_on_a_cpu(monkeypatch):
    from slackrl.algo import compiled

    paper, sb3 = build_config("paper", {}), build_config("sb3", {})
    assert elementwise_heavy(paper) and not elementwise_heavy(sb3)
    assert resolve_compile("auto", "cuda", sb3) == "on" and resolve_compile("auto", "cuda", paper) == "on"
    monkeypatch.setattr(compiled, "has_cpu_compiler", lambda: True)
    assert resolve_compile("auto", "cpu", paper) == "on" and resolve_compile("auto", "cpu", sb3) == "off"
    monkeypatch.setattr(compiled, "has_cpu_compiler", lambda: False)  # inductor could not build its CPU kernels
    assert resolve_compile("auto", "cpu", paper) == "off"
    assert resolve_compile("on", "cpu", sb3) == "on" and resolve_compile("off", "cuda", paper) == "off"
    with pytest.raises(ValueError, match="compile 'yes'"):
        resolve_compile("yes", "cpu", sb3)


def test_a_compile_value_outside_its_choices_is_rejected_with_the_field_name():
    with pytest.raises(ConfigError, match="compile"):
        build_config("sb3", {"compile": "fast"})
    with pytest.raises(ConfigError, match="compile"):
        build_config("sb3", {"compile": True})


@pytest.mark.slow
def test_the_eager_update_never_imports_torch_dynamo():
    code = ("import sys, numpy as np\n"
            "from tests.test_compile import learner, random_batches\n"
            "L = learner('off')\n"
            "L.update(random_batches(1)[0], np.ones(2, bool))\n"
            "print('torch._dynamo' in sys.modules, L.compile)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "off"]


def test_compile_now_is_a_no_op_when_compile_is_off():
    eager = learner("off")
    before = parameters(eager)
    eager.compile_now(random_batches(1)[0])
    after = parameters(eager)
    assert all(torch.equal(before[k], after[k]) for k in before)


# ----------------------------------------------------------------------------- the compiled update
@pytest.mark.slow
def test_the_compiled_update_is_seven_graphs_without_breaks_or_recompiles(compile_cache):
    import torch._dynamo.utils

    torch._dynamo.reset()
    counters = torch._dynamo.utils.counters
    counters.clear()
    compiled = learner("on")
    batches = random_batches(8)
    before = parameters(compiled)
    compiled.compile_now(batches[0])  # compiles, moves nothing
    assert all(torch.equal(before[k], v) for k, v in parameters(compiled).items())
    assert all(p.grad is None for p in compiled.actor.parameters())
    for i, batch in enumerate(batches):
        compiled.update(batch, active_at(i))
    assert dict(counters["graph_break"]) == {}
    # critic loss, actor loss, temperature losses; AdaTerm's step of the critics, the actor and the temperatures;
    # CAT-soft's target update (the masked steps of active_at run eagerly)
    assert counters["stats"]["unique_graphs"] == 7
    assert dict(counters["recompiles"]) == {}


@pytest.mark.slow
def test_compiled_parameters_after_200_updates_match_the_eager_ones(compile_cache, one_torch_thread):
    eager, compiled = learner("off"), learner("on")
    assert eager.compile == "off" and compiled.compile == "on"
    batches = random_batches(200)
    for i, batch in enumerate(batches):
        eager_stats = eager.update(batch, active_at(i))
        compiled_stats = compiled.update(batch, active_at(i))
    want, got = parameters(eager), parameters(compiled)
    moved = max(float((want[k] - v).abs().max()) for k, v in parameters(learner("off")).items() if v.is_floating_point())
    assert moved > 1e-2  # 200 updates took the parameters far from their initial values
    for name in want:
        torch.testing.assert_close(got[name], want[name], **PARAMETER_TOLERANCE, msg=name)
    for a, b in zip(eager_stats, compiled_stats):
        torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-3, equal_nan=True)


@pytest.mark.slow
def test_a_resumed_compiled_run_equals_the_uninterrupted_compiled_run(tmp_path, compile_cache, one_torch_thread):
    config = build_config("paper", {**TINY, "compile": "on", "checkpoint_every": 1})
    members = tuple(MemberSpec(run_id, method, seed) for run_id, method, seed in zip((1, 2), METHODS, SEEDS))
    whole = check_resume_equals_uninterrupted("Pendulum-v1", config, members, 3, 1, tmp_path)
    assert {r.compile for r in whole.of_type(RunStarted)} == {"on"}


def test_the_progress_display_says_compiling_until_the_first_episode():
    import io

    from rich.console import Console

    from slackrl.cli.progress import SweepProgress
    from slackrl.experiments import Budget, Experiment
    from slackrl.store.writer import RunRow

    spec = Experiment("e", ("Pendulum-v1",), ("slack",), (3,), Budget("steps", 400)).runs()[0]
    progress = SweepProgress(Console(file=io.StringIO(), force_terminal=False))
    progress.plan([RunRow(7, spec, "pending", None, None)])

    def latest() -> str:
        return progress.progress.tasks[0].fields["latest"]

    progress.update([RunStarted(7, env_steps=0, compile="off")])
    assert latest() == ""
    progress.update([RunStarted(7, env_steps=0, compile="on")])
    assert latest() == "compiling · Pendulum-v1 slack/s3"
    progress.update([EpisodeEnded(7, episode=0, env_step=200, episode_return=-1200.0, length=200)])
    assert latest().startswith("ep 1 · Pendulum-v1 slack/s3 R=-1200.0")


@pytest.mark.slow
def test_a_resumed_eager_paper_preset_run_equals_the_uninterrupted_one(tmp_path, one_torch_thread):
    """AdaTerm's optimiser state is restored into the views of its flat state (the compiled test's reference)."""
    config = build_config("paper", {**TINY, "checkpoint_every": 1})
    members = tuple(MemberSpec(run_id, method, seed) for run_id, method, seed in zip((1, 2), METHODS, SEEDS))
    check_resume_equals_uninterrupted("Pendulum-v1", config, members, 2, 1, tmp_path)


@pytest.mark.slow
def test_bf16_weights_compile_without_graph_breaks(compile_cache):
    """precision = "bf16" casts the weights inside the graph (the eager update's version-keyed copies do not trace)."""
    import torch._dynamo.utils

    bf16 = Learner(build_config("sb3", {**TINY, "precision": "bf16", "compile": "on"}), OBS, ACT, SEEDS, METHODS)
    counters = torch._dynamo.utils.counters
    counters.clear()
    eager = Learner(build_config("sb3", {**TINY, "precision": "bf16"}), OBS, ACT, SEEDS, METHODS)
    for i, batch in enumerate(random_batches(4)):
        got, want = bf16.update(batch, active_at(i)), eager.update(batch, active_at(i))
    assert dict(counters["graph_break"]) == {} and counters["stats"]["unique_graphs"] == 3
    torch.testing.assert_close(got.critic_loss, want.critic_loss, rtol=2e-2, atol=2e-2)  # bf16 matmuls: ~3 digits


@pytest.mark.slow
def test_a_three_step_three_critic_update_compiles_without_graph_breaks_and_matches_the_eager_one(compile_cache):
    """n-step batches carry the states in between: one more actor pass inside the compiled critic loss; three
    critics are a wider copy axis of the same batched layers. One update has both, so it compiles once."""
    import torch._dynamo.utils

    fields = {"n_step": 3, "critics": 3}
    config = {**TINY, **fields}
    compiled = Learner(build_config("sb3", {**config, "compile": "on"}), OBS, ACT, SEEDS, METHODS)
    eager = Learner(build_config("sb3", config), OBS, ACT, SEEDS, METHODS)
    buffer = ReplayBuffer(len(SEEDS), 500, OBS, ACT, n_step=fields["n_step"], gamma=0.99)
    for slot, seed in enumerate(SEEDS):
        fill_buffer(buffer, slot, seed, n=200)
    counters = torch._dynamo.utils.counters
    counters.clear()
    rng = [np.random.default_rng(s) for s in SEEDS]
    for i in range(6):
        batch = buffer.sample(8, rng, np.ones(len(SEEDS), dtype=bool))
        got, want = compiled.update(batch, active_at(i)), eager.update(batch, active_at(i))
        torch.testing.assert_close(got.critic_loss, want.critic_loss, rtol=1e-4, atol=1e-5)
    assert dict(counters["graph_break"]) == {} and dict(counters["recompiles"]) == {}
