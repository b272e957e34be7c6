"""dagpipe: declarative, cached, composable graphs of typed stages.

The public API is small::

    graph = dagpipe.load_graph("graphs/v6.yaml", overrides={"guided_filter.radius": 6})
    result = dagpipe.run(graph, cache="cache/")
    result.status["disparity"]          # "ran" or "cached"
    depth = numpy.asarray(result.output("depth"))

Names are imported on first use, so ``import dagpipe`` stays cheap.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from dagpipe import _compat

_EXPORTS = {
    "load_graph": "dagpipe.model.loader",
    "run": "dagpipe.execution.runner",
    "plan": "dagpipe.execution.runner",
    "RunResult": "dagpipe.execution.runner",
    "Graph": "dagpipe.model.graph",
    "Node": "dagpipe.model.graph",
    "stage": "dagpipe.model.primitives",
    "Config": "dagpipe.model.primitives",
    "FileRef": "dagpipe.model.primitives",
    "Scaled": "dagpipe.model.units",
    "Data": "dagpipe.model.data",
    "Figures": "dagpipe.model.data",
    "open_store": "dagpipe.cache",
    "open_cache": "dagpipe.cache",
    "Cache": "dagpipe.cache",
    "Store": "dagpipe.cache.store",
}

if TYPE_CHECKING:  # what the lazy exports are, for type checkers and IDEs
    from dagpipe.cache import Cache, open_cache, open_store
    from dagpipe.cache.store import Store
    from dagpipe.execution.runner import RunResult, plan, run
    from dagpipe.model.data import Data, Figures
    from dagpipe.model.graph import Graph, Node
    from dagpipe.model.loader import load_graph
    from dagpipe.model.primitives import Config, FileRef, stage
    from dagpipe.model.units import Scaled

    __version__: str

__all__ = [
    "Cache",
    "Config",
    "Data",
    "FileRef",
    "Figures",
    "Graph",
    "Node",
    "RunResult",
    "Scaled",
    "Store",
    "__version__",
    "load_graph",
    "open_cache",
    "open_store",
    "plan",
    "run",
    "stage",
]

_compat.install()


def _version() -> str:
    """The installed distribution's version: pyproject.toml is its one source."""
    from importlib import metadata  # lazy, for start-up: importlib.metadata (email, zipfile), read by --version

    try:
        return metadata.version("dagpipe")
    except metadata.PackageNotFoundError:  # the source tree on sys.path, never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        value: Any = _version()
        globals()[name] = value
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dagpipe' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value
