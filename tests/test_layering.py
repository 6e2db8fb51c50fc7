"""The layering of docs/architecture.md, checked on the source: every import statement,
at module level or inside a function, is parsed (never executed) and judged.

Layers (each may import only itself and what is listed):

- ``kinematics``: nothing of ours;
- ``qp``: kinematics (its compiled kernels' argument types);
- ``trajectories``: kinematics;
- ``drivers``: kinematics, trajectories;
- ``service.control`` (the core): kinematics, qp, trajectories, and of drivers only the
  interfaces the loop talks to (``drivers.interfaces``);
- ``service.config`` (schema, loading, the one builder): the core and every lower package;
- the shell (the rest of ``service``): anything.

And no import cycle between our modules, function-level imports included.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("kinematics", "qp", "trajectories", "drivers", "service")

ALLOWED: dict[str, tuple[str, ...]] = {
    "kinematics": ("kinematics",),
    "qp": ("qp", "kinematics"),
    "trajectories": ("trajectories", "kinematics"),
    "drivers": ("drivers", "kinematics", "trajectories"),
    "service.control": (
        "service.control",
        "kinematics",
        "qp",
        "trajectories",
        "drivers.interfaces",
    ),
    "service.config": (
        "service.config",
        "service.control",
        "kinematics",
        "qp",
        "trajectories",
        "drivers",
    ),
    "service": PACKAGES,
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _sources() -> Iterator[tuple[str, Path]]:
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield _module_name(path), path


def _ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def imports_of(module: str, path: Path) -> list[tuple[str, int]]:
    """Every module of ours that ``path`` imports, with the line (relative imports
    resolved; ``from pkg import name`` counts as importing ``pkg.name`` when that is a
    module, else ``pkg``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    out: list[tuple[str, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if _ours(a.name)]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not _ours(target):
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.append((sub if _is_module(sub) else target, node.lineno))
    return out


def _is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _layer(module: str) -> str:
    for layer in ("service.control", "service.config"):
        if module == layer or module.startswith(layer + "."):
            return layer
    return module.split(".")[0]


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_every_import_respects_the_layers() -> None:
    bad = []
    for module, path in _sources():
        allowed = ALLOWED[_layer(module)]
        for target, line in imports_of(module, path):
            if not _within(target, allowed):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {module} imports {target}")
    assert not bad, "layering broken:\n" + "\n".join(bad)


def test_no_import_cycles_function_level_imports_included() -> None:
    graph: dict[str, set[str]] = {}
    for module, path in _sources():
        deps = {t for t, _ in imports_of(module, path) if t != module}
        # A package's __init__ importing its own submodules is not a cycle of design.
        graph[module] = {d for d in deps if not module.startswith(d + ".")}
    cycles: list[list[str]] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycles.append([*stack[stack.index(d) :], d])
            elif d in graph and state.get(d, 0) == 0:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if state.get(m, 0) == 0:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from service.config import build\n", "service.config.build"),
        ("def f():\n    from service.runner import x\n", "service.runner"),
        ("from . import loop\n", "service.control.loop"),
        ("import numpy\n", None),
    ],
)
def test_the_parser_sees_every_kind_of_import(
    tmp_path: Path, source: str, expected: str | None
) -> None:
    """The checker itself: module-level, function-level and relative imports are found."""
    path = tmp_path / "mod.py"
    path.write_text(source)
    found = [t for t, _ in imports_of("service.control.mod", path)]
    assert found == ([] if expected is None else [expected])
