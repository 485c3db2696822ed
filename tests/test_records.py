"""The record contract: one type per kind, carried through a pipe or Ray in the envelope of earlier releases."""

from __future__ import annotations

import math
import pickle

import pytest

from slackrl.records import (
    RECORD_TYPES,
    CheckpointSaved,
    EpisodeEnded,
    Record,
    RunFailed,
    RunFinished,
    RunInterrupted,
    RunStarted,
    TestFailed,
    TestSetDone,
    from_wire,
    to_wire,
)

EXAMPLES = [
    RunStarted(3, resumed_from_episode=2, checkpoint="/c/run-3-ep2.pt", env_steps=400, precision="fp32", node="n1"),
    EpisodeEnded(3, episode=2, env_step=600, episode_return=-120.5, length=200, log_pi=-0.7, action_norm=0.4,
                 alpha=0.9, wall_time=1.5, critic_loss=2.0, actor_loss=3.0, alpha_loss=-0.1, delta_loss=math.nan,
                 delta=math.nan),
    CheckpointSaved(3, path="/c/run-3-ep4.pt", episode=4),
    RunFinished(3, episodes=5, env_steps=1000, policy=b"\x00weights"),
    RunFailed(3, error="non-finite critic_loss", checkpoint_unreachable=True),
    RunInterrupted(3),
    TestSetDone(3, kind="perturbed", p=0.2, amplitude=0.2, rows=[(-100.0, 200, 0.3)], perturb_squash="tanh",
                metrics=[{"force": 1.0}], traces={0: {"x": [0.0, 1.0]}}),
    TestFailed(3, error="env error"),
]


def test_every_kind_has_one_example():
    assert sorted(type(r).wire_kind for r in EXAMPLES) == sorted(RECORD_TYPES)


@pytest.mark.parametrize("record", EXAMPLES, ids=lambda r: type(r).__name__)
def test_a_record_survives_its_wire_form_through_pickle(record):
    wire = pickle.loads(pickle.dumps(to_wire(record)))
    assert type(wire) is Record and wire.run_id == 3 and "run_id" not in wire.payload
    back = from_wire(wire)
    assert type(back) is type(record)
    assert repr(back) == repr(record)  # repr: NaN fields compare equal this way


def test_the_wire_form_is_that_of_earlier_releases():
    # the envelope's kind and payload keys, as earlier releases wrote them for a checkpoint and a started record
    assert to_wire(CheckpointSaved(7, path="/c/x.pt", episode=4)) == Record("checkpoint", 7, {"path": "/c/x.pt",
                                                                                            "episode": 4})
    started = from_wire(Record("started", 7, {"resumed_from_episode": None, "checkpoint": None, "env_steps": 0,
                                              "precision": "fp32", "node": "host"}))
    assert started == RunStarted(7, precision="fp32", node="host")


@pytest.mark.parametrize("wire, message", [
    (Record("no-such-kind", 1), "record kind 'no-such-kind': expected one of started, episode"),
    (Record("checkpoint", 1, {"path": "x"}), "'checkpoint' record of run 1: .*episode"),
    (Record("failed", 1, {"eror": "typo"}), "'failed' record of run 1: .*eror"),
])
def test_a_malformed_wire_record_is_a_clear_error(wire, message):
    with pytest.raises(ValueError, match=message):
        from_wire(wire)


def test_records_are_frozen():
    with pytest.raises(AttributeError):
        RunFailed(1).error = "changed"  # type: ignore[misc]
