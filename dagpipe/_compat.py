"""The module paths of the release before the subpackages, for one release: importing one warns and
gives the module where it lives now."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType

MOVED = {
    f"dagpipe.{old}": f"dagpipe.{new}"
    for old, new in {
        "data": "model.data",
        "primitives": "model.primitives",
        "units": "model.units",
        "registry": "model.registry",
        "yamlsafe": "model.yamlsafe",
        "graph": "model.graph",
        "loader": "model.loader",
        "hashing": "model.hashing",
        "codehash": "model.codehash",
        "keys": "model.keys",
        "dataset": "model.dataset",
        "store": "cache.store",
        "_zarr_store": "cache.local",
        "_object_store": "cache.objects",
        "history": "cache.history",
        "testing": "cache.testing",
        "runner": "execution.runner",
        "scheduler": "execution.scheduler",
        "executors": "execution.executors",
        "follow": "execution.follow",
        "diff": "studies.diff",
        "ablate": "studies.ablate",
        "benchmark": "studies.benchmark",
        "tune": "studies.tune",
        "report": "presentation.report",
        "show": "presentation.show",
        "describe": "presentation.describe",
    }.items()
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = MOVED[spec.name]
        warnings.warn(
            f"{spec.name} is now {new}: import it from there (the old path goes in the next release)", DeprecationWarning, stacklevel=2
        )
        return importlib.import_module(new)

    def exec_module(self, module: ModuleType) -> None:
        pass  # the module is the one where it lives now, already executed


def install() -> None:
    if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
        sys.meta_path.append(_MovedModules())
