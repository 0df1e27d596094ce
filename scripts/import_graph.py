"""Who imports whom among the project's top-level packages, and how many lines each holds.

Reads the source with ``ast`` (nothing is imported or run) and prints, for every top-level import
name the wheel installs, its lines of code, the packages it imports (at module level and inside
functions, counted apart) and any import cycle between modules.

    python scripts/import_graph.py            # a Markdown table and the edges
    python scripts/import_graph.py --dot      # Graphviz source of the package graph
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def top_level_names() -> list[str]:
    """The import names the wheel installs: the packages listed in pyproject.toml."""
    import importlib

    tomllib = importlib.import_module("tomllib" if sys.version_info >= (3, 11) else "tomli")
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = tool.get("packages", [])
    if isinstance(packages, dict):  # [tool.setuptools.packages.find]
        packages = packages.get("find", {}).get("include", [])
    names = sorted({p.split(".")[0].rstrip("*") for p in packages})
    return names + sorted(tool.get("py-modules", []))


def module_files(names: list[str]) -> dict[str, Path]:
    files = {}
    for name in names:
        if (ROOT / f"{name}.py").is_file():
            files[name] = ROOT / f"{name}.py"
        for path in sorted((ROOT / name).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            dotted = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            files[dotted] = path
    return files


def imports_of(module: str, path: Path, known: set[str]) -> list[tuple[str, bool]]:
    """(imported first-party module, at module level?) for every import statement in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                continue  # annotations only, never run
            if isinstance(child, ast.Import):
                found.extend((alias.name, top) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = module.split(".")
                    anchor = anchor[: len(anchor) - child.level + (1 if is_package else 0)]
                    base = ".".join([*anchor, base] if base else anchor)
                for alias in child.names:
                    candidate = f"{base}.{alias.name}"
                    found.append((candidate if candidate in known else base, top))
            visit(child, inner)

    visit(tree, True)
    roots = {k.split(".")[0] for k in known}
    return [(name, top) for name, top in found if name.split(".")[0] in roots]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strong(w)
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

    sys.setrecursionlimit(10_000)
    for v in sorted(edges):
        if v not in index:
            strong(v)
    return out


def resolve(name: str, known: set[str]) -> str:
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dot", action="store_true", help="print Graphviz source instead")
    args = parser.parse_args(argv)

    names = top_level_names()
    files = module_files(names)
    known = set(files)
    module_edges: dict[str, set[str]] = defaultdict(set)  # module-level imports
    any_edges: dict[str, set[str]] = defaultdict(set)  # every import statement, in functions too
    package_edges: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    lines: dict[str, int] = defaultdict(int)
    for module, path in files.items():
        package = module.split(".")[0]
        lines[package] += sum(1 for line in path.read_text().splitlines() if line.strip())
        for target, top in imports_of(module, path, known):
            target = resolve(target, known)
            if not target or target == module:
                continue
            if not (target.startswith(module + ".") and path.name == "__init__.py"):
                any_edges[module].add(target)
                if top:
                    module_edges[module].add(target)
            other = target.split(".")[0]
            if other != package:
                package_edges[(package, other)][0 if top else 1] += 1

    if args.dot:
        print("digraph imports {")
        for (a, b), (top, local) in sorted(package_edges.items()):
            print(f'  "{a}" -> "{b}" [label="{top}+{local}"];')
        print("}")
        return 0

    print("| package | lines (non-blank) | imports (module level + in functions) |")
    print("|---|---|---|")
    for package in names:
        targets = [f"{b} ({t}+{f})" for (a, b), (t, f) in sorted(package_edges.items()) if a == package]
        print(f"| `{package}` | {lines[package]} | {', '.join(targets) or '—'} |")
    found = cycles(module_edges)
    print(f"\nimport cycles between modules, module-level imports: {len(found)}")
    for component in found:
        print("  " + " <-> ".join(component))
    anywhere = cycles(any_edges)
    print(f"import cycles between modules, counting imports inside functions: {len(anywhere)}")
    for component in anywhere:
        print("  " + " <-> ".join(component))
    return 1 if found or anywhere else 0


if __name__ == "__main__":
    raise SystemExit(main())
