"""Helpers shared by several test modules: small learners fed synthetic transitions, the CLI's tiny-run flags,
and reading back the pictures and videos the package writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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
    buffer = ReplayBuffer(len(seeds), 1000, OBS, learner.action_width)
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
