"""The import graph of the project's packages, read from the source with ``ast``.

    python tools/import_graph.py            # levels, cycles and local imports of compare/
    python tools/import_graph.py --diagram  # the text diagram in docs/architecture.md

Nothing is imported: every ``.py`` file under the package folders is parsed, and
every ``import``/``from ... import`` naming a project module is an edge. An edge is
*module-level* when the statement is not inside a function (imports under ``if
TYPE_CHECKING:`` are type-only and never run, so they are left out of the graph
of run-time imports but are still checked for direction); it is *local* when it
is inside a function body.

``tests/test_architecture.py`` uses the same functions to enforce the layering.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hybrid", "baselines", "compare")


@dataclass(frozen=True)
class Import:
    """One import statement's target inside the project."""

    source: str  # importing module, dotted
    target: str  # imported module, dotted (the longest project module the name resolves to)
    line: int
    local: bool  # inside a function body
    type_only: bool  # under ``if TYPE_CHECKING:``


@dataclass
class Graph:
    modules: set[str] = field(default_factory=set)
    imports: list[Import] = field(default_factory=list)

    def edges(self, *, local: bool = False, type_only: bool = False) -> dict[str, set[str]]:
        """source -> targets; module-level run-time imports, plus local/type-only if asked."""
        out: dict[str, set[str]] = {m: set() for m in self.modules}
        for imp in self.imports:
            if imp.local and not local:
                continue
            if imp.type_only and not type_only:
                continue
            if imp.target != imp.source:
                out[imp.source].add(imp.target)
        return out


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(name: str, modules: set[str]) -> str | None:
    """The longest project module that ``name`` is or lies in, or None if not the project's."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports_of(
    tree: ast.AST, module: str, is_package: bool, modules: set[str]
) -> Iterable[Import]:
    def visit(node: ast.AST, local: bool, type_only: bool) -> Iterable[Import]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                for alias in child.names:
                    target = _resolve(alias.name, modules)
                    if target is not None:
                        yield Import(module, target, child.lineno, local, type_only)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = module.split(".") if is_package else module.split(".")[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    prefix = ".".join(base + ([child.module] if child.module else []))
                else:
                    prefix = child.module or ""
                for alias in child.names:
                    # ``from pkg import mod`` imports the module pkg.mod if there is one
                    target = _resolve(f"{prefix}.{alias.name}", modules) or _resolve(
                        prefix, modules
                    )
                    if target is not None:
                        yield Import(module, target, child.lineno, local, type_only)
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                yield from visit(child, True, type_only)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), local, True)
                for stmt in child.orelse:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), local, type_only)
            else:
                yield from visit(child, local, type_only)

    yield from visit(tree, False, False)


def build(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> Graph:
    files: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            files[module_name(path, root)] = path
    graph = Graph(modules=set(files))
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        graph.imports.extend(
            _imports_of(tree, module, path.name == "__init__.py", graph.modules)
        )
    return graph


def restrict(edges: Mapping[str, set[str]], prefix: str) -> dict[str, set[str]]:
    """The subgraph of modules in package ``prefix`` (the package itself included)."""

    def inside(m: str) -> bool:
        return m == prefix or m.startswith(prefix + ".")

    return {m: {t for t in ts if inside(t)} for m, ts in edges.items() if inside(m)}


def cycles(edges: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (or a self-loop), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0

    def strong(v: str) -> None:  # Tarjan, iterative enough for graphs of this size
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges.get(v, ()):
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(edges):
        if v not in index:
            strong(v)
    return sorted(out)


def levels(edges: Mapping[str, Iterable[str]]) -> dict[str, int]:
    """Level of each module: the number of imports in the longest chain below it
    (0 = imports nothing inside the graph).

    Cycles are collapsed (every module of a cycle gets the cycle's level).
    """
    comp_of: dict[str, str] = {}
    for comp in cycles(edges):
        for m in comp:
            comp_of[m] = comp[0]
    cedges: dict[str, set[str]] = {}
    for m, ts in edges.items():
        cm = comp_of.get(m, m)
        cedges.setdefault(cm, set())
        for t in ts:
            ct = comp_of.get(t, t)
            if ct != cm:
                cedges[cm].add(ct)
    memo: dict[str, int] = {}

    def level(v: str) -> int:
        if v not in memo:
            memo[v] = 1 + max((level(t) for t in cedges.get(v, ())), default=-1)
        return memo[v]

    return {m: level(comp_of.get(m, m)) for m in edges}


def longest_chain(edges: Mapping[str, Iterable[str]]) -> list[str]:
    """One longest chain of imports (assumes no cycles)."""
    lv = levels(edges)
    if not lv:
        return []
    v = max(sorted(lv), key=lambda m: lv[m])
    chain = [v]
    while lv[v] > 0:
        v = next(t for t in sorted(edges[v]) if lv[t] == lv[v] - 1)
        chain.append(v)
    return chain


def layer_of(module: str, layers: Mapping[str, int]) -> str | None:
    """The longest key of ``layers`` that ``module`` is or lies in."""
    best = None
    for name in layers:
        if (module == name or module.startswith(name + ".")) and (
            best is None or len(name) > len(best)
        ):
            best = name
    return best


def diagram(edges: Mapping[str, set[str]], prefix: str = "compare") -> str:
    """Modules of ``prefix`` by level (highest first), each with the modules it imports."""
    sub = restrict(edges, prefix)
    lv = levels(sub)
    strip = len(prefix) + 1
    lines = []
    for level in range(max(lv.values(), default=0), -1, -1):
        lines.append(f"level {level}")
        for m in sorted(x for x in lv if lv[x] == level):
            name = m[strip:] or prefix
            deps = ", ".join(t[strip:] for t in sorted(sub[m]))
            lines.append(f"  {name:<28} -> {deps}" if deps else f"  {name}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--diagram", action="store_true", help="print the module diagram")
    parser.add_argument("--package", default="compare")
    args = parser.parse_args(argv)
    graph = build()
    edges = graph.edges()
    if args.diagram:
        print(diagram(edges, args.package))
        return 0
    sub = restrict(edges, args.package)
    lv = levels(sub)
    cyc = cycles(sub)
    cyc_all = cycles(restrict(graph.edges(local=True), args.package))
    local = [
        i
        for i in graph.imports
        if i.local and (i.source == args.package or i.source.startswith(args.package + "."))
    ]
    print(f"modules: {len(sub)}")
    print(f"levels (imports in the longest chain of module-level imports): "
          f"{max(lv.values(), default=0)}")
    print(f"  longest chain: {' -> '.join(longest_chain(sub)) if not cyc else '(has cycles)'}")
    print(f"cycles (module-level imports): {len(cyc)}")
    for c in cyc:
        print(f"  {len(c)} modules: {', '.join(c)}")
    print(f"cycles (with function-local imports): {len(cyc_all)}")
    for c in cyc_all:
        print(f"  {len(c)} modules: {', '.join(c)}")
    print(f"function-local imports of project modules: {len(local)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
