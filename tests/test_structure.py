"""The package's shape: no import cycle inside ``lfjax/`` (nor with ``experiments/`` and
``benchmarks/`` beside it), and imports only down lfjax's layers.

Every import counts, also those inside functions or under ``if``: a lazy
import only postpones a cycle to the first call, it does not remove it.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "lfjax"
# the packages beside lfjax that import it (and each other), never imported by it
ALL = ("lfjax", "experiments", "benchmarks")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph(packages: tuple[str, ...] = ("lfjax",)) -> dict[str, set[str]]:
    """``{module: modules of these packages it imports}`` from the source, without importing anything."""
    files = {module_name(p): p for pkg in packages for p in sorted((PKG.parent / pkg).rglob("*.py"))}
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
    # lfjax.io.store imports the trainer only inside a function (train_returns)
    assert "lfjax.learners.trainer" in graph["lfjax.io.store"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle in lfjax: " + " -> ".join(cycle)


def test_no_import_cycle_in_the_experiments_and_benchmarks():
    """Their shared pieces sit below the commands that use them (``experiments.definitions``
    under ``run`` and ``report``; ``benchmarks.timing`` under ``throughput`` and the
    sections it runs), and lfjax imports neither."""
    graph = import_graph(ALL)
    assert {"experiments.run", "experiments.report", "benchmarks.throughput", "benchmarks.timing"} <= set(graph)
    assert "experiments.report" in graph["experiments.run"]
    assert "benchmarks.seed_devices" in graph["benchmarks.throughput"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
    assert not {d for m, deps in graph.items() if m.startswith("lfjax") for d in deps if not d.startswith("lfjax")}


# The layers, lowest first: a module imports only from its own layer or lower ones.
# The base (configuration, errors, environments) sits under every layer but the
# kernels, which import nothing of lfjax outside lfjax/kernels/. Every module is in
# exactly one layer, so a new module has to be placed before this test passes.
LAYERS = (
    (
        "base",
        {"lfjax", "lfjax.errors", "lfjax.config", "lfjax.hyper"}
        | {"lfjax.env_names", "lfjax.envs", "lfjax.seaquest", "lfjax.host_env", "lfjax.probes"},
    ),
    ("kernels", "lfjax.kernels"),
    ("agents", "lfjax.agents"),
    ("learners", "lfjax.learners"),
    ("io", "lfjax.io"),
    ("drivers", "lfjax.drivers"),
    ("commands", {"lfjax.train", "lfjax.run", "lfjax.evaluate", "lfjax.classify", "lfjax.merge"}),
)
COMMANDS = LAYERS[-1][1]


def layer_of(module: str) -> int:
    """The index in LAYERS of the layer that holds ``module``."""
    found = [
        i
        for i, (_, members) in enumerate(LAYERS)
        if (module in members if isinstance(members, set) else module == members or module.startswith(members + "."))
    ]
    assert len(found) == 1, f"{module} is in layers {[LAYERS[i][0] for i in found]}: place it in exactly one"
    return found[0]


def test_every_import_goes_down_the_layers():
    graph = import_graph()
    assert {"lfjax.kernels.cells", "lfjax.learners.trainer", "lfjax.io.store", "lfjax.drivers.driver"} <= set(graph)
    upward = {
        (m, d): (LAYERS[layer_of(m)][0], LAYERS[layer_of(d)][0])
        for m, deps in graph.items()
        for d in deps
        if layer_of(d) > layer_of(m)
    }
    assert not upward, f"imports from a higher layer: {upward}"


def test_kernels_import_only_kernels():
    graph = import_graph()
    kernels = {m for m in graph if m.startswith("lfjax.kernels")}
    assert {"lfjax.kernels.cells", "lfjax.kernels.network", "lfjax.kernels.losses", "lfjax.kernels.replay"} <= kernels
    outside = {m: graph[m] - kernels for m in kernels if graph[m] - kernels}
    assert not outside, outside


def test_the_layers_check_catches_an_upward_import():
    assert layer_of("lfjax.kernels.cells") < layer_of("lfjax.agents.lf") < layer_of("lfjax.learners.trainer")
    assert layer_of("lfjax.learners.trainer") < layer_of("lfjax.io.store") < layer_of("lfjax.drivers.driver")
    assert layer_of("lfjax.drivers.driver") < layer_of("lfjax.run") and layer_of("lfjax.config") == 0


def test_one_driver_below_the_cli():
    """The chunk driver sits between the trainer and the CLI: it imports no CLI
    module, nothing it imports imports it, and the CLI drives chunks only through it."""
    graph = import_graph()
    assert "lfjax.learners.trainer" in graph["lfjax.drivers.driver"] and "lfjax.drivers.driver" in graph["lfjax.run"]
    assert not graph["lfjax.drivers.driver"] & COMMANDS, graph["lfjax.drivers.driver"]
    for low in ("lfjax.learners.trainer", "lfjax.io.store", "lfjax.drivers.sharding", "lfjax.host_env"):
        assert "lfjax.drivers.driver" not in graph[low], low
    assert "lfjax.learners.trainer" not in graph["lfjax.run"]  # the CLI reaches the trainer through the driver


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
