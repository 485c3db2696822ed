"""A database as a user has it after `slackrl eval --import-sb3`: an experiment's trained and tested runs and an
imported SB3 baseline on one of its tasks, written through the store API (no training, no SB3 needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from slackrl.experiments import Budget, Experiment
from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts
from slackrl.store import StoreWriter, connect

FACTS = {"Pendulum-v1": TaskFacts(1, "Other"), "Hopper-v4": TaskFacts(3, "MuJoCo")}
FIRST_RETURN = {"Pendulum-v1": -1200.0, "Hopper-v4": 20.0}
"""Each run's first training episode: the untrained agent's return, the aggregate scale's 0."""
TEST_RETURN = {("Pendulum-v1", "sac"): -120.0, ("Pendulum-v1", "slack"): -130.0,
               ("Hopper-v4", "sac"): 300.0, ("Hopper-v4", "slack"): 400.0}
"""Each run's deterministic test episodes return this + 10 · seed; perturbed ones 100 less (Hopper 50)."""
TEST_EPISODES = 4


def add_imported_run(writer: StoreWriter, experiment: str, task: str, seed: int, deterministic: Sequence[float],
                     perturbed: Sequence[float] = (), p: float = 0.2) -> int:
    """An SB3 model's run as `eval --import-sb3` stores it (method sb3-sac, origin imported, no training
    settings, no episodes), with a deterministic and (when given) a perturbed test set; its run id."""
    resolved = {"task": task, "method": "sb3-sac", "seed": seed, "budget": {"unit": "steps", "amount": 5000},
                "import": {"format": "sb3", "sha256": f"{seed:064d}", "sb3_version": "2.9.2", "hidden": [16, 16],
                           "activation": "relu"},
                "test": {"episodes": len(deterministic), "perturb_p": p, "perturb_amplitude": 0.2}}
    run_id = writer.register_imported(experiment, resolved, f"/nowhere/sb3-{seed}.zip", FACTS[task])
    writer.add_test_set(run_id, "deterministic", 0.0, 0.0, [(r, 200, 0.5) for r in deterministic])
    if perturbed:
        writer.add_test_set(run_id, "perturbed", p, 0.2, [(r, 200, 0.5) for r in perturbed], "tanh")
    return run_id


def trained_and_tested(writer: StoreWriter, experiment: Experiment) -> list[int]:
    """Every run of ``experiment`` finished with three training episodes and both kinds of test."""
    ids = []
    for row in writer.register(experiment, experiment.runs(), FACTS):
        task, method, seed = row.spec.task, row.spec.method, row.spec.seed
        first = FIRST_RETURN[task]
        writer.write([RunStarted(row.run_id)]
                     + [EpisodeEnded(row.run_id, episode=e, env_step=200 * (e + 1), length=200,
                                     episode_return=first + e * 10.0, wall_time=1.0 + e) for e in range(3)]
                     + [RunFinished(row.run_id, policy_path=f"/nowhere/run-{row.run_id}.pt")])
        det = TEST_RETURN[(task, method)] + 10 * seed
        drop = 50 if task == "Hopper-v4" else 100
        writer.add_test_set(row.run_id, "deterministic", 0.0, 0.0, [(det, 200, 0.5)] * TEST_EPISODES)
        writer.add_test_set(row.run_id, "perturbed", row.spec.perturb_p, 0.2, [(det - drop, 200, 0.5)] * TEST_EPISODES,
                            "tanh")
        ids.append(row.run_id)
    return ids


def mixed_db(path: Path) -> Path:
    """Experiment 'mix' (Pendulum-v1 and Hopper-v4, sac and slack, seeds 0 and 1, 4 test episodes) and one
    imported sb3-sac run on Pendulum-v1 only (seed 0, tests returning −125)."""
    conn = connect(path)
    writer = StoreWriter(conn)
    experiment = Experiment("mix", ("Pendulum-v1", "Hopper-v4"), ("sac", "slack"), (0, 1), Budget("steps", 600),
                            test_episodes=TEST_EPISODES)
    trained_and_tested(writer, experiment)
    add_imported_run(writer, "mix", "Pendulum-v1", 0, [-125.0] * TEST_EPISODES, [-225.0] * TEST_EPISODES)
    conn.close()
    return path
