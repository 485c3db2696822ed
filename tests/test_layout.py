"""The layering of the package (docs/architecture.md), read from its import statements with ``ast``: every import,
deferred ones inside functions included, is checked; nothing is imported."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "slackrl"
CONTRACTS = {"errors", "config", "conditions", "experiments", "records"}
"""What every layer shares: errors, the config dataclasses, the experiment definitions, the record types."""
MAY_IMPORT: dict[str, set[str]] = {  # unit (a subpackage or a top-level module) -> the units it may import
    "errors": set(),
    "records": set(),
    "revisions": set(),
    "config": {"errors"},
    "conditions": {"errors"},
    "experiments": {"errors", "config", "conditions"},
    "files": {"errors"},
    "algo": {"errors", "config"},
    "tasks": {"errors", "conditions", "revisions"},
    "train": CONTRACTS - {"experiments"} | {"files", "algo", "tasks"},
    "store": CONTRACTS | {"files"},
    "sweep": CONTRACTS | {"files", "algo", "train", "store"},
    "evaluation": CONTRACTS | {"files", "algo", "train", "store", "sweep"},
    "export": {"errors", "records", "files", "store"},
    "report": CONTRACTS | {"files", "store", "export", "revisions"},
    "results": {"store"},
    "cli": {"*"},
}
"""The package root (``from slackrl import __version__``) may be imported by every unit."""
ONLY_IN: dict[str, set[str]] = {  # a third-party module -> the only units that may import it
    "sqlite3": {"store"},
    "torch": {"algo", "train", "sweep", "evaluation"},
    "gymnasium": {"tasks", "train", "evaluation"},
    "mujoco": {"tasks", "train"},
    "pybullet_envs_gymnasium": {"train"},
    "ray": {"sweep"},
    "typer": {"cli"},
}


def unit_of(module: str, package: Path) -> str | None:
    """'slackrl.store.db' -> 'store', 'slackrl.cli' -> 'cli'; None for the package root and names outside it."""
    parts = module.split(".")
    if parts[0] != "slackrl" or len(parts) == 1:
        return None
    return parts[1] if (package / parts[1]).is_dir() or (package / f"{parts[1]}.py").is_file() else None


def import_graph(package: Path, top_level_only: bool = False) -> dict[str, set[str]]:
    """module -> the modules it imports (``from a import b`` counts as both ``a`` and ``a.b``)."""
    graph = {}
    for path in package.rglob("*.py"):
        parts = path.relative_to(package.parent).with_suffix("").parts
        tree = ast.parse(path.read_text())
        nodes = tree.body if top_level_only else list(ast.walk(tree))
        names: set[str] = set()
        for node in nodes:
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
                names.update(f"{node.module}.{a.name}" for a in node.names)
        graph[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = names
    return graph


def broken_rules(graph: dict[str, set[str]], package: Path = PACKAGE) -> list[str]:
    """'module imports name' for every import its unit may not make, and 'module has no rule' for a unit that
    :data:`MAY_IMPORT` does not name."""
    broken = []
    for module, names in sorted(graph.items()):
        unit = unit_of(module, package)
        if unit is None:
            continue
        if unit not in MAY_IMPORT:
            broken.append(f"{module} has no rule")
            continue
        allowed = MAY_IMPORT[unit]
        for name in sorted(names):
            other = unit_of(name, package)
            if other is not None and other != unit and "*" not in allowed and other not in allowed:
                broken.append(f"{module} imports {name}")
            top = name.split(".")[0]
            if top in ONLY_IN and unit not in ONLY_IN[top]:
                broken.append(f"{module} imports {name}")
    return sorted(set(broken))


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of module-level imports among the package's own modules, or None (depth-first search).

    A module's own enclosing packages are not edges: Python initialises a package before its submodules."""
    edges = {m: sorted(n for n in names if n in graph and not (m == n or m.startswith(n + "."))) for m, names in graph.items()}
    done: set[str] = set()

    def visit(module: str, path: list[str]) -> list[str] | None:
        if module in path:
            return path[path.index(module):] + [module]
        if module in done:
            return None
        for n in edges[module]:
            if cycle := visit(n, path + [module]):
                return cycle
        done.add(module)
        return None

    return next((c for m in sorted(edges) if (c := visit(m, []))), None)


def test_layers_import_only_what_they_may():
    assert broken_rules(import_graph(PACKAGE)) == []


def test_every_unit_of_the_package_has_a_rule():
    units = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"} | {
        p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert units == set(MAY_IMPORT)


def test_the_top_level_holds_only_the_entry_points_and_the_shared_contracts():
    """At most 10 modules beside the subpackages: everything else lives in the layer it belongs to."""
    modules = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")
    assert len(modules) <= 10, modules


def test_the_layers_form_no_loop():
    """Apart from the CLI on top, no unit may import one that may import it back (directly or not)."""
    reach = {u: {v for v in allowed if v != "*"} for u, allowed in MAY_IMPORT.items()}
    changed = True
    while changed:  # transitive closure
        changed = False
        for u in reach:
            more = set().union(*(reach[v] for v in reach[u])) - reach[u]
            if more:
                reach[u] |= more
                changed = True
    assert [u for u in reach if u in reach[u]] == []


def test_no_import_cycles():
    assert find_cycle(import_graph(PACKAGE, top_level_only=True)) is None


@pytest.mark.parametrize(
    "module, source, expected",
    [
        ("algo/bad.py", "def f():\n    from slackrl.store import db\n", "slackrl.algo.bad imports slackrl.store"),
        ("report/bad.py", "import torch\n", "slackrl.report.bad imports torch"),
        ("store/bad.py", "from gymnasium import spaces\n", "slackrl.store.bad imports gymnasium"),
        ("report/bad.py", "def f():\n    import sqlite3\n", "slackrl.report.bad imports sqlite3"),
        ("experiments.py", "def f():\n    from slackrl.train.envs import task_revision\n",
         "slackrl.experiments imports slackrl.train.envs"),
        ("train/bad.py", "from slackrl.experiments import Budget\n", "slackrl.train.bad imports slackrl.experiments"),
        ("newthing.py", "x = 1\n", "slackrl.newthing has no rule"),
    ],
)
def test_a_broken_rule_is_reported(tmp_path, module, source, expected):
    root = tmp_path / "slackrl"
    for unit in ("algo", "report", "store", "train"):
        (root / unit).mkdir(parents=True)
        (root / unit / "__init__.py").write_text("")
    (root / "experiments.py").write_text("")
    (root / module).write_text(source)
    assert expected in broken_rules(import_graph(root), root)


def test_a_cycle_is_reported(tmp_path):
    (tmp_path / "slackrl").mkdir()
    (tmp_path / "slackrl" / "a.py").write_text("from slackrl.b import x\n")
    (tmp_path / "slackrl" / "b.py").write_text("import slackrl.a\n")
    (tmp_path / "slackrl" / "c.py").write_text("def f():\n    import slackrl.a\n")
    assert find_cycle(import_graph(tmp_path / "slackrl", top_level_only=True)) == ["slackrl.a", "slackrl.b", "slackrl.a"]
