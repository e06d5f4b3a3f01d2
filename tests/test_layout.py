"""The package's shape: no import cycle, imports only downward through the layers, no module over 500 lines."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "recon"

LAYERS = [
    ("recon.errors", "recon.types", "recon.logs"),
    ("recon.geometry", "recon.config"),
    ("recon.io", "recon.model", "recon.rundir", "recon.describe"),
    (
        "recon.evaluate",
        "recon.synthetic",
        "recon.pairwise",
        "recon.train",
        "recon.odometry",
        "recon.check",
        "recon.tsdf",
        "recon.dynamic",
        "recon.framecache",
        "recon.descriptors",
    ),
    ("recon.stages",),
    ("recon.pipeline",),
    ("recon.batch", "recon.demo"),
    ("recon.cli",),
]
"""docs/architecture.md's layers, lowest first: a module may import its own layer and the layers below it."""


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """recon modules ``path`` imports (anywhere but under ``if TYPE_CHECKING:``), as module names."""
    tree = ast.parse(path.read_text())
    typing_only = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
        for stmt in block.body
        for node in ast.walk(stmt)
    }
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
    return {m for m in found if m in modules and m != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


def _layer(module: str) -> int:
    for rank, members in enumerate(LAYERS):
        if any(module == m or module.startswith(m + ".") for m in members):
            return rank
    return len(LAYERS)  # recon itself (the package's __init__) sits on top


def test_no_import_cycle() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt) :] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_imports_only_go_down_the_layers() -> None:
    upward = [f"{a} imports {b}" for a, deps in sorted(_graph().items()) for b in sorted(deps) if _layer(b) > _layer(a)]
    assert not upward, "\n".join(upward)


def test_every_module_is_listed_in_a_layer() -> None:
    assert [m for m in _modules() if m != "recon" and _layer(m) == len(LAYERS)] == []


def test_no_module_over_500_lines() -> None:
    long = {name: len(p.read_text().splitlines()) for name, p in _modules().items()}
    assert {name: n for name, n in long.items() if n > 500} == {}
