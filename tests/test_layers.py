"""The layers, read from the code's own imports (every import, inside functions too)."""

import ast
from pathlib import Path

from tests.conftest import ROOT

# the repository's folders and the packages they are installed as (pyproject's package-dir)
PACKAGES = {"evsim": "evsim", "mechanisms": "evsim.mechanisms", "studies": "evsim.studies", "conf": "evsim.conf"}
PLUGINS = ("evsim.mechanisms", "evsim.studies")


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGES[parts[0]], *parts[1:]])


def _is(name: str, packages) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def _imports() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            mod = _module(path)
            found = set()
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    found |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    found.add(node.module)
                    found |= {f"{node.module}.{a.name}" for a in node.names}
            graph[mod] = found
    return graph


def _project_edges(graph):
    mods = set(graph)
    edges = {}
    for mod, names in graph.items():
        targets = set()
        for name in names:
            # the longest project module the name lives in (evsim.world.STATUS -> evsim.world)
            parts = name.split(".")
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in mods and cand != mod:
                    targets.add(cand)
                    break
        edges[mod] = targets
    return edges


def test_no_import_circle():
    edges = _project_edges(_imports())
    # a package's __init__ importing its own submodules is not a circle
    def own(a, b):
        return b.startswith(a + ".")
    seen, stack, cycles = {}, [], []

    def visit(m):
        seen[m] = 1
        stack.append(m)
        for t in edges.get(m, ()):
            if own(m, t):
                continue
            if seen.get(t) == 1:
                cycles.append([*stack[stack.index(t):], t])
            elif t not in seen:
                visit(t)
        stack.pop()
        seen[m] = 2

    for m in sorted(edges):
        if m not in seen:
            visit(m)
    assert not cycles, f"import circles: {cycles}"


def test_upward_imports():
    graph = _imports()
    for mod, names in graph.items():
        if not _is(mod, PLUGINS):
            assert not any(_is(n, PLUGINS) for n in names), f"{mod}: the library imports a plugin or a study"
        if _is(mod, ("evsim.mechanisms",)):
            assert not any(_is(n, ("evsim.studies",)) for n in names), f"{mod}: a mechanism imports a study"
        if _is(mod, ("evsim.mechanisms", "evsim.agents", "evsim.solvers", "evsim.formulation", "evsim.market",
                       "evsim.negotiation")):
            bad = [n for n in names if n.split(".")[0] == "simpy"
                   or n.startswith(("evsim.world", "evsim.app", "evsim.comms"))]
            assert not bad, f"{mod} imports {bad}: mechanisms, agents and solvers never see the world or its clocks"


def test_the_test_reads_the_imports_it_should():
    """The walker itself: it sees imports inside functions (the circles used to hide there)."""
    graph = _imports()
    assert "evsim.app" in graph["evsim.__main__"] and "evsim.results" in graph["evsim.__main__"]
    assert "evsim.app" in graph["evsim.studies.common"]
    assert "evsim.solvers.ipm" in graph["evsim.solvers.central"]


def test_the_world_only_simulates():
    """What the market is told is the information model's: the world imports no departure or
    information code (it is handed a model), and the information model never imports the world."""
    edges = _project_edges(_imports())
    world = {m for m in edges if _is(m, ("evsim.world",))}
    for mod in world:
        bad = sorted(t for t in edges[mod] if _is(t, ("evsim.departures", "evsim.information")))
        assert not bad, f"{mod} imports {bad}: the world asks its information model, it does not hold one"
    assert not any(_is(t, ("evsim.world", "simpy")) for t in edges["evsim.information"])
    assert "evsim.departures" in edges["evsim.information"]  # the walker sees the model's own imports
