"""The names of a run's files (its policy, its checkpoints), which files a run owns, and the output folders named
after a database (reports, exports).

The trainer that writes these files and the store that deletes them both read the names from here, so they
cannot drift apart. Torch-free: the store imports it.

Layout: policies under a database's results folder (the folder of the database unless told otherwise, on the
driver's disk), checkpoints under the storage folder (``--storage``: the results folder unless told otherwise; on a
cluster, a folder every node mounts)::

    {results}/policies/{prefix}run-{run_id}.pt
    {storage}/checkpoints/{prefix}run-{run_id}-ep{episode}.pt
    .{name}.{pid}.tmp                 (a file being written, beside the file it will become)

``prefix`` is the database's name plus '-' (:func:`file_prefix`), so two databases in one folder never share a file.
A report and an export go to ``{db folder}/{db name}-{experiment}/report`` and ``.../export/{format}``
(:func:`experiment_folder`), for the same reason.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

POLICIES = "policies"
CHECKPOINTS = "checkpoints"
IN_MEMORY = ":memory:"


def results_folder(db: str | Path) -> Path:
    """Where a database's policies (and, unless ``--storage`` says otherwise, checkpoints) live: its folder;
    results/ for an in-memory database."""
    return Path(db).parent if str(db) != IN_MEMORY else Path("results")


def file_prefix(db: str | Path) -> str:
    """The start of the names of a database's files: results/a.db and results/b.db never share a file."""
    return f"{Path(db).stem}-" if str(db) != IN_MEMORY else ""


def experiment_folder(db: str | Path | None, experiment: str) -> Path:
    """``{db folder}/{db name}-{experiment}`` (results/slackrl-demo for the default database), the home of an
    experiment's report and exports; results/{experiment} for an in-memory database or an open connection (None)."""
    safe = re.sub(r"[^\w.+-]", "_", experiment) or "experiment"
    if db is None or str(db) == IN_MEMORY:
        return Path("results") / safe
    return Path(db).parent / f"{Path(db).stem}-{safe}"


def policy_path(results_dir: str | Path, prefix: str, run_id: int) -> Path:
    """Where a finished run's policy goes."""
    return Path(results_dir) / POLICIES / f"{prefix}run-{run_id}.pt"


def checkpoint_path(storage: str | Path, prefix: str, run_id: int, episode: int) -> Path:
    """Where a run's checkpoint after ``episode`` episodes goes (one file per checkpointed episode)."""
    return Path(storage) / CHECKPOINTS / f"{prefix}run-{run_id}-ep{episode}.pt"


def checkpoint_episode(path: str | Path, prefix: str, run_id: int) -> int | None:
    """The episode in the name of one of this run's finished checkpoint files (None for any other name, a
    temporary file of a write in progress included)."""
    found = re.fullmatch(re.escape(f"{prefix}run-{int(run_id)}-ep") + r"(\d+)\.pt", Path(path).name)
    return int(found.group(1)) if found else None


def temporary_path(path: Path, pid: int | None = None) -> Path:
    """The file an atomic write fills before renaming it over ``path`` (hidden, named after the writing process)."""
    return path.with_name(f".{path.name}.{os.getpid() if pid is None else pid}.tmp")


def _name_pattern(prefix: str, run_id: int, kind: str) -> re.Pattern[str]:
    base = re.escape(f"{prefix}run-{int(run_id)}") + (r"-ep\d+\.pt" if kind == CHECKPOINTS else r"\.pt")
    return re.compile(rf"(?:{base})|(?:\.{base}\.\d+\.tmp)")


def owned_by_run(path: str | Path, results_dir: str | Path, prefix: str, run_id: int,
                 storage: str | Path | None = None) -> bool:
    """Whether ``path`` names one of this run's own files: directly inside ``results_dir``'s policies/ or
    ``storage``'s (default: ``results_dir``'s) checkpoints/ folder, with slackrl's name for this run there (a
    temporary file of such a write included).

    Only such files are ever deleted; a database row naming anything else is not trusted with a deletion."""
    path = Path(path)
    homes = {CHECKPOINTS: storage if storage is not None else results_dir, POLICIES: results_dir}
    try:
        parent = path.parent.resolve()  # the final component is not followed: unlinking it removes only that entry
        for kind, home in homes.items():
            if parent == (Path(home) / kind).resolve():
                return _name_pattern(prefix, run_id, kind).fullmatch(path.name) is not None
    except (OSError, ValueError):  # an unresolvable or malformed path is nobody's
        return False
    return False


def run_checkpoints(storage: str | Path, prefix: str, run_id: int) -> list[Path]:
    """Every checkpoint file of this run in ``storage``'s checkpoints/ folder, half-written ones included."""
    folder = Path(storage) / CHECKPOINTS
    if not folder.is_dir():
        return []
    pattern = _name_pattern(prefix, run_id, CHECKPOINTS)
    return sorted(p for p in folder.iterdir() if pattern.fullmatch(p.name))
