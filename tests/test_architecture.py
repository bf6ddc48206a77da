"""The package's layering, read from the source: the import graph of kornia_lk, examples and benchmarks.

Data flows one way: images -> pyramids -> lk -> result -> tools (evaluation, mosaic, training, cli). These tests
parse every module with :mod:`ast` (nothing is imported) and check:

- no import cycle among kornia_lk's modules;
- nothing outside ``kornia_lk/cli`` imports ``kornia_lk.cli``;
- ``kornia_lk.evaluation``, ``kornia_lk.mosaic``, ``kornia_lk.training`` and ``kornia_lk.tracking`` take from the
  solver only ``kornia_lk.solver.options`` (the options and status codes), never its internals (template state,
  level solver, cost, loop, step, ...);
- examples and benchmarks import neither ``kornia_lk.cli`` nor the solver's internals;
- no kornia_lk module is longer than :data:`MAX_LINES` lines unless its docstring says why.

Every import counts: absolute and relative, at module level or inside functions and classes, and
``importlib.import_module("...")`` / ``__import__("...")`` with a literal name.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from itertools import pairwise
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "kornia_lk"

#: Longest module allowed without a reason in its docstring.
MAX_LINES = 400
#: How a module docstring gives that reason: a sentence saying it is longer than 400 lines and why, e.g.
#: "Longer than 400 lines because ...".
LONG_MODULE_REASON = re.compile(r"\b(longer|more) than 400 lines\b", re.IGNORECASE)

#: What kornia_lk.evaluation and kornia_lk.mosaic (and examples, benchmarks) may take from the solver.
SOLVER_PUBLIC_MODULE = "kornia_lk.solver.options"


@dataclass(frozen=True)
class Import:
    """One import statement's target, as written and as resolved."""

    source: str  #: importing module, dotted (``kornia_lk.mosaic.tracker``) or a path for scripts
    path: Path
    line: int
    target: str  #: the module the statement imports, resolved to a dotted absolute name
    names: tuple[str, ...]  #: names taken by ``from target import ...`` (empty for ``import target``)
    text: str  #: the statement as written
    runtime: bool  #: False inside ``if TYPE_CHECKING:`` (never executed)

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line} `{self.text}`"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


@cache
def package_modules() -> dict[str, Path]:
    """``{dotted name: path}`` of every module of kornia_lk (packages by their ``__init__``)."""
    return {_module_name(path): path for path in sorted((ROOT / PACKAGE).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module of ``from {'.' * level}{name} import ...`` written in ``module``."""
    parts = module.split(".")
    if not is_package:
        parts = parts[:-1]
    if level > 1:
        parts = parts[: len(parts) - (level - 1)]
    return ".".join([*parts, name] if name else parts)


def _walk(node: ast.AST, runtime: bool = True) -> Iterator[tuple[ast.AST, bool]]:
    """Every node below ``node`` with whether it runs (False in ``if TYPE_CHECKING:`` bodies)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for item in child.body:
                yield item, False
                yield from _walk(item, False)
            for item in child.orelse:
                yield item, runtime
                yield from _walk(item, runtime)
            continue
        yield child, runtime
        yield from _walk(child, runtime)


def _imports_of(path: Path, module: str | None) -> list[Import]:
    source = path.read_text()
    tree = ast.parse(source, filename=str(path))
    name = module if module is not None else str(path.relative_to(ROOT))
    is_package = path.name == "__init__.py"
    found = []
    lines = source.splitlines()

    def text(node: ast.AST) -> str:
        segment = "\n".join(lines[node.lineno - 1 : node.end_lineno])
        return " ".join(segment.split())

    for node, runtime in _walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append(Import(name, path, node.lineno, alias.name, (), text(node), runtime))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if module is None:  # a relative import in a script: not resolvable, not ours
                    continue
                target = _resolve_relative(module, is_package, node.level, node.module)
            else:
                target = node.module or ""
            names = tuple(alias.name for alias in node.names)
            found.append(Import(name, path, node.lineno, target, names, text(node), runtime))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            function = node.func
            called = function.attr if isinstance(function, ast.Attribute) else getattr(function, "id", "")
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.append(Import(name, path, node.lineno, node.args[0].value, (), text(node), runtime))
    return found


@cache
def package_imports() -> tuple[Import, ...]:
    return tuple(item for module, path in package_modules().items() for item in _imports_of(path, module))


def script_imports(folder: str) -> list[Import]:
    return [item for path in sorted((ROOT / folder).rglob("*.py")) for item in _imports_of(path, None)]


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _targets(item: Import) -> list[str]:
    """The kornia_lk modules an import loads explicitly: ``from pkg import submodule`` loads the submodule, any
    other name comes from ``pkg`` itself."""
    modules = package_modules()
    if not item.names:
        return [item.target] if item.target in modules else []
    targets = []
    for name in item.names:
        child = f"{item.target}.{name}"
        if child in modules:
            targets.append(child)
        elif item.target in modules and item.target not in targets:
            targets.append(item.target)
    return targets


# -- cycles ---------------------------------------------------------------------------------------------------------
def import_graph() -> dict[str, dict[str, Import]]:
    """``{module: {imported module: the first import statement making that edge}}`` over kornia_lk.

    Edges are the modules an import statement names. Python also runs the ``__init__`` of every parent package of
    an imported module first (``import kornia_lk.pyramids.vgg`` runs ``kornia_lk/__init__`` and
    ``kornia_lk/pyramids/__init__``), and those ``__init__`` files re-export the public API, so they import almost
    everything: counting those implicit edges would put every module on a cycle through ``kornia_lk/__init__``
    and the test could never pass. They are left out; an explicit import of a package (``from kornia_lk.pyramids
    import PyramidLevel`` inside ``kornia_lk/pyramids/base.py``) is an edge to its ``__init__`` and counts, since
    such an import only works in some import orders. Imports under ``if TYPE_CHECKING:`` never run and are left
    out too.
    """
    graph: dict[str, dict[str, Import]] = {module: {} for module in package_modules()}
    for item in package_imports():
        if not item.runtime:
            continue
        for target in _targets(item):
            graph[item.source].setdefault(target, item)
    return graph


def _cycles(graph: dict[str, dict[str, Import]]) -> list[list[str]]:
    """One cycle through each strongly connected component of more than one module (or a self-import)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def connect(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                connect(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph[node]:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)

    cycles = []
    for component in components:
        members = set(component)
        start = component[0]
        # Breadth-first from start back to start within the component: a shortest cycle.
        parents: dict[str, str] = {}
        frontier = [start]
        found = None
        while frontier and found is None:
            following = []
            for node in frontier:
                for successor in sorted(graph[node]):
                    if successor not in members:
                        continue
                    if successor == start:
                        found = node
                        break
                    if successor not in parents:
                        parents[successor] = node
                        following.append(successor)
                if found is not None:
                    break
            frontier = following
        path = [found]
        while path[-1] != start:
            path.append(parents[path[-1]])
        cycles.append([*reversed(path), start])
    return cycles


def test_no_import_cycles() -> None:
    graph = import_graph()
    problems = []
    for cycle in _cycles(graph):
        steps = "\n".join(f"    {a} -> {b}: {graph[a][b].where()}" for a, b in pairwise(cycle))
        problems.append(f"  {' -> '.join(cycle)}\n{steps}")
    assert not problems, "import cycles among kornia_lk modules:\n" + "\n".join(problems)


# -- layering -------------------------------------------------------------------------------------------------------
def _imports_cli(item: Import) -> bool:
    if _within(item.target, "kornia_lk.cli"):
        return True
    return item.target == PACKAGE and "cli" in item.names


#: Modules outside kornia_lk/cli that may import it: ``python -m kornia_lk`` runs ``kornia_lk/__main__.py``, a
#: program entry point like the ``kornia-lk`` console script, which nothing imports.
CLI_ENTRY_POINTS = ("kornia_lk.__main__",)


def test_nothing_outside_cli_imports_cli() -> None:
    offenders = [
        f"  {item.source}: {item.where()}"
        for item in package_imports()
        if not _within(item.source, "kornia_lk.cli") and item.source not in CLI_ENTRY_POINTS and _imports_cli(item)
    ]
    assert not offenders, "modules outside kornia_lk/cli import kornia_lk.cli:\n" + "\n".join(offenders)


@cache
def _solver_public_names() -> frozenset[str]:
    """The names of ``kornia_lk.solver.options``'s ``__all__`` (SolverOptions, Status, ...)."""
    path = package_modules().get(SOLVER_PUBLIC_MODULE)
    names = {"SolverOptions", "Status"}
    if path is not None:
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
                names |= {element.value for element in getattr(node.value, "elts", [])}
    return frozenset(names)


def _solver_internals(item: Import) -> list[str]:
    """What ``item`` takes from the solver beyond ``kornia_lk.solver.options``; empty when nothing."""
    if item.target == PACKAGE and "solver" in item.names:
        return ["kornia_lk.solver (the package object, all of its internals)"]
    if not _within(item.target, "kornia_lk.solver"):
        return []
    if item.target == "kornia_lk.solver":
        if not item.names:  # `import kornia_lk.solver`: the package, whose public names are the options
            return []
        public = _solver_public_names() | {"options"}
        return [f"kornia_lk.solver.{name}" for name in item.names if name not in public]
    if _within(item.target, SOLVER_PUBLIC_MODULE):
        return []
    return [item.target]


@pytest.mark.parametrize(
    "package", ["kornia_lk.evaluation", "kornia_lk.mosaic", "kornia_lk.training", "kornia_lk.tracking"]
)
def test_tools_use_only_the_solver_options(package: str) -> None:
    offenders = []
    for item in package_imports():
        if _within(item.source, package):
            offenders += [f"  {item.source} imports {name}: {item.where()}" for name in _solver_internals(item)]
    assert not offenders, (
        f"{package} may take from the solver only {SOLVER_PUBLIC_MODULE} "
        f"({', '.join(sorted(_solver_public_names()))}); it uses internals:\n" + "\n".join(offenders)
    )


@pytest.mark.parametrize("folder", ["examples", "benchmarks"])
def test_scripts_use_the_public_api(folder: str) -> None:
    offenders = []
    for item in script_imports(folder):
        if _imports_cli(item):
            offenders.append(f"  {item.source} imports kornia_lk.cli: {item.where()}")
        offenders += [f"  {item.source} imports {name}: {item.where()}" for name in _solver_internals(item)]
    assert not offenders, f"{folder}/ must not import kornia_lk.cli nor solver internals:\n" + "\n".join(offenders)


# -- size -----------------------------------------------------------------------------------------------------------
def test_modules_are_short_or_say_why() -> None:
    offenders = []
    for module, path in package_modules().items():
        source = path.read_text()
        lines = len(source.splitlines())
        if lines <= MAX_LINES:
            continue
        docstring = ast.get_docstring(ast.parse(source)) or ""
        if not LONG_MODULE_REASON.search(docstring):
            offenders.append(f"  {module} ({path.relative_to(ROOT)}): {lines} lines")
    assert not offenders, (
        f"modules over {MAX_LINES} lines whose docstring does not say why (split them, or add a sentence such as "
        f"'Longer than {MAX_LINES} lines because ...'):\n" + "\n".join(offenders)
    )


# -- the checker itself ---------------------------------------------------------------------------------------------
def test_the_parser_sees_every_kind_of_import(tmp_path: Path) -> None:
    """Relative, in-function, TYPE_CHECKING and importlib imports are all found and resolved."""
    source = (
        '"""Probe."""\n'
        "from typing import TYPE_CHECKING\n"
        "from . import tracker\n"
        "from ..solver import LevelSolver\n"
        "from .. import cli\n"
        "if TYPE_CHECKING:\n"
        "    from kornia_lk.solver.cost import TemplateState\n"
        "def f():\n"
        "    import kornia_lk.cli.common as common\n"
        "    import importlib\n"
        "    return importlib.import_module('kornia_lk.solver.loop')\n"
    )
    probe = tmp_path / "probe.py"
    probe.write_text(source)
    items = _imports_of(probe, "kornia_lk.mosaic.probe")
    by_target = {(item.target, item.names): item for item in items}
    assert ("kornia_lk.mosaic", ("tracker",)) in by_target
    assert ("kornia_lk.solver", ("LevelSolver",)) in by_target
    assert ("kornia_lk", ("cli",)) in by_target
    assert not by_target[("kornia_lk.solver.cost", ("TemplateState",))].runtime
    assert by_target[("kornia_lk.cli.common", ())].line == 9
    assert ("kornia_lk.solver.loop", ()) in by_target
    assert [_imports_cli(item) for item in items].count(True) == 2
    internals = sorted(name for item in items for name in _solver_internals(item))
    assert internals == ["kornia_lk.solver.LevelSolver", "kornia_lk.solver.cost", "kornia_lk.solver.loop"]
    package_items = _imports_of(ROOT / PACKAGE / "pyramids" / "__init__.py", "kornia_lk.pyramids")
    assert any(item.target == "kornia_lk.pyramids.base" for item in package_items)


def test_the_graph_has_the_package_edges() -> None:
    graph = import_graph()
    assert {"kornia_lk.pyramids.base", "kornia_lk.weights"} <= set(graph["kornia_lk.pyramids.vgg"])
    assert "kornia_lk.geometry" in graph["kornia_lk.pyramids.base"]


def test_cycle_finder() -> None:
    def edge(a: str, b: str) -> Import:
        return Import(a, ROOT / "x.py", 1, b, (), f"import {b}", True)

    graph = {
        "a": {"b": edge("a", "b")},
        "b": {"c": edge("b", "c")},
        "c": {"a": edge("c", "a")},
        "d": {"d": edge("d", "d"), "a": edge("d", "a")},
        "e": {},
    }
    assert sorted(_cycles(graph)) == [["a", "b", "c", "a"], ["d", "d"]]
