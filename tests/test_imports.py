"""The project's import graph: no circles between top-level modules, the judge (replay.py) apart
from the planner, the planner's parts below its one entry point, the shared floor (spec, robot,
robots, ballistics) below both, and no module reaching into another module's private names.

The graph is read from the source with ``ast``; nothing is imported. An edge is any
``import x`` or ``from x import y`` anywhere in a module (at module level, inside functions and
classes), and any ``importlib.import_module("x")`` or ``__import__("x")`` call with a literal
name. The project's modules are the top-level ``*.py`` files; ``bench/*.py`` are read as
importers only (nothing imports them). ``tests/`` is not part of the graph.

The first tests check the walker itself on made-up sources, so that it is seen to fail.
"""

from __future__ import annotations

import ast
from collections import deque
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# The parts of the online planner, below its one entry point ``planner.py``.
PLANNER_PARTS = ("planner_types", "planner_sampling", "planner_windows", "planner_timeline", "planner_check",
                 "planner_replan")
# What the judge must not lean on: it replays a log without trusting the planner's code.
PLANNER_SIDE = ("throw_task", "dmmp", "plan", "planner", "trajopt", "baselines", "train", "transitions",
                "kernels", "logwriter", "checkpoint_io", *PLANNER_PARTS)
# Below both the planner and the judge: the units, the robots and the ball. They reach neither side.
SHARED = ("spec", "robot", "robots", "ballistics")
# The judge's side: the replay and the log format it reads.
JUDGE_PREFIXES = ("replay", "planlog")


# --------------------------------------------------------------------------------------
# The walker
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Edge:
    """``importer`` imports the project module ``imported`` at ``importer``'s line ``line``."""

    importer: str
    imported: str
    line: int
    how: str  # e.g. "import", "from ... import", "importlib.import_module", and where: "in f"

    def __str__(self) -> str:
        return f"{self.importer}:{self.line} {self.how}"


def _literal_name(call: ast.Call) -> str | None:
    """The first argument of a call, when it is a literal string."""
    if call.args and isinstance(call.args[0], ast.Constant) and isinstance(call.args[0].value, str):
        return call.args[0].value
    return None


class _ImportVisitor(ast.NodeVisitor):
    def __init__(self, importer: str, project: set[str]):
        self.importer, self.project = importer, project
        self.edges: list[Edge] = []
        self.scope: list[str] = []  # enclosing functions and classes
        self.import_module_names = {"__import__"}  # names bound to importlib.import_module, and __import__

    def _add(self, dotted: str, node: ast.AST, how: str) -> None:
        top = dotted.split(".")[0]
        if top in self.project:
            where = f" (in {'.'.join(self.scope)})" if self.scope else ""
            self.edges.append(Edge(self.importer, top, node.lineno, how + where))

    def _scoped(self, node) -> None:
        self.scope.append(node.name)
        self.generic_visit(node)
        self.scope.pop()

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _scoped

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node, f"import {alias.name}")

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level == 0 and node.module:  # a flat project has no relative imports
            self._add(node.module, node, f"from {node.module} import ...")
            if node.module == "importlib":
                self.import_module_names |= {a.asname or a.name for a in node.names
                                             if a.name == "import_module"}

    def visit_Call(self, node: ast.Call) -> None:
        f = node.func
        is_import_call = ((isinstance(f, ast.Attribute) and f.attr == "import_module"
                           and isinstance(f.value, ast.Name) and f.value.id == "importlib")
                          or (isinstance(f, ast.Name) and f.id in self.import_module_names))
        name = _literal_name(node) if is_import_call else None
        if name is not None:
            self._add(name, node, f"{ast.unparse(f)}({name!r})")
        self.generic_visit(node)


def import_edges(importer: str, source: str, project: set[str]) -> list[Edge]:
    """Every import of a module of ``project`` in ``source`` (the module ``importer``)."""
    visitor = _ImportVisitor(importer, project)
    visitor.visit(ast.parse(source, filename=importer))
    return visitor.edges


def import_graph(sources: dict[str, str], project: set[str] | None = None) -> dict[str, list[Edge]]:
    """``{module: its edges}`` for ``sources: {module name: source text}``; ``project`` defaults
    to the modules given."""
    project = set(sources) if project is None else project
    return {name: import_edges(name, text, project) for name, text in sources.items()}


def find_circles(graph: dict[str, list[Edge]]) -> list[list[Edge]]:
    """One circle (a list of edges, each ending where the next starts) per strongly connected
    group of modules that import each other, the shortest through its first module by name.

    A module importing itself (as ``cluster`` does inside a function it ships to Dask workers)
    is no circle between modules and is left out.
    """
    graph = {m: [e for e in edges if e.imported != m] for m, edges in graph.items()}
    succ = {m: sorted({e.imported for e in edges if e.imported in graph}) for m, edges in graph.items()}
    index, low, on_stack, stack, groups, counter = {}, {}, set(), [], [], [0]

    def strongconnect(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in succ[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            groups.append(group)

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    circles = []
    for group in sorted(groups, key=min):
        if len(group) > 1:
            circles.append(_shortest_path(graph, min(group), min(group), within=group))
    return circles


def _shortest_path(graph: dict[str, list[Edge]], start: str, goal: str, within=None) -> list[Edge]:
    """The fewest edges from ``start`` to ``goal`` (at least one), inside ``within`` if given."""
    queue, seen = deque([(start, [])]), set()
    while queue:
        v, path = queue.popleft()
        for e in sorted(graph.get(v, []), key=lambda e: (e.imported, e.line)):
            if within is not None and e.imported not in within:
                continue
            if e.imported == goal:
                return path + [e]
            if e.imported not in seen and e.imported in graph:
                seen.add(e.imported)
                queue.append((e.imported, path + [e]))
    return []


def reachable(graph: dict[str, list[Edge]], start: str) -> dict[str, list[Edge]]:
    """Every module ``start`` imports directly or through other modules of the graph, with the
    shortest chain of imports that gets there."""
    out, queue = {}, deque([(start, [])])
    while queue:
        v, path = queue.popleft()
        for e in graph.get(v, []):
            if e.imported not in out and e.imported != start:
                out[e.imported] = path + [e]
                queue.append((e.imported, path + [e]))
    return out


def describe(path: list[Edge]) -> str:
    """``a -> b -> a`` followed by where each import is."""
    names = " -> ".join([path[0].importer] + [e.imported for e in path])
    return f"{names}  [{'; '.join(str(e) for e in path)}]"


def private_uses(user: str, source: str, project: set[str]) -> list[str]:
    """Where ``source`` uses a private (leading underscore, not dunder) name of another project
    module: ``mod._name`` on an imported module, or ``from mod import _name``."""
    tree = ast.parse(source, filename=user)

    def private(name: str) -> bool:
        return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))

    modules, found = {}, []  # bound name -> project module
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                top = a.name.split(".")[0]
                if top in project and top != user:
                    modules[a.asname or top] = a.name if a.asname else top
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] in project and node.module != user:
                found += [f"{user}:{node.lineno} from {node.module} import {a.name}"
                          for a in node.names if private(a.name)]
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in modules and private(node.attr)):
            found.append(f"{user}:{node.lineno} {node.value.id}.{node.attr} ({modules[node.value.id]})")
    return found


def project_sources(root: Path = ROOT) -> tuple[dict[str, str], dict[str, str]]:
    """``(top-level modules, bench scripts)``, each ``{name: source}``; bench scripts as ``bench/x``."""
    top = {p.stem: p.read_text() for p in sorted(root.glob("*.py"))}
    bench = {f"bench/{p.stem}": p.read_text() for p in sorted((root / "bench").glob("*.py"))}
    return top, bench


# --------------------------------------------------------------------------------------
# The walker on made-up sources
# --------------------------------------------------------------------------------------
def test_walker_finds_a_circle_through_an_import_inside_a_function():
    graph = import_graph({"a": "import b\n", "b": "def load(path):\n    import a\n    return a.f(path)\n"})
    circles = find_circles(graph)
    assert [[(e.importer, e.imported) for e in c] for c in circles] == [[("a", "b"), ("b", "a")]]
    assert describe(circles[0]) == "a -> b -> a  [a:1 import b; b:2 import a (in load)]"


def test_walker_finds_circles_through_import_module_and_dunder_import():
    graph = import_graph({
        "a": "import importlib\n\ndef f():\n    return importlib.import_module('b')\n",
        "b": "def g():\n    return __import__('c')\n",
        "c": "from importlib import import_module as im\nx = im('a.sub')\n",
    })
    (circle,) = find_circles(graph)
    assert [e.importer for e in circle] == ["a", "b", "c"] and circle[-1].imported == "a"
    assert "importlib.import_module('b') (in f)" in circle[0].how


def test_walker_finds_a_circle_of_from_imports_but_not_a_module_importing_itself():
    graph = import_graph({"a": "from b import x\n", "b": "from c import y\n", "c": "from a import z\n",
                          "d": "def run():\n    import d\n", "e": "import d\n"})
    circles = find_circles(graph)
    assert [[e.importer for e in c] for c in circles] == [["a", "b", "c"]]
    assert find_circles(import_graph({"d": "def run():\n    import d\n"})) == []


def test_walker_passes_a_graph_without_circles_and_ignores_other_packages():
    graph = import_graph({
        "a": "import os\nimport numpy as np\nimport b\n",
        "b": "from torch import nn\nimport c\n",
        "c": "import importlib\nname = 'a'\nmod = importlib.import_module(name)  # not a literal name\n",
    })
    assert find_circles(graph) == []
    assert [(e.importer, e.imported) for edges in graph.values() for e in edges] == [("a", "b"), ("b", "c")]
    assert sorted(reachable(graph, "a")) == ["b", "c"] and reachable(graph, "c") == {}
    assert describe(reachable(graph, "a")["c"]) == "a -> b -> c  [a:3 import b; b:2 import c]"


def test_private_name_walker_flags_attribute_access_and_from_imports_only():
    source = ("import robot\nimport throw_task as tt\nimport numpy as np\n"
              "x = tt._POINT_FRAME, robot.PANDA, robot.__name__, np._private\n"
              "def f():\n    from robot import _rnea, PANDA\n    return _rnea\n"
              "_mine = 1\n")
    found = private_uses("user", source, {"robot", "throw_task", "user"})
    assert found == ["user:6 from robot import _rnea", "user:4 tt._POINT_FRAME (throw_task)"]
    assert private_uses("robot", "import robot\nrobot._own\n", {"robot"}) == []  # its own names


# --------------------------------------------------------------------------------------
# The project
# --------------------------------------------------------------------------------------
def _project_graph():
    top, bench = project_sources()
    assert {"replay", "robot", "spec", "throw_task", "dmmp"} <= set(top), f"not the project root: {ROOT}"
    return top, bench, import_graph(top), import_graph(bench, set(top))


def test_no_import_circles_between_top_level_modules():
    top, bench, graph, bench_graph = _project_graph()
    assert any(e.imported == "robot" for e in graph["throw_task"])  # the walker reads the real files
    # bench scripts import the project; a top-level module importing one of them would be a circle too
    assert not any(e.imported.startswith("bench") for edges in graph.values() for e in edges)
    circles = find_circles(graph)
    assert not circles, "import circles between top-level modules (lazy imports count):\n" + "\n".join(
        describe(c) for c in circles)


def test_spec_imports_nothing_of_the_project():
    _, _, graph, _ = _project_graph()
    assert graph["spec"] == [], f"spec.py must stay the bottom floor; it imports: {graph['spec']}"


def test_replay_imports_nothing_of_the_planner_directly_or_through_other_modules():
    _, _, graph, _ = _project_graph()
    direct = sorted({e.imported for e in graph["replay"]} & set(PLANNER_SIDE))
    assert not direct, f"replay.py imports the planner's side directly: {direct}: " + "; ".join(
        str(e) for e in graph["replay"] if e.imported in direct)
    through = {m: path for m, path in reachable(graph, "replay").items() if m in PLANNER_SIDE}
    assert not through, "replay.py reaches the planner's side through other modules:\n" + "\n".join(
        describe(p) for p in through.values())
    assert {e.imported for e in graph["replay"]} >= {"robot", "spec"}  # what it does lean on


def test_no_module_uses_another_modules_private_names():
    top, bench, _, _ = _project_graph()
    found = [use for name, text in {**top, **bench}.items() for use in private_uses(name, text, set(top))]
    assert not found, ("private names used across modules (make them public, or move the code):\n"
                       + "\n".join(found))


def test_the_shared_floor_reaches_neither_the_planner_nor_the_judge():
    _, _, graph, _ = _project_graph()
    assert set(SHARED) <= set(graph), f"missing shared modules: {set(SHARED) - set(graph)}"
    found = [describe(path) for m in SHARED for other, path in reachable(graph, m).items()
             if other in PLANNER_SIDE or other.startswith(JUDGE_PREFIXES)]
    assert not found, ("spec, robot, robots and ballistics sit below the planner and the judge; they "
                       "reach:\n" + "\n".join(found))


def test_the_planners_parts_sit_below_its_entry_point_and_know_nothing_of_logs_or_the_command_line():
    top, _, graph, _ = _project_graph()
    assert set(PLANNER_PARTS) <= set(top), f"missing planner parts: {set(PLANNER_PARTS) - set(top)}"
    above = ("planner", "plan", "logwriter", "planlog", "replay")
    found = [describe(path) for part in PLANNER_PARTS for m, path in reachable(graph, part).items()
             if m in above]
    assert not found, "a part of the planner reaches above it:\n" + "\n".join(found)
    assert set(PLANNER_PARTS) <= {e.imported for e in graph["planner"]}  # the entry point holds them all


def test_the_planners_modules_open_with_a_docstring_and_stay_under_600_lines():
    top, _, _, _ = _project_graph()
    for name in ("planner", "plan", "logwriter", *PLANNER_PARTS):
        tree = ast.parse(top[name])
        assert ast.get_docstring(tree), f"{name}.py opens without a docstring"
        lines = top[name].count("\n")
        assert lines <= 600, f"{name}.py has {lines} lines; split it (at most 600)"
