"""The package's layers, checked on its source with ``ast`` (no import is executed).

Each subpackage of ``orasis_uncertainty`` has a rank (``LAYER_RANK``, low to high, as the
package docstring lists them). A module may import from a lower layer or from its own
subpackage only; modules of two different subpackages of the same rank do not import each
other. The module import graph (module-level and function-level imports alike) has no cycle.
No module reaches into another module's private names: no ``from m import _x``, no
``m._x`` on an imported module ``m``, no ``C._x`` on a class ``C`` imported from another
module. (A private attribute read on an *instance*, ``obj._x``, has no static type here and
is not checked.)

Known violations are pinned as strict xfails, each its own case: they turn the test red once
they are fixed, and the xfail must then be removed (the store / persistence and the demo /
demo runner ones were fixed and are plain tests now).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

PACKAGE = "orasis_uncertainty"
PACKAGE_DIR = Path(__file__).resolve().parent.parent / PACKAGE

#: Rank of each subpackage (and root module), low to high. Equal ranks are siblings: neither
#: may import the other.
LAYER_RANK = {
    "errors": 0,
    "blas": 0,  # the BLAS thread-pool bound, imports nothing of the package
    "allocator": 0,  # glibc's malloc thresholds, imports nothing of the package
    "geometry": 1,
    "uncertainty": 2,
    "models": 3,
    "mapping": 3,
    "estimation": 4,
    # the tools on top of the estimator: data sources below what judges them
    "simulation": 5,
    "datasets": 5,
    "evaluation": 6,
    "analysis": 6,
    "ros": 7,
    "apps": 8,
}

#: The known violations, each pinned by its own test below (strict xfail while it stands).
STORE_PERSISTENCE = frozenset({f"{PACKAGE}.mapping.store", f"{PACKAGE}.mapping.persistence"})
DEMO_RUNNER = frozenset({f"{PACKAGE}.apps.demo", f"{PACKAGE}.apps.demo_runner"})
KNOWN = (STORE_PERSISTENCE, DEMO_RUNNER)


@dataclass(frozen=True)
class Finding:
    """One violation: the module where it is, its line, what it is, and the modules involved."""

    module: str
    line: int
    text: str
    involves: frozenset[str]

    def __str__(self) -> str:
        return f"{self.module}:{self.line}: {self.text}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def _modules() -> dict[str, ast.Module]:
    return {
        _module_name(p): ast.parse(p.read_text(encoding="utf-8"), filename=str(p))
        for p in sorted(PACKAGE_DIR.rglob("*.py"))
    }


def _layer(module: str) -> str | None:
    """The subpackage (or root module) ``module`` belongs to; None for the package itself."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """The absolute module name of a ``from ... import`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    is_package = (PACKAGE_DIR.parent / module.replace(".", "/") / "__init__.py").exists()
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _imports(module: str, tree: ast.Module) -> Iterator[tuple[int, str, str | None]]:
    """``(line, imported module, imported name or None)`` for every import of a package
    module; ``from pkg import sub`` yields the submodule ``pkg.sub`` when it is one."""
    modules = _modules()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == PACKAGE:
                    yield node.lineno, alias.name, None
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            if target.split(".")[0] != PACKAGE:
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    yield node.lineno, sub, None
                else:
                    yield node.lineno, target, alias.name


def _layer_findings() -> list[Finding]:
    found = []
    for module, tree in _modules().items():
        src = _layer(module)
        for line, target, _ in _imports(module, tree):
            dst = _layer(target)
            if target == module or src == dst:
                continue
            if dst is None:
                found.append(
                    Finding(module, line, f"imports the package root {target}", frozenset())
                )
                continue
            if src is None:  # the package root re-exports: it may import any layer
                continue
            if src not in LAYER_RANK or dst not in LAYER_RANK:
                unknown = src if src not in LAYER_RANK else dst
                found.append(
                    Finding(module, line, f"subpackage {unknown!r} has no rank", frozenset())
                )
            elif LAYER_RANK[dst] >= LAYER_RANK[src]:
                found.append(
                    Finding(
                        module,
                        line,
                        f"imports {target} ({dst}, rank {LAYER_RANK[dst]}) from {src} "
                        f"(rank {LAYER_RANK[src]})",
                        frozenset({module, target}),
                    )
                )
    return found


def _import_graph() -> dict[str, set[str]]:
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, tree in modules.items():
        for _, target, _ in _imports(module, tree):
            if target in modules and target != module:
                graph[module].add(target)
    return graph


def _strongly_connected(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _cycle_findings() -> list[Finding]:
    return [
        Finding(min(c), 0, "import cycle among " + ", ".join(sorted(c)), c)
        for c in _strongly_connected(_import_graph())
    ]


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_findings() -> list[Finding]:
    modules = _modules()
    found = []
    for module, tree in modules.items():
        # names bound in this module to another package module or to a name imported from one
        foreign: dict[str, str] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in modules and alias.asname:
                        foreign[alias.asname] = alias.name
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(module, node)
                if target.split(".")[0] != PACKAGE:
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    origin = sub if sub in modules else target
                    if origin != module:
                        foreign[alias.asname or alias.name] = origin
                    if _is_private(alias.name) and sub not in modules and target != module:
                        found.append(
                            Finding(
                                module,
                                node.lineno,
                                f"imports the private {target}.{alias.name}",
                                frozenset({module, target}),
                            )
                        )
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
                continue
            base = node.value
            dotted = ast.unparse(base)
            origin = foreign.get(dotted.split(".")[0]) if isinstance(base, ast.Name) else None
            if origin is None and dotted in modules:  # a fully qualified module path
                origin = dotted
            if origin is not None and origin != module:
                found.append(
                    Finding(
                        module,
                        node.lineno,
                        f"reads the private {dotted}.{node.attr} (from {origin})",
                        frozenset({module, origin}),
                    )
                )
    return found


@cache
def _all_findings() -> tuple[Finding, ...]:
    return (*_layer_findings(), *_cycle_findings(), *_private_findings())


def _known(f: Finding, pair: frozenset[str]) -> bool:
    return bool(f.involves) and f.involves <= pair


def _report(findings: list[Finding]) -> str:
    return "\n".join(str(f) for f in findings)


def test_every_subpackage_has_a_rank():
    layers = {_layer(m) for m in _modules()} - {None}
    assert layers <= set(LAYER_RANK), sorted(layers - set(LAYER_RANK))


def test_layer_checker_sees_a_planted_upward_import(tmp_path):
    # The checker itself: a geometry module importing ros is found (the rank rule can fail).
    tree = ast.parse("from orasis_uncertainty.ros import conversions\n")
    mods = _modules()
    planted = f"{PACKAGE}.geometry._planted"
    mods[planted] = tree
    try:
        found = [f for f in _layer_findings() if f.module == planted]
    finally:
        del mods[planted]
    assert len(found) == 1 and "rank 7" in found[0].text


def test_cycle_finder_sees_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _strongly_connected(graph) == [frozenset({"a", "b", "c"})]


def test_imports_respect_the_layers_without_cycles_or_private_reads():
    rest = [f for f in _all_findings() if not any(_known(f, pair) for pair in KNOWN)]
    assert not rest, "\n" + _report(rest)


def test_store_and_persistence_are_layered():
    found = [f for f in _all_findings() if _known(f, STORE_PERSISTENCE)]
    assert not found, "\n" + _report(found)


def test_demo_and_demo_runner_are_layered():
    found = [f for f in _all_findings() if _known(f, DEMO_RUNNER)]
    assert not found, "\n" + _report(found)
