"""The package's shape: no import cycle inside ``lfjax/``.

Every import counts, also those inside functions or under ``if``: a lazy
import only postpones a cycle to the first call, it does not remove it.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "lfjax"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """``{module: modules of lfjax it imports}`` from the source, without importing anything."""
    files = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from . import x, from ..y import z
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                deps.add(base)
                deps.update(f"{base}.{a.name}" for a in node.names)  # from pkg import submodule
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_graph_sees_function_level_imports():
    graph = import_graph()
    assert "lfjax.train" in graph and "lfjax.run" in graph
    # lfjax.store imports the trainer only inside a function (train_returns)
    assert "lfjax.trainer" in graph["lfjax.store"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle in lfjax: " + " -> ".join(cycle)


def test_io_and_trainer_stay_below_the_cli():
    graph = import_graph()
    cli = {"lfjax.run", "lfjax.train", "lfjax.merge", "lfjax.policy", "lfjax.evaluate"}
    assert not graph["lfjax.store"] & cli, graph["lfjax.store"]
    assert not graph["lfjax.trainer"] & (cli | {"lfjax.store"}), graph["lfjax.trainer"]


def test_one_driver_below_the_cli():
    """The chunk driver sits between the trainer and the CLI: it imports no CLI
    module, nothing it imports imports it, and the CLI drives chunks only through it."""
    graph = import_graph()
    cli = {"lfjax.run", "lfjax.train", "lfjax.merge", "lfjax.policy", "lfjax.evaluate"}
    assert "lfjax.trainer" in graph["lfjax.driver"] and "lfjax.driver" in graph["lfjax.run"]
    assert not graph["lfjax.driver"] & cli, graph["lfjax.driver"]
    for low in ("lfjax.trainer", "lfjax.store", "lfjax.sharding", "lfjax.host_env"):
        assert "lfjax.driver" not in graph[low], low
    assert "lfjax.trainer" not in graph["lfjax.run"]  # the CLI reaches the trainer through the driver


# Import names whose distribution is named otherwise, for packages not installed here.
DIST_OF = {"PIL": "pillow", "sklearn": "scikit-learn", "tensorboardX": "tensorboardX"}


def third_party_imports(roots=("lfjax", "experiments", "benchmarks", "tests")) -> dict[str, set[str]]:
    """``{top-level module: files}`` of every import that is neither stdlib nor the project's own."""
    import sys

    own = set(roots)
    found: dict[str, set[str]] = {}
    for root in roots:
        for path in sorted((PKG.parent / root).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and not node.level:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split(".")[0]
                    if top not in sys.stdlib_module_names and top not in own and top != "__future__":
                        found.setdefault(top, set()).add(str(path.relative_to(PKG.parent)))
    return found


def declared_distributions() -> set[str]:
    """Normalised names of every requirement in pyproject.toml: dependencies and all extras."""
    import re
    import tomllib

    project = tomllib.loads((PKG.parent / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    return {re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", r).group(0)).lower() for r in reqs}


def test_every_imported_package_is_declared():
    """Every third-party package that the code imports is in pyproject.toml (none only
    arrives as another's dependency, as scipy did through jax)."""
    import importlib.metadata
    import re

    installed = importlib.metadata.packages_distributions()
    declared = declared_distributions()
    imports = third_party_imports()
    assert {"jax", "numpy", "scipy", "pytest"} <= set(imports)  # the scan sees the code's imports
    missing = {}
    for module, files in imports.items():
        dists = installed.get(module) or [DIST_OF.get(module, module)]
        if not {re.sub(r"[-_.]+", "-", d).lower() for d in dists} & declared:
            missing[module] = sorted(files)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
