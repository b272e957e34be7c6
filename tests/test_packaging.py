"""The distribution: one version, a licence file, and a core install that holds only what the core uses
(a library that only an optional stage needs is an extra, imported where it is used)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import dagpipe
from tests.conftest import modules_loaded

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
# the import name of each distribution whose name is not its import name
IMPORT_NAMES = {
    "pyyaml": "yaml",
    "opencv-python-headless": "cv2",
    "scikit-image": "skimage",
    "open3d-cpu": "open3d",
    "rerun-sdk": "rerun",
    "pillow": "PIL",
    "mlflow-skinny": "mlflow",
}


def _requirement_name(text: str) -> str:
    return re.match(r"[A-Za-z0-9_.\-]+", text).group(0).lower()


def _import_names(requirement: str) -> set[str]:
    """What a requirement installs to import: dask[distributed] is dask and distributed."""
    name = _requirement_name(requirement)
    extras = re.match(r"[^\[;]*\[([^\]]*)\]", requirement)
    return {IMPORT_NAMES.get(name, name.replace("-", "_")), *(e.strip() for e in (extras.group(1).split(",") if extras else ()))}


def _third_party_imports() -> dict[str, list[tuple[str, bool]]]:
    """Per top-level module imported by dagpipe/ and stages/ (neither the standard library nor the project's
    own): where, and whether at the module's top (False: inside a function)."""
    found: dict[str, list[tuple[str, bool]]] = {}
    for package in ("dagpipe", "stages"):
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text())
            typing_only = {
                id(n)
                for block in ast.walk(tree)
                if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.dump(block.test)
                for n in ast.walk(block)
            }
            top_level = {id(n) for n in tree.body}
            for node in ast.walk(tree):
                if id(node) in typing_only:
                    continue
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module]
                    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                    else []
                )
                for name in names:
                    top = name.split(".")[0]
                    if top in sys.stdlib_module_names or top in ("dagpipe", "stages", "__future__"):
                        continue
                    found.setdefault(top, []).append((f"{path.relative_to(ROOT)}:{node.lineno}", id(node) in top_level))
    return found


def test_the_version_is_written_once():
    assert dagpipe.__version__ == metadata.version("dagpipe") == PYPROJECT["version"]
    assert "__version__ =" not in (ROOT / "dagpipe" / "__init__.py").read_text()


def test_the_licence_the_metadata_names_is_shipped():
    assert PYPROJECT["license"] == "MIT" and PYPROJECT["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert (ROOT / "stages" / "py.typed").exists() and (ROOT / "dagpipe" / "py.typed").exists()


def test_every_core_dependency_is_used():
    imported = _third_party_imports()
    unused = [r for r in PYPROJECT["dependencies"] if not _import_names(r) & imported.keys()]
    assert unused == [], f"core dependencies nothing imports: {unused}"


def test_a_library_outside_the_core_is_an_extra_imported_where_it_is_used():
    """Every library the code imports is a dependency; those outside the core are extras, and loading the
    whole framework and every stage of the registry imports none of them."""
    core = set().union(*(_import_names(r) for r in PYPROJECT["dependencies"]))
    extras = set().union(
        *(_import_names(r) for reqs in PYPROJECT["optional-dependencies"].values() for r in reqs if not r.startswith("dagpipe["))
    )
    imported = _third_party_imports()
    assert sorted(m for m in imported if m not in core | extras) == []
    optional = sorted(m for m in imported if m not in core)
    code = (
        "import pkgutil, importlib, dagpipe\n"
        "for m in pkgutil.walk_packages(dagpipe.__path__, 'dagpipe.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        "from dagpipe.model.registry import registry\n"
        "registry()"
    )
    assert modules_loaded(code, optional) == [], "loaded by the core"


def _run_without(library: str, *args: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """``dagpipe ARGS`` in a fresh process in which ``library`` cannot be imported (as if not installed)."""
    code = f"import sys; sys.modules[{library!r}] = None\nfrom dagpipe.cli import main\nsys.exit(main({list(args)!r}))\n"
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_a_stage_whose_extra_is_missing_names_the_extra(tmp_path):
    """Without scikit-image the Middlebury pair's stage, and without Open3D the open3d renderer, say which extra
    to install, with no traceback."""
    cache = ["--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    graph = "graphs/examples/motorcycle_masks_from_file.yaml"
    proc = _run_without("skimage", "run", graph, *cache, "--target", "stereo", tmp_path=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "pip install 'dagpipe[middlebury]'" in proc.stderr and "motorcycle" in proc.stderr
    figures = ["--set", "stereo.scale=0.25", "--set", "figures.cloud_renderer=open3d", "--target", "figures"]
    proc = _run_without("open3d", "run", "graphs/v6.yaml", *cache, *figures, tmp_path=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "pip install 'dagpipe[render3d]'" in proc.stderr and "cloud_renderer" in proc.stderr
