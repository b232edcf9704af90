"""The package layout stays as built: layers, no cycles, module and function sizes, lazy heavy imports.

Imports are read with ``ast`` (every ``import``, also those inside
functions), so the test needs no import of the modules it checks.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "selfcal_cli"

# The algorithm packages are pure: numpy/scipy/OpenCV/pycolmap estimation, no I/O and no orchestration.
ALGORITHMS = {"geometry", "optim", "projective", "quasi_affine", "metric", "planar"}
UPPER = {"io", "pipelines", "cli", "features", "render", "simulate", "evaluation", "tracks"}
# The base every layer may use: typed errors, the data types stages hand on.
BASE = {"errors", "scene", "progress"}

MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
# One documented algorithm may need more (Hartley's LM, §4.2-4.3), and the lead's files below are
# being rewritten on main; their sizes are that work's to settle.
LONG_FUNCTIONS = {
    "optim/lm.py:levenberg_marquardt",
    "projective/reconstruction.py:run_projective_reconstruction",
}
EXEMPT_MODULES = {"optim/schur.py", "projective/reconstruction.py", "projective/initial_pair.py",
                  "projective/bundle.py", "tracks.py"}


def _modules() -> dict[str, Path]:
    """Dotted name (without the ``selfcal_cli.`` prefix) of every module."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts) or "__init__"] = path
    return out


def _imports(name: str, path: Path) -> set[str]:
    """Dotted names (without ``selfcal_cli.``) that module ``name`` imports, wherever in it."""
    is_package = path.name == "__init__.py"
    package = name.split(".") if is_package else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] if node.module else [f"{target}.{a.name}".strip(".") for a in node.names]
            elif node.module and node.module.startswith("selfcal_cli"):
                names = [node.module[len("selfcal_cli."):]] if node.module != "selfcal_cli" else \
                    [a.name for a in node.names]
            else:
                continue
            found.update(n for n in names if n)
        elif isinstance(node, ast.Import):
            found.update(a.name[len("selfcal_cli."):] for a in node.names if a.name.startswith("selfcal_cli."))
    return found


def _node(dotted: str) -> str:
    """The package (or top-level module) a dotted name belongs to."""
    return dotted.split(".")[0]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    """Package-level import graph: package -> packages it imports (itself excluded)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in _modules().items():
        for target in _imports(name, path):
            if _node(target) != _node(name):
                edges[_node(name)].add(_node(target))
    return edges


def test_the_parser_sees_known_imports(graph):
    """Guard the guard: edges that exist must be found (relative, absolute and in-function imports)."""
    assert "geometry" in graph["metric"] and "optim" in graph["metric"]
    assert "io" in graph["pipelines"] and "pipelines" in graph["cli"]
    assert "scene" in graph["io"]


def test_algorithm_packages_import_nothing_upward(graph):
    bad = {pkg: sorted(graph[pkg] & UPPER) for pkg in ALGORITHMS if graph[pkg] & UPPER}
    assert not bad, f"algorithm packages import I/O or orchestration: {bad}"


def test_base_modules_stay_at_the_bottom(graph):
    allowed = {"geometry": {"errors"}, "optim": set(), "errors": set(), "scene": {"geometry"}, "progress": set()}
    bad = {pkg: sorted(graph[pkg] - ok) for pkg, ok in allowed.items() if graph[pkg] - ok}
    assert not bad, f"base modules import beyond their layer: {bad}"


def test_no_package_cycles(graph):
    """Depth-first search for a cycle in the package graph."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            pytest.fail(f"import cycle between packages: {' -> '.join(cycle)}")


def test_pipelines_are_the_only_orchestration(graph):
    """The CLI reaches the algorithms only through pipelines (and evaluation for `evaluate`)."""
    assert not graph["cli"] & (ALGORITHMS - {"geometry"}), sorted(graph["cli"] & ALGORITHMS)


def _rel(path: Path) -> str:
    return path.relative_to(PACKAGE).as_posix()


def test_module_sizes():
    too_long = {_rel(p): n for p in PACKAGE.rglob("*.py")
                if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not too_long, f"modules over {MAX_MODULE_LINES} lines: {too_long}"


def test_function_sizes():
    too_long = {}
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                key = f"{_rel(path)}:{node.name}"
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and key not in LONG_FUNCTIONS and _rel(path) not in EXEMPT_MODULES:
                    too_long[key] = n
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines: {too_long}"


def test_every_package_states_its_public_names():
    for init in PACKAGE.rglob("__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
        assert doc, f"{_rel(init)} has no docstring stating the package's public names"


def test_heavy_imports_stay_lazy():
    """Importing every module (as --doctest-modules does) loads neither open3d nor matplotlib."""
    code = (
        "import importlib, sys\n"
        f"for name in {sorted(_modules())!r}:\n"
        "    importlib.import_module('selfcal_cli' if name == '__init__' else 'selfcal_cli.' + name)\n"
        "print(sorted(m for m in ('open3d', 'matplotlib') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=PACKAGE.parent)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout
