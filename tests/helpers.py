"""Helpers shared by several test modules: small learners fed synthetic transitions, the CLI's tiny-run flags,
and reading back the pictures and videos the package writes."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

from slackrl.algo.buffer import ReplayBuffer
from slackrl.algo.discrete import DiscreteLearner
from slackrl.algo.learner import Learner

OBS, ACT = 3, 1
"""Observation and action sizes of the synthetic Box task."""
N_ACTIONS = 3
"""|A| of the discrete learner's tests."""
TINY = ["--set", "hidden=[16]", "--set", "batch_size=16", "--set", "learning_starts=50", "--quiet", "--workers", "1",
        "--device", "cpu"]
"""`slackrl train` flags for a run that trains in seconds."""


def fill_buffer(buffer: ReplayBuffer, slot: int, seed: int, n: int = 300, discrete: bool = False) -> None:
    """Synthetic transitions that depend only on the member's seed (action indices for a discrete learner)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        term = (rng.random(1) < 0.05).astype(float)
        act = rng.integers(N_ACTIONS, size=(1, 1)) if discrete else rng.uniform(-1, 1, (1, ACT))
        buffer.add(np.array([slot]), rng.normal(size=(1, OBS)), act, rng.normal(size=1),
                   rng.normal(size=(1, OBS)), term, term > 0)


def run_updates(config, seeds, methods, updates: int, discrete: bool = False):
    """A learner of one member per seed, ``updates`` updates on synthetic data; the learner and every update's
    statistics."""
    learner = (DiscreteLearner(config, OBS, N_ACTIONS, seeds, methods) if discrete
               else Learner(config, OBS, ACT, seeds, methods))
    buffer = ReplayBuffer(len(seeds), 1000, OBS, learner.action_width, n_step=config.n_step, gamma=config.gamma,
                          states_between=config.n_step_entropy)
    for slot, seed in enumerate(seeds):
        fill_buffer(buffer, slot, seed, discrete=discrete)
    history = []
    active = np.ones(len(seeds), dtype=bool)
    for _ in range(updates):
        out = learner.update(buffer.sample(config.batch_size, learner.replay_rngs, active), active)
        history.append(type(out)(*(v.clone() for v in out)))
    return learner, history


def decode_png(path: Path) -> tuple[np.ndarray, tuple[float, float]]:
    """The PNG's RGB pixels in [0, 1] (fully decoded) and its stated resolution in dots per inch."""
    with Image.open(path) as image:
        assert image.format == "PNG"
        return np.asarray(image.convert("RGB"), dtype=float) / 255.0, image.info["dpi"]


def assert_drawn(rgb: np.ndarray, min_side: int = 100) -> None:
    """A picture of at least ``min_side`` pixels each way with something drawn on it (not one flat colour)."""
    assert min(rgb.shape[:2]) >= min_side, rgb.shape
    assert len(np.unique(rgb.reshape(-1, rgb.shape[-1]), axis=0)) > 2, "a blank picture"


def assert_figure(path: Path) -> None:
    """``path`` is a PNG figure with something drawn on it."""
    rgb, _ = decode_png(path)
    assert_drawn(rgb)


def gif_frames(path: Path) -> list[np.ndarray]:
    """Every frame of a GIF, as RGB arrays."""
    with Image.open(path) as image:
        assert image.format == "GIF"
        return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(image)]


# ----------------------------------------------------------------------------- `slackrl train` in a subprocess
REPO = Path(__file__).resolve().parents[1]
TINY_TOML = "hidden = [32, 32]\nbatch_size = 32\nlearning_starts = 50\n"
GATED_TASK = "tests.fault_envs:GatedPendulum-v0"
"""A Pendulum that waits at a gate file: a test holds a run mid-episode (see tests/fault_envs.py)."""
TIMEOUT = 240.0  # generous: the machine may be shared; every wait polls and returns as soon as it can


def wait_for(predicate, what: str, proc: subprocess.Popen | None = None, timeout: float = TIMEOUT, log: Path | None = None):
    """Poll ``predicate`` until it returns something truthy; fail if ``proc`` exits first or time runs out."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            value = predicate()
            if value:
                return value
            pytest.fail(f"process exited (rc {proc.returncode}) before {what}:\n{log.read_text() if log else ''}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}:\n{log.read_text() if log and log.exists() else ''}")
        time.sleep(0.05)


class Trainer:
    """`slackrl train` in a subprocess of its own session, output in a log file."""

    def __init__(self, tmp: Path, args: list[str], env: dict[str, str] | None = None, name: str = "train") -> None:
        self.log = tmp / f"{name}-{time.monotonic_ns()}.log"
        # passive OpenMP waits: two processes with two threads each must not spin against each other on 2 cores
        full_env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE", **(env or {})}
        self._out = self.log.open("w")
        # Ctrl-C as from a terminal: SIGINT at its default, even when this test runs in a background job, whose
        # commands start with SIGINT ignored (and Python leaves an inherited 'ignore' in place)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "slackrl.cli", "train", "--quiet", "--device", "cpu", *args],
            cwd=REPO, env=full_env, stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        self.sid = self.proc.pid

    def output(self) -> str:
        """What it printed, with rich's line wrapping undone."""
        return " ".join(self.log.read_text().split())

    def wait(self, timeout: float = TIMEOUT) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"train did not finish in {timeout}s:\n{self.output()}")

    def kill_driver(self) -> None:
        """SIGKILL the driver only, as a crash would; its workers must notice and exit on their own."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.sid, signal.SIGKILL)
        self._out.close()


def write_config(path: Path, name: str, tasks: list[str], methods: list[str], seeds: list[int], episodes: int,
                 checkpoint_every: int) -> Path:
    quoted = lambda xs: "[" + ", ".join(f'"{x}"' for x in xs) + "]"  # noqa: E731
    path.write_text(
        f"[experiments.{name}]\ntasks = {quoted(tasks)}\nmethods = {quoted(methods)}\nseeds = {list(seeds)}\n"
        f"episodes = {episodes}\ntest_episodes = 2\n[experiments.{name}.config]\n{TINY_TOML}"
        f"checkpoint_every = {checkpoint_every}\n"
    )
    return path


# ----------------------------------------------------------------------------- SB3 model files
def sb3_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def torch_bytes(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()
