"""Finding stages: the ``dagpipe.stages`` entry-point group and plugin modules.

An entry point names a module or a package; a package's public modules and
subpackages (names not starting with ``_``) are imported, recursively, and the
:func:`~dagpipe.stage.stage` decorators in them register their stages.
``DAGPIPE_PLUGINS`` (comma-separated module names) adds modules without
packaging them, which is handy for experiments and tests.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from importlib.metadata import entry_points
from typing import Any, Mapping

from dagpipe.errors import DagpipeError
from dagpipe.model.primitives import Stage, registered_stages

__all__ = ["registry", "declarations", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = "dagpipe.stages"
_loaded = False
_packages: list[str] = []  # the stage packages and modules named, in order


def _import_stage_module(name: str) -> None:
    try:
        module = importlib.import_module(name)
    except Exception as exc:
        raise DagpipeError(f"cannot import stage module '{name}': {type(exc).__name__}: {exc}") from exc
    if hasattr(module, "__path__"):
        # private modules and packages (the maths, heavy models) are imported by the stages that use them
        for info in sorted(pkgutil.iter_modules(module.__path__), key=lambda i: i.name):
            if not info.name.startswith("_"):
                _import_stage_module(f"{name}.{info.name}")


def registry() -> Mapping[str, Stage]:
    """Every known stage by name, importing stage modules on first use."""
    global _loaded
    if not _loaded:
        names = [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)]
        names += [m.strip() for m in os.environ.get("DAGPIPE_PLUGINS", "").split(",") if m.strip()]
        for name in dict.fromkeys(names):
            _import_stage_module(name)
        _packages[:] = list(dict.fromkeys(names))
        # only now: a module that fails to import fails every call, never leaves a registry half-filled
        _loaded = True
    return registered_stages()


def declarations(name: str) -> list[Any]:
    """What the stage packages declare under ``name`` at their top (``REPORT_SERIES``: what the report draws of
    their outputs), one per package that does: the framework reads it and knows no pipeline words."""
    registry()
    return [getattr(module, name) for module in map(importlib.import_module, _packages) if hasattr(module, name)]
