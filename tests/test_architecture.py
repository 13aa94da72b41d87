"""The package's layers (docs/architecture.md), checked on the source: no import cycle, not even one hidden by a
function-local import, and every room imports only the rooms below it."""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

PACKAGE = "dualdiff3d_ns"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

# Rooms, bottom to top; a module belongs to the first room whose prefix matches its dotted name.
ROOMS: List[Tuple[str, Tuple[str, ...]]] = [
    ("base", ("errors", "checkpoints", "paper", "seeding", "torch_utils", "config_fields", "geometry", "perceptual", "gaussian_optimizers",
              "presets", "paths")),
    ("rasterize", ("rasterize",)),
    ("data", ("data",)),
    ("refiner", ("refiner",)),
    ("model", ("model", "viewer_camera")),
    ("rro", ("rro",)),
    ("methods", ("method_configs", "train", "trainer", "run_folder", "__init__")),
    ("jobs", ("jobs",)),
]
# What each room may import (besides itself). The refiner knows nothing of 3DGS, nerfstudio training or the loop;
# the loop uses the refiner only through its protocol + one factory module; jobs sit above everything.
ALLOWED: Dict[str, Set[str]] = {
    "base": set(),
    "rasterize": {"base"},
    "data": {"base", "rasterize"},
    "refiner": {"base"},
    "model": {"base", "rasterize", "data"},  # data: the training views its initialisation triangulates
    "rro": {"base", "refiner"},
    "methods": {"base", "rasterize", "data", "model", "rro"},
    "jobs": {"base", "rasterize", "data", "refiner", "model", "rro", "methods", "jobs"},
}
# The one module of rro/ that builds a refiner (everything else in rro/ sees only the Refiner protocol).
RRO_REFINER_FACTORY = f"{PACKAGE}.rro.refiner_factory"  # rro/refiner_protocol.py holds the protocol
# rro/config.py derives the loop's refiner options (rro.refiner) from DualDiffConfig: it reads the config, builds nothing.
RRO_CONFIG, REFINER_CONFIG = f"{PACKAGE}.rro.config", f"{PACKAGE}.refiner.config"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> Dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(name: str, path: Path, known: Set[str]) -> List[Tuple[str, int, bool]]:
    """(imported package module, line, at file level) for every import of `path`, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    base = name.split(".") if is_package else name.split(".")[:-1]
    top_level = {id(node) for node in tree.body}
    found = []

    def resolve(target: str) -> str:
        # `from x import y`: y may be a submodule of x.
        while target and target not in known:
            target = target.rpartition(".")[0]
        return target

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                prefix = ".".join(base[: len(base) - node.level + 1])
                module = f"{prefix}.{node.module}" if node.module else prefix
            else:
                module = node.module or ""
            targets = [f"{module}.{alias.name}" for alias in node.names] if module else []
        else:
            continue
        for target in targets:
            if target == PACKAGE or target.startswith(PACKAGE + "."):
                resolved = resolve(target)
                if resolved and resolved != name:
                    found.append((resolved, node.lineno, id(node) in top_level))
    return found


def _room(module: str) -> str:
    rest = module[len(PACKAGE) + 1:] if module != PACKAGE else "__init__"
    for room, prefixes in ROOMS:
        if any(rest == p or rest.startswith(p + ".") for p in prefixes):
            return room
    raise AssertionError(f"{module}: in no room of tests/test_architecture.py (add it to ROOMS)")


@pytest.fixture(scope="module")
def graph() -> Dict[str, List[Tuple[str, int, bool]]]:
    modules = _modules()
    return {name: _imports(name, path, set(modules)) for name, path in modules.items()}


def _cycles(edges: Dict[str, Set[str]]) -> List[List[str]]:
    """Every strongly connected component with more than one module (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    out: List[List[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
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
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def _edges(graph, file_level_only: bool) -> Dict[str, Set[str]]:
    # A package's __init__ re-exporting its own submodules is not a dependency between rooms: edges from a
    # submodule to its own package's __init__ would make every such package a "cycle", so they are left out.
    edges: Dict[str, Set[str]] = {}
    for name, imports in graph.items():
        for target, _, top in imports:
            if file_level_only and not top:
                continue
            if name.startswith(target + "."):
                continue
            edges.setdefault(name, set()).add(target)
    return edges


def test_no_import_cycle_between_modules_even_through_function_local_imports(graph):
    assert _cycles(_edges(graph, file_level_only=True)) == []
    # Counting function-local imports too: none of them exists to dodge a cycle.
    assert _cycles(_edges(graph, file_level_only=False)) == []


def test_every_room_imports_only_the_rooms_below_it(graph):
    bad = []
    for name, imports in graph.items():
        room = _room(name)
        for target, line, _ in imports:
            other = _room(target)
            if other != room and other not in ALLOWED[room]:
                bad.append(f"{name}:{line} ({room}) imports {target} ({other})")
    assert bad == []


def test_the_loop_builds_its_refiner_in_one_module_only(graph):
    users = sorted({name for name, imports in graph.items() if _room(name) == "rro"
                    for target, _, _ in imports if _room(target) == "refiner"})
    assert users == sorted([RRO_REFINER_FACTORY, RRO_CONFIG])
    assert {target for target, _, _ in graph[RRO_CONFIG] if _room(target) == "refiner"} == {REFINER_CONFIG}


def test_the_refiner_package_knows_nothing_of_nerfstudio():
    offenders = []
    for path in sorted((ROOT / "refiner").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] == "nerfstudio"]
    assert offenders == []


# Exceptions used as control flow, not errors (never shown to a user).
CONTROL_FLOW = {f"{PACKAGE}.jobs.benchmarks.supervise.Deadline"}


def test_every_package_error_derives_from_the_one_root():
    import importlib
    import inspect

    from dualdiff3d_ns.errors import DualDiff3DError

    bad = []
    for name in _modules():
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if (inspect.isclass(obj) and issubclass(obj, Exception) and obj.__module__ == name
                    and not issubclass(obj, DualDiff3DError) and f"{name}.{attr}" not in CONTROL_FLOW):
                bad.append(f"{name}.{attr}")
    assert bad == []


def test_the_method_configs_import_no_diffusion_library_until_a_refiner_is_built():
    """nerfstudio imports every plugin's method configs in each ns-* command (ns-eval, ns-viewer, a plain
    ns-train), and the time its plugin discovery takes grows with the modules already loaded: the refiner's
    diffusers / peft stack loads only when a name that needs it is first used."""
    import subprocess
    import sys

    code = ("import sys; import dualdiff3d_ns.method_configs; "
            "heavy = sorted(m for m in ('diffusers', 'peft', 'transformers') if m in sys.modules); "
            "from dualdiff3d_ns.refiner import load_refiner, DualDiffRefiner; "
            "print(heavy, load_refiner.__module__, DualDiffRefiner.__module__, 'diffusers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.split() == ["[]", f"{PACKAGE}.refiner.loading", f"{PACKAGE}.refiner.model", "True"], out.stderr
