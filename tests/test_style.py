"""ruff is part of the test suite, so the README's test command also keeps the code lint-clean."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("ruff") is None, reason="ruff not installed (pip install -e '.[test]')")
def test_ruff_is_clean():
    out = subprocess.run(["ruff", "check", str(ROOT)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr


def _declared_distributions() -> set[str]:
    """Every distribution the installed package requires, extras included (from pyproject.toml)."""
    import re
    from importlib.metadata import requires

    return {
        re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requires("rl-landscape")
    }


def test_every_imported_third_party_module_is_a_declared_dependency():
    import ast
    import sys
    from importlib.metadata import packages_distributions

    ours = (
        {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists()}
        | {p.stem for p in ROOT.glob("*.py")}
        | {p.stem for p in (ROOT / "tests").glob("*.py")}  # one test module's helpers in another
    )
    distributions = packages_distributions()
    declared = _declared_distributions()
    undeclared = []
    for path in [*ROOT.glob("*.py"), *ROOT.glob("*/*.py")]:
        if path.parts[-2] in {"docs", ".ci"}:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in ours or top in sys.stdlib_module_names or top == "__future__":
                    continue
                dists = {d.lower().replace("_", "-") for d in distributions.get(top, [])}
                if not dists & declared:
                    undeclared.append(f"{path.relative_to(ROOT)}: {name} (from {sorted(dists) or '?'})")
    assert not undeclared, "imported but not declared in pyproject.toml:\n" + "\n".join(
        sorted(set(undeclared))
    )
