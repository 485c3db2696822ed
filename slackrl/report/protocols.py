"""Test protocols: tests of another episode count or perturbation are another test set, never mixed with these.

A protocol is (episodes, p, amplitude, perturb_squash) of one test kind on one task. The report shows one protocol
per task and kind: the experiment's configured episode count (or the one ``slackrl report --tests N`` asks for),
and among the sets of that count the perturbation most runs were tested with; each run contributes its newest set
of that protocol. Sets of any other protocol are left out and named.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from slackrl.errors import ConfigError

SET_COLUMNS = ["test_set_id", "run_id", "task", "kind", "p", "amplitude", "perturb_squash"]


@dataclass(frozen=True)
class Protocol:
    """How one kind of test was run on one task."""

    task: str
    kind: str
    episodes: int
    p: float
    amplitude: float
    perturb_squash: str

    def describe(self) -> str:
        """'10 episodes', or '10 episodes, p = 0.2, amplitude 0.2, tanh' for perturbed tests."""
        if self.kind != "perturbed":
            return f"{self.episodes} episodes"
        squash = f", {self.perturb_squash}" if self.perturb_squash else ""
        return f"{self.episodes} episodes, p = {self.p:g}, amplitude {self.amplitude:g}{squash}"


def test_sets(tests: pd.DataFrame) -> pd.DataFrame:
    """One row per stored test set: its ids, task, kind, perturbation and number of episodes."""
    if tests.empty:
        return pd.DataFrame(columns=SET_COLUMNS + ["episodes"])
    defaults = {"p": 0.0, "amplitude": 0.0, "perturb_squash": ""}  # frames from before slackrl recorded them
    frame = tests.assign(**{c: v for c, v in defaults.items() if c not in tests})
    frame["perturb_squash"] = frame["perturb_squash"].fillna("").astype(str)  # a CSV reads '' as NaN
    return frame.groupby(SET_COLUMNS, as_index=False, dropna=False).size().rename(columns={"size": "episodes"})


@dataclass
class Chosen:
    """The tests of the chosen protocols, the protocols, and one line per left-out group of sets."""

    tests: pd.DataFrame
    protocols: list[Protocol]
    left_out: list[str]


def choose_protocols(tests: pd.DataFrame, configured: int | None, asked: int | None = None,
                     labels: dict[str, str] | None = None) -> Chosen:
    """Keep one protocol per (task, kind): ``asked`` episodes (``--tests``; a task and kind without such tests
    is left out), else ``configured`` where such tests exist, else the episode count most runs have; then the
    perturbation most runs have (ties: more episodes, then the newest set)."""
    if asked is not None and (isinstance(asked, bool) or not isinstance(asked, int) or asked < 1):
        raise ConfigError(f"--tests {asked!r}: expected a positive number of test episodes")
    labels = labels or {}
    sets = test_sets(tests)
    keep: list[int] = []
    protocols: list[Protocol] = []
    left_out: list[str] = []
    for (task, kind), group in sets.groupby(["task", "kind"], sort=False):
        wanted = asked if asked is not None else configured
        sizes = sorted(set(group["episodes"]))
        if wanted in sizes:
            candidates = group[group["episodes"] == wanted]
        elif asked is not None:
            left_out.append(f"{labels.get(task, task)} {kind} tests: none of {asked} episodes (stored: "
                            f"{', '.join(map(str, sizes))} episodes)")
            continue
        else:
            candidates = group
        key = ["episodes", "p", "amplitude", "perturb_squash"]
        ranked = candidates.groupby(key, as_index=False, dropna=False).agg(
            runs=("run_id", "nunique"), newest=("test_set_id", "max"))
        best = ranked.sort_values(["runs", "episodes", "newest"], ascending=False).iloc[0]
        protocol = Protocol(task, kind, int(best["episodes"]), float(best["p"]), float(best["amplitude"]),
                            str(best["perturb_squash"]))
        same = (group[key[0]] == protocol.episodes) & (group["p"] == protocol.p) & \
               (group["amplitude"] == protocol.amplitude) & (group["perturb_squash"] == protocol.perturb_squash)
        keep += list(group[same].groupby("run_id")["test_set_id"].max())
        protocols.append(protocol)
        others = group[~same]
        for sig, other in others.groupby(key, dropna=False):
            described = Protocol(task, kind, int(sig[0]), float(sig[1]), float(sig[2]), str(sig[3])).describe()
            runs = other["run_id"].nunique()
            left_out.append(f"{labels.get(task, task)} {kind} tests of {described} ({runs} run{'s' if runs != 1 else ''})"
                            f" left out: the report shows {protocol.describe()}"
                            + (f" (`--tests {int(sig[0])}` shows those)" if int(sig[0]) != protocol.episodes else ""))
    chosen = tests[tests["test_set_id"].isin(keep)].reset_index(drop=True) if len(tests) else tests
    return Chosen(chosen, protocols, left_out)


def summary(protocols: list[Protocol], labels: dict[str, str] | None = None) -> str:
    """One line naming the protocols shown, per kind: 'deterministic: 10 episodes; perturbed: 10 episodes, p = 0.2
    (Pendulum-v1), 0.05 (HopperM), amplitude 0.2, tanh' style, tasks named only where they differ."""
    labels = labels or {}
    parts = []
    kinds = dict.fromkeys(p.kind for p in protocols)
    for kind in sorted(kinds, key=lambda k: (k != "deterministic", k != "perturbed")):  # then conditions, as stored
        of_kind = [p for p in protocols if p.kind == kind]
        texts: dict[str, list[str]] = {}
        for p in of_kind:
            texts.setdefault(p.describe(), []).append(labels.get(p.task, p.task))
        if len(texts) == 1:
            parts.append(f"{kind}: {next(iter(texts))}")
        else:
            parts.append(f"{kind}: " + "; ".join(f"{t} ({', '.join(tasks)})" for t, tasks in texts.items()))
    return " · ".join(parts)
