"""The package's import structure: no circles, and every module imports on its own.

The graph counts every ``import`` and ``from ... import`` of a stereo_dic module anywhere in a
file, inside functions too: an import moved into a function to dodge a circle is still a
circle for a reader (and for the next refactor).
"""
from __future__ import annotations

import ast
import random
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "stereo_dic"


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The stereo_dic modules ``name`` imports (a package's import of its own submodules
    through ``from . import x`` counts as importing x)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return {m for m in found if m in known and m != name}


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in g:
        if v not in index:
            visit(v)
    return found


def _without_packages(g: dict[str, set[str]]) -> dict[str, set[str]]:
    """A package's ``__init__`` that re-exports its modules is not a circle with them."""
    packages = {m for m, p in modules().items() if p.name == "__init__.py"}
    return {m: {d for d in deps if d not in packages or not d.startswith(m.rpartition(".")[0])}
            for m, deps in g.items()}


def test_there_is_no_import_circle():
    found = cycles(_without_packages(graph()))
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_module_imports_in_a_fresh_interpreter_in_any_order():
    names = sorted(modules())
    names = [n for n in names if not n.endswith("__main__")]
    random.Random(0).shuffle(names)
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\n"
    result = subprocess.run([sys.executable, "-c", code, *names], capture_output=True,
                            text=True, timeout=300, cwd=REPO)
    assert result.returncode == 0, result.stderr[-3000:]


def test_the_record_layer_sits_between_ros_and_nodes():
    """``stereo_dic.record`` (the writer of run folders) imports only ``core``, ``ros`` and
    ``errors``: ``process`` (nodes) and ``report`` build on it, never the other way round."""
    allowed = ("stereo_dic.core", "stereo_dic.ros", "stereo_dic.errors", "stereo_dic.record")
    g = graph()
    wrong = {m: sorted(d for d in deps if not d.startswith(allowed) and d != "stereo_dic")
             for m, deps in g.items() if m.startswith("stereo_dic.record")}
    assert not {m: d for m, d in wrong.items() if d}, wrong
    assert g["stereo_dic.record.live"], "the graph found no import of the record package"
