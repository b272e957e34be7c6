"""The framework's layout: subpackages in layers, each importing only those below it, and no module
importing one that imports it back (lazy imports inside functions counted: they are for start-up
cost, never a way around a circle)."""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "dagpipe"
# bottom to top; the modules at the package's top level besides __init__ are the base every layer uses
LAYERS = ["base", "model", "cache", "execution", "studies", "presentation", "cli"]


def _module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = (package.name, *path.relative_to(package).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str], package: Path = PACKAGE) -> set[str]:
    tree = ast.parse(path.read_text())
    typing_only = {
        id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.dump(block.test) for n in ast.walk(block)
    }
    name, found, top = _module_name(path, package), set(), package.name
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level and top == "dagpipe":
                raise AssertionError(f"{name}: relative import of {node.module}; dagpipe imports absolutely")
            base = name if path.name == "__init__.py" else name.rpartition(".")[0]
            module = (
                ".".join([*base.split(".")[: len(base.split(".")) - node.level + 1], *([node.module] if node.module else [])])
                if node.level
                else node.module
            )
            if module and module.split(".")[0] == top:
                for alias in node.names:
                    sub = f"{module}.{alias.name}"
                    found.add(sub if sub in modules else module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == top}
    return {m for m in found if m != name}


def _graph(package: Path = PACKAGE) -> nx.DiGraph:
    files = {_module_name(p, package): p for p in package.rglob("*.py")}
    graph = nx.DiGraph()
    for name, path in files.items():
        graph.add_node(name)
        for target in _imports(path, set(files), package):
            graph.add_edge(name, target)
    return graph


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 2 or parts[-1] in LAYERS else 0


@pytest.mark.slow
@pytest.mark.parametrize("package", ["dagpipe", "stages"])
def test_no_module_imports_one_that_imports_it_back(package):
    graph = _graph(ROOT / package)
    if package == "dagpipe":
        graph.remove_node("dagpipe")  # the facade's lazy exports reach everything, and nothing imports it back but by name
    cycles = list(nx.simple_cycles(graph))
    assert cycles == [], "import circles:\n" + "\n".join(" -> ".join(c + [c[0]]) for c in sorted(cycles, key=len)[:20])


@pytest.mark.slow
def test_each_layer_imports_only_those_below_it():
    graph = _graph()
    entry = {"dagpipe", "dagpipe.__main__"}  # the lazy facade and `python -m dagpipe` stand above every layer
    upward = sorted(
        f"{a} ({LAYERS[_layer(a)]}) imports {b} ({LAYERS[_layer(b)]})"
        for a, b in graph.edges
        if a not in entry and b != "dagpipe" and _layer(b) > _layer(a)
    )
    assert upward == []


def _lazy_import_runs(tree: ast.AST) -> list[list[ast.stmt]]:
    """Runs of consecutive import statements inside functions."""
    runs = []
    for function in ast.walk(tree):
        if not isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for block in ast.walk(function):
            for field in ("body", "orelse", "finalbody"):
                statements = getattr(block, field, None)
                if not isinstance(statements, list) or (
                    block is not function and isinstance(block, (ast.FunctionDef, ast.AsyncFunctionDef))
                ):
                    continue
                run: list[ast.stmt] = []
                for statement in [*statements, None]:
                    if isinstance(statement, (ast.Import, ast.ImportFrom)):
                        run.append(statement)
                    elif run:
                        runs.append(run)
                        run = []
    return runs


# the names the comments give libraries, by their module
LIBRARIES = {"OpenCV": "cv2", "Pillow": "PIL", "scikit-image": "skimage", "Dask": "distributed", "PyYAML": "yaml"}


def _top_level_imports(tree: ast.Module) -> set[str]:
    found = set()
    for statement in tree.body:
        if isinstance(statement, ast.Import):
            found |= {a.name for a in statement.names} | {a.name.split(".")[0] for a in statement.names}
        elif isinstance(statement, ast.ImportFrom) and not statement.level and statement.module:
            found |= {statement.module, statement.module.split(".")[0]}
    return found


@pytest.mark.parametrize("package", ["dagpipe", "stages"])
def test_every_lazy_import_says_why(package):
    """An import inside a function is there for start-up cost (or a platform) and says which in a ``# lazy``
    comment on one of its run's lines, naming what it spares loading: never a library the module imports at
    its top anyway. One that spares nothing belongs at the top of the module."""
    problems = []
    for path in sorted((ROOT / package).rglob("*.py")):
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        loaded = _top_level_imports(tree)
        for run in _lazy_import_runs(tree):
            where = f"{path.relative_to(ROOT)}:{run[0].lineno}: {lines[run[0].lineno - 1].strip()}"
            comments = [
                lines[i].split("#", 1)[1] for st in run for i in range(st.lineno - 1, st.end_lineno or st.lineno) if "#" in lines[i]
            ]
            if not any("lazy" in c for c in comments):
                problems.append(f"{where}: no reason given")
            for comment in comments:
                if "for start-up:" in comment:
                    named = [n.strip() for n in comment.split("for start-up:", 1)[1].split(",")]
                    problems += [f"{where}: the module imports {n} at its top already" for n in named if LIBRARIES.get(n, n) in loaded]
    assert problems == [], "lazy imports:\n" + "\n".join(problems)


HEAVY = ("scipy", "numba", "torch", "skimage", "open3d", "matplotlib", "zarr", "transformers")


def test_a_fresh_process_that_lists_and_plans_loads_no_heavy_library():
    """A process pays only for what it uses: listing every stage and planning V6 import none of the libraries
    that only running a stage needs (numba's set-up, SciPy through it, torch, zarr for the cache's files)."""
    from tests.conftest import modules_loaded

    code = (
        "import dagpipe\n"
        "from dagpipe.cli import main\n"
        "assert main(['stages']) == 0\n"
        "dagpipe.plan(dagpipe.load_graph('graphs/v6.yaml'), cache=dagpipe.Cache.memory())"
    )
    assert modules_loaded(code, list(HEAVY), timeout=120) == []
