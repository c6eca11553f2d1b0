"""Print the project's module tree with each module's imports of the project's own modules, and check it.

    python tools/import_graph.py [--check]

Every ``import`` statement counts, those inside functions too (a lazy import is still a dependency).
``--check`` exits 1 if the graph has a cycle, a library module imports from a layer above its own, or a
command package imports another command package. The library's layers, lowest first, are the order data flows
in: errors/cli -> grid (+ provenance) -> dynamics -> env (+ plots) -> rl -> runs (+ federation). The command
packages (train, evaluate, validate, benchmarks) sit above the library and import only ``jaxmg`` and their own
modules, except that a benchmark may time a validation engine (``benchmarks`` may import ``validate``).
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("train", "evaluate", "validate", "benchmarks")
PACKAGES = ("jaxmg", *COMMANDS)
# The command packages a command package may import besides its own.
COMMAND_IMPORTS = {"benchmarks": {"validate"}}
LAYERS = (
    ("jaxmg.errors", "jaxmg.cli", "jaxmg"),
    ("jaxmg.grid", "jaxmg.provenance"),
    ("jaxmg.dynamics",),
    ("jaxmg.env", "jaxmg.plots"),
    ("jaxmg.rl",),
    ("jaxmg.runs", "jaxmg.federation"),
)


def module_files() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name (a package by its ``__init__``)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project's modules that ``name`` imports (``from a import b`` names ``a.b`` if that is a module)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: len(name.split(".")) - node.level + int(is_package)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            targets = [f"{origin}.{alias.name}" for alias in node.names] + [origin]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    # ``from jaxmg.grid import powerflow`` names both the package and the module: keep the module only.
    return {m for m in found if not any(other.startswith(m + ".") for other in found)}


def layer_of(module: str) -> int:
    best, rank = -1, 0
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), index
    return rank


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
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
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def command_of(module: str) -> str | None:
    """The command package ``module`` belongs to (None for the library)."""
    top = module.partition(".")[0]
    return top if top in COMMANDS else None


def upward_edges(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports that break the layering: a library module importing a higher layer or any command package, and a
    command package importing another one."""

    def breaks(a: str, b: str) -> bool:
        if command_of(b) is not None:
            return command_of(a) != command_of(b) and command_of(b) not in COMMAND_IMPORTS.get(command_of(a) or "", ())
        return command_of(a) is None and layer_of(b) > layer_of(a)

    return [(a, b) for a in sorted(edges) for b in sorted(edges[a]) if breaks(a, b)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="exit 1 on a cycle or an import from a higher layer")
    args = parser.parse_args(argv)
    edges = graph()
    for name in sorted(edges):
        depth = name.count(".")
        targets = ", ".join(sorted(edges[name])) or "-"
        print(f"{'  ' * depth}{name.rpartition('.')[2]}  -> {targets}")
    found, upward = cycles(edges), upward_edges(edges)
    print(f"\n{len(edges)} modules, {sum(map(len, edges.values()))} import edges")
    print(f"cycles: {found or 'none'}")
    print(f"imports from a higher layer: {upward or 'none'}")
    return 1 if args.check and (found or upward) else 0


if __name__ == "__main__":
    sys.exit(main())
