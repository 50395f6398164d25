"""The layering of the packages (docs/architecture.md), checked on the source with ``ast``.

Every ``.py`` file of hybrid/, baselines/ and compare/ is parsed (nothing is imported) and
every import of a project module is an edge: module-level, function-local and the
type-only ones under ``if TYPE_CHECKING:``. The rules:

(a) an import goes down or sideways in :data:`LAYERS`, never up;
(b) no import cycle (function-local imports included);
(c) at most :data:`MAX_LEVELS` imports in the longest chain of module-level imports
    inside compare/;
(d) hybrid and baselines never import compare;
(e) no function-local import of a project module (those are how cycles hide); imports of
    optional third-party dependencies (dask) stay local and are not edges here.

Each check is also run on a small constructed graph that breaks it, so that it can fail.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import import_graph as G  # noqa: E402

sys.path.remove(str(ROOT / "tools"))

#: The layers, lowest first: a module may import its own layer and the layers before it.
LAYERS: dict[str, int] = {
    "hybrid": 0,
    "baselines": 1,
    "compare": 2,  # the package's own __init__ (imports nothing)
    "compare.data": 3,
    "compare.core": 4,
    "compare.run": 5,
    "compare.report": 6,
    "compare.experiments": 7,
    "compare.cli": 8,
}
#: The most imports in a chain of module-level imports inside compare/.
MAX_LEVELS = 6
#: Function-local project imports that are known and left alone (none).
KNOWN_LOCAL: set[tuple[str, str]] = set()


def back_edges(imports, layers=LAYERS):
    """Imports that go up the layers: (source, target, line)."""
    out = []
    for imp in imports:
        ls, lt = G.layer_of(imp.source, layers), G.layer_of(imp.target, layers)
        if ls is None or lt is None:
            out.append((imp.source, imp.target, imp.line))  # a module outside every layer
        elif layers[lt] > layers[ls]:
            out.append((imp.source, imp.target, imp.line))
    return out


def all_edges(graph, known_local=frozenset()):
    """source -> targets over every import (local and type-only), without ``known_local``."""
    edges = {m: set() for m in graph.modules}
    for imp in graph.imports:
        if imp.target != imp.source and (imp.source, imp.target) not in known_local:
            edges[imp.source].add(imp.target)
    return edges


def local_imports(imports, known=frozenset()):
    return [(i.source, i.target, i.line) for i in imports
            if i.local and (i.source, i.target) not in known]


def compare_imports_from(imports, packages=("hybrid", "baselines")):
    return [(i.source, i.target, i.line) for i in imports
            if i.source.split(".")[0] in packages and i.target.split(".")[0] == "compare"]


@pytest.fixture(scope="module")
def graph():
    return G.build(ROOT)


# ============================================================================ the project
def test_every_module_is_in_a_layer(graph):
    assert [m for m in sorted(graph.modules) if G.layer_of(m, LAYERS) is None] == []


def test_a_no_import_goes_up_the_layers(graph):
    assert back_edges(graph.imports) == []


def test_b_no_import_cycle(graph):
    assert G.cycles(all_edges(graph, KNOWN_LOCAL)) == []


def test_c_at_most_six_levels_inside_compare(graph):
    sub = G.restrict(graph.edges(), "compare")
    levels = G.levels(sub)
    assert max(levels.values()) <= MAX_LEVELS, " -> ".join(G.longest_chain(sub))


def test_d_hybrid_and_baselines_never_import_compare(graph):
    assert compare_imports_from(graph.imports) == []


def test_e_no_function_local_project_import(graph):
    assert local_imports(graph.imports, KNOWN_LOCAL) == []


def test_the_known_local_import_is_still_there(graph):
    """Exactly the allowed function-local imports are there (none today)."""
    assert {(i.source, i.target) for i in graph.imports if i.local} == KNOWN_LOCAL


def test_docs_architecture_holds_the_current_diagram(graph):
    text = (ROOT / "docs" / "architecture.md").read_text()
    assert G.diagram(graph.edges(), "compare") in text, (
        "docs/architecture.md is out of date: paste `python tools/import_graph.py --diagram`")


# ============================================================================ the checks fail
def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checks_catch_a_cycle_a_back_edge_a_local_import_and_depth(tmp_path):
    _write(tmp_path, {
        "hybrid/__init__.py": "",
        "hybrid/core.py": "def f():\n    from compare.data import a\n",  # (d) and (e)
        "baselines/__init__.py": "",
        "compare/__init__.py": "",
        "compare/data/__init__.py": "",
        "compare/data/a.py": "from compare.core import b\n",  # (a): data imports core
        "compare/core/__init__.py": "",
        "compare/core/b.py": "from compare.data.a import x\n",  # (b): a <-> b
        "compare/run/__init__.py": "",
        "compare/run/c.py": "from typing import TYPE_CHECKING\n"
                            "if TYPE_CHECKING:\n    from compare.cli import d\n",  # (a), type-only
        "compare/cli/__init__.py": "",
        "compare/cli/d.py": "import compare.run.c\n",
    })
    g = G.build(tmp_path)
    assert ("compare.data.a", "compare.core.b", 1) in back_edges(g.imports)
    assert ("compare.run.c", "compare.cli.d", 3) in back_edges(g.imports)
    assert G.cycles(all_edges(g)) == [["compare.cli.d", "compare.run.c"],
                                      ["compare.core.b", "compare.data.a"]]
    assert local_imports(g.imports) == [("hybrid.core", "compare.data.a", 2)]
    assert compare_imports_from(g.imports) == [("hybrid.core", "compare.data.a", 2)]
    # the type-only import is no run-time edge: no cycle among module-level imports there
    assert G.cycles(G.restrict(g.edges(), "compare")) == [["compare.core.b", "compare.data.a"]]


def test_the_level_count_is_the_longest_chain(tmp_path):
    files = {"compare/__init__.py": ""}
    for i in range(8):  # m0 <- m1 <- ... <- m7: 7 imports in the chain
        files[f"compare/m{i}.py"] = f"from compare import m{i - 1}\n" if i else ""
    _write(tmp_path, files)
    sub = G.restrict(G.build(tmp_path, ["compare"]).edges(), "compare")
    assert max(G.levels(sub).values()) == 7 > MAX_LEVELS
    assert G.longest_chain(sub) == [f"compare.m{i}" for i in range(7, -1, -1)]


def test_relative_imports_resolve(tmp_path):
    _write(tmp_path, {"compare/__init__.py": "", "compare/data/__init__.py": "",
                      "compare/data/a.py": "", "compare/data/b.py": "from . import a\n",
                      "compare/core/__init__.py": "",
                      "compare/core/c.py": "from ..data.b import y\n"})
    g = G.build(tmp_path, ["compare"])
    assert g.edges()["compare.data.b"] == {"compare.data.a"}
    assert g.edges()["compare.core.c"] == {"compare.data.b"}
