"""Rendering one policy's deterministic episode to a video or GIF (where the env can render offscreen)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slackrl.errors import ConfigError, SlackrlError
from slackrl.evaluation.episodes import episode_seed
from slackrl.train.envs import make_env, rescale_action
from slackrl.train.policy import load_policy

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # classic-control rendering without a display


def render_policy(policy_path: str | None, seed: int, out: Path, max_steps: int = 1000, fps: int | None = None,
                  task: str | None = None) -> int:
    """Write one deterministic test episode to ``out`` (.mp4 or .gif); return the number of frames.

    ``policy_path`` None renders a baseline of ``task`` (a Box task's neutral action, zero in (−1, 1)^|A|, every
    step). ``fps`` defaults to the task's own ``render_fps`` (real time), else 30."""
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--render {out}: expected a .mp4 or .gif file name")
    policy = load_policy(policy_path) if policy_path is not None else None
    task = policy.task if policy is not None else task
    try:
        env = make_env(task, render_mode="rgb_array")
        obs, _ = env.reset(seed=episode_seed(seed, 0, "deterministic"))
        frames = [env.render()]
    except Exception as exc:
        raise SlackrlError(f"task '{task}' cannot render offscreen here ({type(exc).__name__}: {exc});"
                           " MuJoCo needs MUJOCO_GL=egl (Debian: apt-get install libegl1 libegl-mesa0) or"
                           " MUJOCO_GL=osmesa (apt-get install libosmesa6), classic control needs pygame") from None
    if frames[0] is None:
        raise SlackrlError(f"task '{task}' returned no frame in rgb_array mode")
    fps = fps or int(env.metadata.get("render_fps") or 30)
    for _ in range(max_steps):
        if policy is None:
            action = rescale_action(np.zeros(env.action_space.shape), env.action_space.low, env.action_space.high)
        else:
            action = policy.env_action(policy.deterministic_action(obs))
        obs, _, terminated, truncated, _ = env.step(action)
        frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    try:
        import imageio.v2 as imageio

        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix.lower() == ".gif":
            imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
        else:
            imageio.mimsave(out, frames, fps=fps)
    except (ImportError, ValueError, RuntimeError) as exc:
        raise SlackrlError(f"cannot write {out}: {exc} (for .mp4: pip install 'slackrl[video]'; .gif needs only pillow)") from None
    return len(frames)
