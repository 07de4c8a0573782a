"""The shape of the code, read from its source: no import circle, rooms of a bounded size, no
history (commit hashes, issue numbers) in the manual or the code."""

import ast
import re
from pathlib import Path

from tests.conftest import ROOT

# the package each source folder is installed as (pyproject.toml's package-dir)
PACKAGES = {"evsim": "evsim", "mechanisms": "evsim.mechanisms", "studies": "evsim.studies"}
LIMITS = {"module": 400, "class": 300, "function": 60}  # lines


def _modules() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = [package, *path.relative_to(ROOT / folder).with_suffix("").parts]
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of ours that ``name`` imports anywhere (at the top or inside functions).
    ``from pkg import sub`` names the submodule; ``from pkg import thing`` the package."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            subs = {f"{module}.{a.name}" for a in node.names if f"{module}.{a.name}" in modules}
            found |= subs | ({module} if len(subs) < len(node.names) else set())
    return {m for m in found if m in modules and m != name}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iteratively)."""
    index, low, stack, on_stack, out, counter = {}, {}, [], set(), [], 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    out.append(sorted(component))
    return out


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle():
    """Counting a package's imports of its submodules and imports inside functions."""
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert _cycles(graph) == []


def _sizes() -> dict[str, int]:
    out = {}
    for folder in ("evsim", "mechanisms"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            text = path.read_text()
            out[f"module {rel}"] = len(text.splitlines())
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    kind = "class" if isinstance(node, ast.ClassDef) else "function"
                    size = node.end_lineno - node.lineno + 1
                    out[f"{kind} {rel}:{node.name}"] = max(size, out.get(f"{kind} {rel}:{node.name}", 0))
    return out


def test_rooms_stay_within_their_size():
    sizes = _sizes()
    assert sizes, "no module measured: the scan found no source"
    over = {k: n for k, n in sizes.items() if n > LIMITS[k.split()[0]]}
    assert over == {}, f"over the limits {LIMITS} (lines): split them"


# a word of 7-40 hex digits with a letter and a digit in it (a commit, short or long), not 0x...
HASH = re.compile(r"(?<![0-9A-Za-z_x.-])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![0-9A-Za-z_])")
ISSUE = re.compile(r"\bissues?\s+#?\d+|\(#\d+\)|\bgh-\d+", re.IGNORECASE)


def test_the_scanner_sees_history():
    assert HASH.search("measured at commit 30b1fdb") and ISSUE.search("issue 16's families")
    assert HASH.search("(d0d5fbb)") and not HASH.search("0x1f3a9b2c") and not HASH.search("1234567 sessions")
    assert not HASH.search("the dedfaced run") and HASH.search("a 2f4e6a8c0b1d3e5f7a9c merge")
    assert ISSUE.search("see (#12)") and not ISSUE.search("the 16 families")


def test_no_commit_hash_or_issue_number_in_the_manual_or_the_code():
    """History goes to CHANGELOG.md and the commit messages."""
    found = []
    for folder in ("docs", "evsim", "mechanisms"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix not in (".md", ".py", ".yaml") or not path.is_file():
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if HASH.search(line) or ISSUE.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert found == []
