"""The package's shape: rooms by role, imports only downward, argparse only in the CLI; and
no path of this machine anywhere in the repository.

Every import counts, at module level and inside functions, relative or absolute.
"""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "rt_estimator"
RANKS = {
    "": 0,  # rt_estimator/__init__.py: the version
    "bus": 1,
    "core": 2,
    "ops": 2,
    "estimation": 3,
    "plant": 3,
    "recording": 3,
    "offline": 4,
    "rig": 4,
    "viz": 4,
    "services": 5,
    "cli": 6,
    "__main__": 7,
}
"""A room may import only rooms of a lower rank (and itself): no corridor through a wall."""


def _module_name(path: Path) -> str:
    parts = ["rt_estimator", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(importer: str, node: ast.ImportFrom | ast.Import) -> list[tuple[str, list[str]]]:
    """(module, names imported from it) for every module of ours an import statement reads."""
    if isinstance(node, ast.Import):
        return [(a.name, []) for a in node.names if a.name.split(".")[0] == "rt_estimator"]
    if node.level:
        is_package = MODULES[importer].name == "__init__.py"
        base = importer.split(".")
        base = base[: len(base) - node.level + (1 if is_package else 0)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target.split(".")[0] != "rt_estimator":
        return []
    out = []
    for alias in node.names:  # `from . import x` may name a module
        sub = f"{target}.{alias.name}"
        out.append((sub, []) if sub in MODULES else (target, [alias.name]))
    return out


def _imports() -> dict[str, list[tuple[str, list[str], int]]]:
    graph: dict[str, list[tuple[str, list[str], int]]] = {}
    for name, path in MODULES.items():
        edges = graph.setdefault(name, [])
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import | ast.ImportFrom):
                for target, names in _resolve(name, node):
                    if target != name:
                        edges.append((target, names, node.lineno))
    return graph


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_module_is_in_a_room_with_a_rank():
    for name in MODULES:
        assert _room(name) in RANKS, f"{name} is in no room: add it to RANKS or move it"


def test_no_import_cycle_anywhere():
    graph = {m: sorted({t for t, _, _ in edges if t in MODULES}) for m, edges in _imports().items()}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                cycles.append(sorted(scc))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_imports_only_go_down():
    wrong = []
    for module, edges in _imports().items():
        here = _room(module)
        for target, _, line in edges:
            there = _room(target)
            if there != here and not RANKS[there] < RANKS[here]:
                wrong.append(f"{MODULES[module].relative_to(PACKAGE)}:{line} imports {target}")
    assert not wrong, "imports that go up or sideways:\n" + "\n".join(wrong)


def test_no_private_name_is_imported_from_another_module():
    wrong = [
        f"{MODULES[module].relative_to(PACKAGE)}:{line} takes {n} from {target}"
        for module, edges in _imports().items()
        for target, names, line in edges
        for n in names
        if n.startswith("_") and n != "__version__"
    ]
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_argparse_only_in_the_cli(name):
    if _room(name) in ("cli", "__main__"):
        return
    tree = ast.parse(MODULES[name].read_text())
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        assert "argparse" not in names, f"{name} imports argparse: parse flags in cli/ only"
        if isinstance(node, ast.Attribute) and node.attr == "Namespace":
            pytest.fail(f"{name} uses an argparse Namespace: take typed parameters")


# Home and work directories of the machines this was written on, and this checkout's own.
_MACHINE_PATHS = re.compile(r"(?<![\w.])/(?:work|home|root|Users|tmp/pytest-of-\w+)/")


def test_no_path_of_this_machine_in_the_repository():
    """Code, docs and committed results name paths relative to the repository."""
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    found = []
    for name in files:
        path = ROOT / name
        if "node_modules" in name or path.suffix in {".npz", ".mcap", ".png", ".npy"}:
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if str(ROOT) in line or _MACHINE_PATHS.search(line):
                found.append(f"{name}:{n}: {line.strip()[:120]}")
    assert not found, "\n".join(found)
