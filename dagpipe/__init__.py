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

__version__ = "0.1.0"

_EXPORTS = {
    "load_graph": "dagpipe.loader",
    "run": "dagpipe.runner",
    "plan": "dagpipe.runner",
    "RunResult": "dagpipe.runner",
    "Graph": "dagpipe.graph",
    "Node": "dagpipe.graph",
    "stage": "dagpipe.primitives",
    "Config": "dagpipe.primitives",
    "FileRef": "dagpipe.primitives",
    "Scaled": "dagpipe.units",
    "Data": "dagpipe.data",
    "Figures": "dagpipe.data",
    "open_store": "dagpipe.store",
    "open_cache": "dagpipe.cache",
    "Cache": "dagpipe.cache",
    "Store": "dagpipe.store",
}

if TYPE_CHECKING:  # what the lazy exports are, for type checkers and IDEs
    from .loader import load_graph
    from .runner import RunResult, plan, run
    from .graph import Graph, Node
    from .primitives import Config, FileRef, stage
    from .units import Scaled
    from .data import Data, Figures
    from .store import Store, open_store
    from .cache import Cache, open_cache

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dagpipe' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value
