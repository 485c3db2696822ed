"""The layering of the package, read from its import statements with ``ast`` (nothing is imported)."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "slackrl"
FORBIDDEN = {  # layer -> what its modules must not import, at any depth of the code
    "algo": ("slackrl.store", "slackrl.sweep", "slackrl.report", "slackrl.evaluation", "slackrl.train", "gymnasium"),
    "store": ("torch", "gymnasium", "slackrl.algo", "slackrl.train", "slackrl.tasks"),
    "report": ("torch", "gymnasium", "slackrl.algo", "slackrl.train", "slackrl.tasks"),
    "tasks": ("torch", "slackrl.algo", "slackrl.train", "slackrl.sweep", "slackrl.store", "slackrl.evaluation",
              "slackrl.report"),
}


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


def broken_rules(graph: dict[str, set[str]]) -> list[str]:
    """'module imports name' for every import that its layer forbids."""
    return [
        f"{module} imports {name}"
        for module, names in sorted(graph.items())
        for banned in FORBIDDEN.get(module.split(".")[1] if "." in module else "", ())
        for name in sorted(names)
        if name == banned or name.startswith(banned + ".")
    ]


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


def test_no_import_cycles():
    assert find_cycle(import_graph(PACKAGE, top_level_only=True)) is None


@pytest.mark.parametrize(
    "module, source, expected",
    [
        ("algo/bad.py", "def f():\n    from slackrl.store import db\n", "slackrl.algo.bad imports slackrl.store"),
        ("report/bad.py", "import torch\n", "slackrl.report.bad imports torch"),
        ("store/bad.py", "from gymnasium import spaces\n", "slackrl.store.bad imports gymnasium"),
    ],
)
def test_a_broken_rule_is_reported(tmp_path, module, source, expected):
    (tmp_path / "slackrl" / module).parent.mkdir(parents=True)
    (tmp_path / "slackrl" / module).write_text(source)
    assert expected in broken_rules(import_graph(tmp_path / "slackrl"))


def test_a_cycle_is_reported(tmp_path):
    (tmp_path / "slackrl").mkdir()
    (tmp_path / "slackrl" / "a.py").write_text("from slackrl.b import x\n")
    (tmp_path / "slackrl" / "b.py").write_text("import slackrl.a\n")
    (tmp_path / "slackrl" / "c.py").write_text("def f():\n    import slackrl.a\n")
    assert find_cycle(import_graph(tmp_path / "slackrl", top_level_only=True)) == ["slackrl.a", "slackrl.b", "slackrl.a"]


def test_only_the_store_imports_sqlite3():
    """One door to the database: every other layer goes through store's writer and read API."""
    graph = import_graph(PACKAGE)
    assert sorted(m for m, names in graph.items() if "sqlite3" in names and not m.startswith("slackrl.store")) == []
