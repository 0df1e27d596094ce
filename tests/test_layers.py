"""The layers point one way: dynamics ← telemetry ← agents, analysis ← landscape (the application).

Read from the source with ``ast`` (nothing is imported), every import statement counts: at module
level or inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("dynamics", "telemetry", "agents", "analysis", "landscape")

#: Package → the first-party packages it must never import.
FORBIDDEN = {
    "dynamics": {"telemetry", "agents", "analysis", "landscape"},
    "telemetry": {"agents", "analysis", "landscape"},
    "agents": {"analysis", "landscape"},
    "analysis": {"agents", "landscape"},
}
#: Package → third-party modules it must not import at module level (the application's, or heavy).
NOT_AT_MODULE_LEVEL = {
    "dynamics": {"torch", "rerun", "numba"},
    "analysis": {"rerun", "argparse", "ray", "sklearn"},
}
#: Modules exempt from that, each for the one module it is made of: the spacecraft compiled by numba
#: (the one shared by the training pass and the analyzers' flights; ``import dynamics`` leaves it out).
COMPILED = {"dynamics/compiled.py": {"numba"}}
#: Modules that importing a package must not load (its own torch or numba modules are opt-in).
NOT_ON_IMPORT = {
    "dynamics": {"torch", "numba", "rerun", "telemetry"},
    "telemetry": {"torch", "numba", "rerun", "agents", "analysis"},
    "analysis": {"rerun", "ray", "sklearn", "agents", "landscape"},
}


def imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, at module level?) of every import statement in ``path``."""
    found = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", None) == "TYPE_CHECKING":
                continue
            if isinstance(child, ast.Import):
                found.extend((a.name, top) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                found.append((child.module, top))
            visit(child, top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(ast.parse(path.read_text(), filename=str(path)), True)
    return found


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_library_never_imports_the_packages_above_it(package):
    wrong = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in modules(package)
        for name, _ in imports(path)
        if name.split(".")[0] in FORBIDDEN[package]
    ]
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("package", sorted(NOT_AT_MODULE_LEVEL))
def test_a_library_imports_no_application_or_heavy_module_at_module_level(package):
    wrong = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in modules(package)
        for name, top in imports(path)
        if top
        and name.split(".")[0] in NOT_AT_MODULE_LEVEL[package]
        and name.split(".")[0] not in COMPILED.get(str(path.relative_to(ROOT)), ())
    ]
    assert not wrong, "\n".join(wrong)


def test_the_wheel_installs_the_four_libraries_and_the_application_only():
    import importlib
    import sys

    tomllib = importlib.import_module("tomllib" if sys.version_info >= (3, 11) else "tomli")
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "py-modules" not in tool
    assert sorted(tool["packages"]["find"]["include"]) == sorted(f"{p}*" for p in OURS)
    assert all((ROOT / p / "__init__.py").is_file() for p in OURS)
    assert not [p.name for p in ROOT.glob("*.py")], "no loose modules at the top"


def test_the_package_graph_has_no_cycle_even_through_function_local_imports():
    edges = {package: set() for package in OURS}
    for package in OURS:
        for path in modules(package):
            for name, _ in imports(path):
                top = name.split(".")[0]
                if top in OURS and top != package:
                    edges[package].add(top)
    order = ["dynamics", "telemetry", "agents", "analysis", "landscape"]
    for package, targets in edges.items():  # every edge points down the order: no cycle can exist
        assert all(order.index(t) < order.index(package) for t in targets), (package, targets)


@pytest.mark.parametrize("package", sorted(NOT_ON_IMPORT))
def test_importing_a_library_loads_none_of_what_it_must_not(package):
    import subprocess
    import sys

    code = f"import sys, {package}; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert not set(out.stdout.split()) & NOT_ON_IMPORT[package]


def test_no_two_modules_import_each_other_even_inside_functions():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "import_graph.py")], capture_output=True, text=True, cwd=ROOT
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "counting imports inside functions: 0" in out.stdout
