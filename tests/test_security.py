"""Files from others: loading a policy, checkpoint or SB3 model never runs code from it, and the writer deletes
only the run's own files inside the database's folders; files of the previous release still load."""

from __future__ import annotations

import json
import os
import pickle
import re
import shlex
import sqlite3
import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from slackrl.config import build_config
from slackrl.errors import SlackrlError, SlackrlWarning
from slackrl.evaluation.driver import run_eval
from slackrl.experiments import Budget, Experiment
from slackrl.files import artifacts
from slackrl.records import CheckpointSaved, EpisodeEnded, ListSink, RunFailed, RunFinished, RunStarted
from slackrl.store import StoreWriter, connect
from slackrl.sweep.scheduler import SweepOptions, run_experiment
from slackrl.train.checkpoint import load_checkpoint
from slackrl.train.policy import load_policy, load_policy_bytes
from slackrl.train.sb3_import import read_sb3_model
from slackrl.train.tensorfile import save_tensors
from slackrl.train.trainer import GroupSpec, GroupTrainer, MemberSpec
from tests.helpers import sb3_zip, torch_bytes

FIXTURES = Path(__file__).resolve().parent / "fixtures"
TINY = {"hidden": [16], "batch_size": 16, "learning_starts": 50, "checkpoint_every": 1}


class RunsShell:
    """Unpickling this runs a shell command: what a crafted file would do."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def touch(marker: Path) -> RunsShell:
    return RunsShell(f"touch {shlex.quote(str(marker))}")


def crafted_file(path: Path, marker: Path, style: str = "zip") -> Path:
    """A .pt whose pickle creates ``marker`` when unpickled: a torch archive, or a bare pickle."""
    blob = {"format": 1, "config": touch(marker)}
    if style == "zip":
        torch.save(blob, path)
    else:
        path.write_bytes(pickle.dumps(blob, protocol=2))
    return path


def one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message and len(message) < 400, message
    return message


# ----------------------------------------------------------------------------- crafted pickles run nothing
@pytest.mark.parametrize("style", ["zip", "pickle"])
def test_the_crafted_file_runs_its_command_when_unpickled(tmp_path, style):
    """The payload is live: an unsafe load creates the marker (so the tests below would notice one)."""
    marker = tmp_path / "ran"
    path = crafted_file(tmp_path / "x.pt", marker, style)
    if style == "zip":
        torch.load(path, weights_only=False)
    else:
        pickle.loads(path.read_bytes())
    assert marker.exists()


@pytest.mark.parametrize("style", ["zip", "pickle"])
@pytest.mark.parametrize("loader, what", [(load_policy, "policy file"), (load_checkpoint, "checkpoint")])
def test_a_crafted_policy_or_checkpoint_runs_nothing_and_says_why_in_one_line(tmp_path, loader, what, style):
    marker = tmp_path / "ran"
    path = crafted_file(tmp_path / "shared.pt", marker, style)
    with pytest.raises(SlackrlError) as exc:
        loader(path)
    message = one_line(exc)
    assert not marker.exists()
    assert message.startswith(f"{what} {path} was not loaded")
    assert f"pickled Python object ({os.system.__module__}.system)" in message


def test_eval_of_a_database_naming_a_crafted_policy_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    db = tmp_path / "shared.db"
    experiment = Experiment("ev", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 300), overrides=TINY,
                            test_episodes=2)
    writer = StoreWriter(connect(db))
    (row,) = writer.register(experiment, experiment.runs())
    (tmp_path / "policies").mkdir()
    policy = crafted_file(tmp_path / "policies" / "run-1.pt", marker)
    writer.write([RunStarted(row.run_id), RunFinished(row.run_id, policy_path=str(policy))])
    writer.conn.close()
    summary = run_eval(str(db), "ev", episodes=2, workers=1)
    assert not marker.exists()
    assert summary.tested == [] and "was not loaded" in summary.errors[row.run_id]


def test_resuming_from_a_crafted_checkpoint_fails_that_run_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    checkpoint = crafted_file(tmp_path / "ck.pt", marker)
    spec = GroupSpec("Pendulum-v1", build_config("sb3", TINY), Budget("episodes", 1),
                     (MemberSpec(1, "sac", 0, str(checkpoint)),), str(tmp_path))
    sink = ListSink()
    GroupTrainer(spec, sink)
    (failed,) = sink.of_type(RunFailed)
    assert not marker.exists() and "was not loaded" in failed.error


def test_damaged_files_give_one_line_each(tmp_path):
    good = tmp_path / "good.pt"
    save_tensors({"format": 1, "x": torch.zeros(3)}, good)
    cases = {"truncated": good.read_bytes()[:100], "garbage": b"not a torch file", "empty": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(SlackrlError) as exc:
            load_checkpoint(tmp_path / name)
        assert one_line(exc).startswith(f"checkpoint {tmp_path / name} is corrupt or unreadable: ")
    with pytest.raises(SlackrlError, match="is missing"):
        load_policy(tmp_path / "absent.pt")


def test_saving_refuses_what_the_safe_loader_could_not_read(tmp_path):
    path = tmp_path / "ck.pt"
    for bad, where in [({"progress": {"episodes": np.int64(2)}}, "['progress']['episodes']"),
                       ({"low": np.zeros(2)}, "['low']"), ({"x": [1, {2, 3}]}, "['x'][1]")]:
        with pytest.raises(TypeError, match=re.escape(f"value{where} is a")):
            save_tensors(bad, path)
        assert not path.exists() and list(tmp_path.iterdir()) == []  # nothing half-written left behind


# ----------------------------------------------------------------------------- files of the previous release
def test_a_policy_of_the_previous_release_loads_and_acts_as_before():
    policy = load_policy(FIXTURES / "policy-v1.pt")
    obs = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, -2.0], [-0.5, 0.5, 3.0]]])
    with torch.no_grad():
        actions = policy.actor.deterministic(obs).flatten().tolist()
    # the previous release's actions for these observations (computed with its weights_only=False loader)
    assert actions == [0.023921232670545578, -0.17713451385498047, -0.007479878142476082]
    assert policy.task == "Pendulum-v1" and policy.config.hidden == (8, 8)
    np.testing.assert_array_equal(policy.action_low, [-2.0])
    np.testing.assert_array_equal(policy.action_high, [2.0])


def test_a_checkpoint_of_the_previous_release_resumes(tmp_path, one_torch_thread):
    saved = torch.load(FIXTURES / "checkpoint-v1.pt", weights_only=True)
    config = build_config("sb3", {"hidden": [8, 8], "batch_size": 16, "buffer_size": 600, "learning_starts": 200,
                                  "checkpoint_every": 2})
    spec = GroupSpec("Pendulum-v1", config, Budget("episodes", 3),
                     (MemberSpec(1, "slack", 0, str(FIXTURES / "checkpoint-v1.pt")),), str(tmp_path))
    sink = ListSink()
    trainer = GroupTrainer(spec, sink)
    assert sink.of_type(RunFailed) == []
    learner = trainer.learner
    for name, value in saved["learner"]["actor"].items():
        torch.testing.assert_close(learner.actor.state_dict()[name][0], value, rtol=0, atol=0)
    assert learner.temperature.state_dict()["log_alpha"][0] == saved["learner"]["temperature"]["log_alpha"]
    torch.testing.assert_close(trainer.buffer.obs[0, :402], saved["buffer"]["obs"], rtol=0, atol=0)
    assert learner.replay_rngs[0].bit_generator.state == saved["learner"]["replay_rng"]
    assert trainer.counters[0].env_steps == 400 and trainer.counters[0].episodes == 2
    trainer.run()
    (started,) = sink.of_type(RunStarted)
    (episode,) = sink.of_type(EpisodeEnded)
    (finished,) = sink.of_type(RunFinished)
    assert started.resumed_from_episode == 2
    assert (episode.episode, episode.env_step, episode.length) == (2, 600, 200)
    assert all(np.isfinite(getattr(episode, k)) for k in ("critic_loss", "actor_loss", "alpha_loss", "delta_loss"))
    assert load_policy_bytes(finished.policy, "the policy").task == "Pendulum-v1"


# ----------------------------------------------------------------------------- which files a run owns
def test_owned_by_run_accepts_only_the_runs_own_names_in_the_databases_folders(tmp_path, monkeypatch):
    root = tmp_path / "results"
    ck, pol = root / "checkpoints", root / "policies"
    for folder in (ck, pol, tmp_path / "elsewhere" / "checkpoints"):
        folder.mkdir(parents=True)
    own = {
        ck / "db-run-7-ep12.pt", ck / ".db-run-7-ep12.pt.4242.tmp", pol / "db-run-7.pt", pol / ".db-run-7.pt.1.tmp",
        root / "policies" / ".." / "checkpoints" / "db-run-7-ep3.pt",  # another spelling of checkpoints/
    }
    foreign = {
        ck / "db-run-71-ep12.pt", ck / "db-run-1-ep12.pt", ck / "other-run-7-ep12.pt", ck / "db-run-7-ep12.pt.bak",
        ck / "db-run-7-epX.pt", ck / "db-run-7.pt", pol / "db-run-7-ep12.pt", ck / "sub" / "db-run-7-ep12.pt",
        ck / ".." / "db-run-7-ep12.pt", root / "db-run-7-ep12.pt", tmp_path / "elsewhere" / "checkpoints" / "db-run-7-ep12.pt",
        Path("/etc/passwd"), Path(""), ck / "bad\0name.pt", Path("bad\0dir") / "db-run-7-ep12.pt",
    }
    assert {p for p in own | foreign if artifacts.owned_by_run(p, root, "db-", 7)} == own
    monkeypatch.chdir(tmp_path)  # a relative results folder and a relative path name the same files
    assert artifacts.owned_by_run("results/checkpoints/db-run-7-ep2.pt", tmp_path / "results", "db-", 7)
    assert artifacts.owned_by_run(ck / "db-run-7-ep2.pt", "results", "db-", 7)


def test_file_names_and_the_checkpoints_of_one_run(tmp_path):
    assert artifacts.checkpoint_path(tmp_path, "db-", 3, 40) == tmp_path / "checkpoints" / "db-run-3-ep40.pt"
    assert artifacts.policy_path(tmp_path, "db-", 3) == tmp_path / "policies" / "db-run-3.pt"
    (tmp_path / "checkpoints").mkdir()
    names = ["db-run-3-ep40.pt", ".db-run-3-ep50.pt.99.tmp", "db-run-33-ep40.pt", "x-run-3-ep40.pt"]
    for name in names:
        (tmp_path / "checkpoints" / name).write_bytes(b"")
    assert [p.name for p in artifacts.run_checkpoints(tmp_path, "db-", 3)] == names[1::-1]


# ----------------------------------------------------------------------------- deletion is confined
@pytest.fixture
def book(tmp_path):
    """A registered run in tmp_path/book.db, its checkpoint folder, and a precious file outside it."""
    experiment = Experiment("book", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 9), overrides=TINY)
    conn = connect(tmp_path / "book.db")
    writer = StoreWriter(conn)
    (row,) = writer.register(experiment, experiment.runs())
    (tmp_path / "checkpoints").mkdir()
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me")
    yield writer, row.run_id, precious
    conn.close()


def name_in_db(conn: sqlite3.Connection, run_id: int, path: str) -> None:
    conn.execute("UPDATE runs SET checkpoint_path = ?, checkpoint_episode = 4 WHERE run_id = ?", (path, run_id))


@pytest.mark.parametrize("spelling", ["outside", "traversal", "other run", "symlink"])
def test_a_row_naming_a_file_that_is_not_the_runs_own_does_not_get_it_deleted(book, tmp_path, spelling):
    writer, rid, precious = book
    target = {"outside": precious, "traversal": tmp_path / "checkpoints" / ".." / "precious.txt",
              "other run": tmp_path / "checkpoints" / f"run-{rid + 1}-ep4.pt",
              "symlink": tmp_path / "checkpoints" / f"run-{rid}-ep4.pt"}[spelling]
    if spelling == "other run":
        target.write_text("another run's")
    if spelling == "symlink":  # the run's own name, a link to a file elsewhere: the link goes, the file stays
        target.symlink_to(precious)
    name_in_db(writer.conn, rid, str(target))
    finished = RunFinished(rid, policy_path=str(tmp_path / "policies" / f"run-{rid}.pt"), episodes=9, env_steps=90)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        writer.write([finished])
    assert precious.read_text() == "keep me"
    warned = [w for w in caught if issubclass(w.category, SlackrlWarning)]
    if spelling == "symlink":
        assert not target.is_symlink() and warned == []
    else:
        assert target.exists()
        (warning,) = warned
        assert f"run {rid}: left {target} in place" in str(warning.message)
    assert writer.conn.execute("SELECT status, checkpoint_path FROM runs WHERE run_id = ?", (rid,)).fetchone() == (
        "finished", None)


def test_superseded_and_restarted_checkpoints_outside_the_folder_are_kept(book, tmp_path):
    writer, rid, precious = book
    name_in_db(writer.conn, rid, str(precious))
    own = tmp_path / "checkpoints" / f"run-{rid}-ep6.pt"
    own.write_bytes(b"state")
    with pytest.warns(SlackrlWarning, match="precious.txt in place"):
        writer.write([CheckpointSaved(rid, path=str(own), episode=6)])  # supersedes the named file
    name_in_db(writer.conn, rid, str(precious))
    with pytest.warns(SlackrlWarning, match="precious.txt in place"):  # a fresh start replaces the named file
        writer.write([RunStarted(rid, resumed_from_episode=None, checkpoint=None, env_steps=0)])
    assert precious.read_text() == "keep me" and own.exists()


def test_train_resuming_from_a_checkpoint_in_another_folder_leaves_that_file(tmp_path, one_torch_thread):
    """A shared database names a real checkpoint of some other results folder: the run resumes from it and
    finishes, and the other folder keeps its file."""
    experiment = Experiment("share", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 2), overrides=TINY,
                            test_episodes=2)
    theirs, mine = tmp_path / "theirs", tmp_path / "mine"
    run_experiment(experiment, str(theirs / "r.db"), SweepOptions(workers=1, device="cpu", results_dir=str(theirs),
                                                                   keep_checkpoints=True))
    (their_checkpoint,) = (theirs / "checkpoints").iterdir()
    mine.mkdir()
    conn = sqlite3.connect(theirs / "r.db")
    conn.execute("UPDATE runs SET status = 'interrupted', finished_at = NULL")
    conn.commit()
    conn.execute(f"VACUUM INTO '{mine / 'r.db'}'")
    conn.close()
    with pytest.warns(SlackrlWarning, match=f"left {their_checkpoint} in place"):
        summary = run_experiment(experiment, str(mine / "r.db"),
                                 SweepOptions(workers=1, device="cpu", results_dir=str(mine)))
    assert summary.finished == summary.trained == [1]
    assert their_checkpoint.is_file()
    assert list((mine / "policies").iterdir()) == [mine / "policies" / "run-1.pt"]


def test_an_sb3_model_is_read_without_unpickling_its_data(tmp_path):
    import base64

    marker = tmp_path / "ran"
    weights = OrderedDict([("actor.latent_pi.0.weight", torch.randn(4, 3)), ("actor.latent_pi.2.weight", torch.randn(5, 4)),
                           ("actor.mu.weight", torch.randn(2, 5))])
    data = {
        "gamma": 0.98,
        "policy_kwargs": {":type:": "<class 'dict'>", ":serialized:": base64.b64encode(pickle.dumps(touch(marker))).decode(),
                          "net_arch": [4, 5]},
        "observation_space": {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": "AAAA", "dtype": "float32",
                              "_shape": [2, 2], "low": "[[-1.  -inf]\n [ 0.   0.5]]", "high": "[[1. inf]\n [2. 3.]]"},
        "action_space": {":type:": "<class 'gymnasium.spaces.discrete.Discrete'>", "dtype": "int64", "_shape": [],
                         "n": "3", "start": "0"},
    }
    path = sb3_zip(tmp_path / "m.zip", {"data": json.dumps(data).encode(), "policy.pth": torch_bytes(weights),
                                        "_stable_baselines3_version": b"2.9.2"})
    model = read_sb3_model(path)
    assert not marker.exists()
    assert ":serialized:" not in json.dumps(model.data) and model.data["policy_kwargs"]["net_arch"] == [4, 5]
    assert model.data["gamma"] == 0.98 and model.sb3_version == "2.9.2" and model.variables == {}
    assert all(torch.equal(model.policy[k], v) for k, v in weights.items()) and model.actor_hidden == (4, 5)
    obs = model.observation_space
    assert (obs.kind, obs.shape, obs.dtype) == ("Box", (2, 2), "float32")
    np.testing.assert_array_equal(obs.low, [[-1.0, -np.inf], [0.0, 0.5]])
    np.testing.assert_array_equal(obs.high, [[1.0, np.inf], [2.0, 3.0]])
    assert (model.action_space.kind, model.action_space.n, model.action_space.low) == ("Discrete", 3, None)


def test_a_crafted_or_broken_sb3_model_gives_one_line_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    crafted = sb3_zip(tmp_path / "crafted.zip", {"data": b"{}", "policy.pth": torch_bytes({"w": touch(marker)})})
    with pytest.raises(SlackrlError) as exc:
        read_sb3_model(crafted)
    assert not marker.exists() and one_line(exc).startswith(f"policy.pth of SB3 model {crafted} was not loaded")
    cases = {
        "notzip.zip": (None, "is not a zip archive"),
        "nopolicy.zip": ({"data": b"{}"}, "has no policy.pth"),
        "badjson.zip": ({"data": b"{", "policy.pth": torch_bytes({"w": torch.zeros(1)})}, "data of SB3 model"),
        "notdict.zip": ({"policy.pth": torch_bytes([torch.zeros(1)])}, "is not a state dict"),
    }
    for name, (members, message) in cases.items():
        path = tmp_path / name
        if members is None:
            path.write_bytes(b"PK not really")
        else:
            sb3_zip(path, members)
        with pytest.raises(SlackrlError) as exc:
            read_sb3_model(path)
        assert message in one_line(exc)


def test_a_real_sb3_sac_model_reads_back_its_weights_and_spaces(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    model = sb3.SAC("MlpPolicy", env, policy_kwargs={"net_arch": [8, 6]}, buffer_size=100, seed=0, device="cpu")
    model.save(tmp_path / "sac.zip")
    read = read_sb3_model(tmp_path / "sac.zip")
    expected = model.policy.state_dict()
    assert read.policy.keys() == expected.keys() and all(torch.equal(read.policy[k], expected[k]) for k in expected)
    assert torch.equal(read.variables["log_ent_coef"], model.log_ent_coef.detach())
    assert read.actor_hidden == (8, 6) and read.data["gamma"] == model.gamma and read.sb3_version == sb3.__version__
    for space, theirs in ((read.observation_space, env.observation_space), (read.action_space, env.action_space)):
        assert (space.kind, space.shape, space.dtype) == ("Box", theirs.shape, str(theirs.dtype))
        np.testing.assert_array_equal(space.low, theirs.low)
        np.testing.assert_array_equal(space.high, theirs.high)


def test_a_policy_file_of_another_format_is_refused(tmp_path):
    blob = torch.load(FIXTURES / "policy-v1.pt", weights_only=True)
    path = tmp_path / "future.pt"
    torch.save({**blob, "format": 99}, path)
    with pytest.raises(SlackrlError, match=r"has format 99; this slackrl reads format 1"):
        load_policy(path)
