"""The library's layers: each package imports only the ones below it, with no circle and no hidden import.

From the bottom: the compiled kernels and their loader (with the errors); the scene model and the linear
solves, side by side; the methods; stepping (plan and execute); the package's public API on top. See
docs/development.md for the diagram.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "integrator"

#: Layer of each part of the package (a module or a subpackage), bottom up.
LAYERS = {"errors": 0, "compiled": 0, "kernels": 0, "model": 1, "linalg": 1, "methods": 2, "stepping": 3,
          "__init__": 4}


def modules():
    return sorted(path for path in PACKAGE.rglob("*.py") if "__pycache__" not in path.parts)


def dotted(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def part_of(name: str) -> str:
    """The top-level part of ``integrator.<part>...`` (``__init__`` for the package itself)."""
    rest = name.split(".")[1:]
    return rest[0] if rest else "__init__"


def imported(path: Path, *, top_level_only: bool):
    """The package modules ``path`` imports, as dotted names, with the line of each import."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = dotted(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            if target.split(".")[0] == "integrator":
                names = [f"{target}.{alias.name}" for alias in node.names] if not node.module else [target]
                for name in names:
                    yield name, node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "integrator":
                    yield alias.name, node.lineno


def function_level_imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(node) for node in tree.body}
    return [(node.lineno, ast.unparse(node)) for node in ast.walk(tree)
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top
            and (getattr(node, "level", 0) or any(alias.name.split(".")[0] == "integrator" for alias in node.names)
                 or (getattr(node, "module", "") or "").split(".")[0] == "integrator")]


@pytest.mark.parametrize("path", modules(), ids=lambda path: str(path.relative_to(PACKAGE)))
def test_a_module_imports_only_layers_below_it_or_its_own_package(path):
    mine = part_of(dotted(path)) if path.name != "__init__.py" or path.parent != PACKAGE else "__init__"
    for name, line in imported(path, top_level_only=False):
        theirs = part_of(name)
        assert theirs == mine or LAYERS[theirs] < LAYERS[mine], (
            f"{path.relative_to(PACKAGE)}:{line} ({mine}, layer {LAYERS[mine]}) imports {name} "
            f"({theirs}, layer {LAYERS[theirs]})")


@pytest.mark.parametrize("path", modules(), ids=lambda path: str(path.relative_to(PACKAGE)))
def test_no_import_of_the_package_hides_inside_a_function(path):
    assert function_level_imports(path) == []


def test_the_module_imports_form_no_circle():
    graph = {}
    for path in modules():
        graph[dotted(path)] = set()
        for name, _ in imported(path, top_level_only=True):
            # "from .x import y" may name a module x.y or a name y of x: keep what is a module
            graph[dotted(path)].add(name)
    known = set(graph)
    graph = {module: {target if target in known else target.rsplit(".", 1)[0] for target in targets} & known
             for module, targets in graph.items()}
    visiting, done = set(), set()

    def visit(module, trail):
        if module in done:
            return
        assert module not in visiting, " -> ".join(trail + [module])
        visiting.add(module)
        for target in sorted(graph[module]):
            if target != module:
                visit(target, trail + [module])
        visiting.discard(module)
        done.add(module)

    for module in sorted(graph):
        visit(module, [])


def test_every_part_of_the_package_has_a_layer():
    parts = {path.relative_to(PACKAGE).parts[0].removesuffix(".py") for path in modules()}
    assert parts == set(LAYERS)
