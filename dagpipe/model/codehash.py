"""Code fingerprints: a stage's key changes when its code does, not its comments.

The fingerprint of a function is the digest of its abstract syntax tree with
docstrings removed (so comments, docstrings and formatting do not count),
together with the fingerprints of every function and class of the same
top-level package that it refers to by name, followed transitively, and the
module-level statements that define the constants it refers to (``_TABLE =
...``, where the module's own code or a same-package module it took the name
from defines it; the names those statements use are followed in turn), so
that a changed constant moves the key as a changed line of code does. A
module of the same package imported *inside* a function (stages import
heavy modules lazily) counts whole: its source's syntax tree, and
transitively the same-package modules it imports, read from disk without
importing them, so the fingerprint is the same whether or not the module
happens to be loaded. Code from other packages (numpy, OpenCV, dagpipe
itself) is identified by the package versions recorded in an entry's
provenance, not hashed.
"""

from __future__ import annotations

import ast
import importlib.machinery
import importlib.util
import inspect
import json
import os
import sys
import textwrap
import types
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple

import xxhash

from dagpipe.fileio import read_json, write_text

__all__ = ["code_fingerprint", "CodeMemo"]

_MEMO: dict[Any, str] = {}
_SOURCES: dict[Any, tuple[str, ast.AST] | None] = {}  # parsed functions and classes, once per process
_MODULES: dict[str, tuple[list[int] | None, str, list[str]]] = {}  # module file -> (stamp, digest, imported modules)
_DEFINITIONS: dict[str, tuple[list[int] | None, _Definitions]] = {}  # module file -> (stamp, its defining statements)
# bump when what a fingerprint covers changes (2: modules imported inside functions; 3: module digests combined
# sorted; 4: module-level constants)
_SCHEME = "4"


def _top_package(module_name: str) -> str:
    return module_name.split(".")[0]


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Module)):
            body = node.body
            first = body[0] if body else None
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def _normalised_source(obj: Any) -> tuple[str, ast.AST] | None:
    """The docstring-free syntax tree of a function or class, and its dump (parsed once per process)."""
    if obj in _SOURCES:
        return _SOURCES[obj]
    try:
        source = inspect.getsource(obj)
    except (OSError, TypeError):
        parsed = None
    else:
        tree = _strip_docstrings(ast.parse(textwrap.dedent(source)))
        parsed = ast.dump(tree, annotate_fields=False, include_attributes=False), tree
    try:
        _SOURCES[obj] = parsed
    except TypeError:  # an unhashable object: not remembered
        pass
    return parsed


def _referenced_names(tree: ast.AST) -> Iterable[list[str]]:
    """Dotted name chains used in ``tree`` (``np.linalg.inv`` -> [np, linalg, inv])."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            chain: list[str] = []
            current: ast.AST = node
            while isinstance(current, ast.Attribute):
                chain.append(current.attr)
                current = current.value
            if isinstance(current, ast.Name):
                chain.append(current.id)
                yield chain[::-1]
        elif isinstance(node, ast.Name):
            yield [node.id]


def _resolve(chain: list[str], namespace: dict[str, Any]) -> list[Any]:
    """Objects reached along ``chain``: each prefix that resolves."""
    found: list[Any] = []
    if chain[0] not in namespace:
        return found
    obj = namespace[chain[0]]
    found.append(obj)
    for attr in chain[1:]:
        if not isinstance(obj, (types.ModuleType, type)):
            break
        try:
            obj = getattr(obj, attr)
        except AttributeError:
            break
        found.append(obj)
    return found


def _plain(obj: Any) -> Any:
    """The Python function behind decorators and JIT wrappers (``__wrapped__``, ``py_func``)."""
    if callable(obj):
        obj = inspect.unwrap(obj)
        inner = getattr(obj, "py_func", None)
        if isinstance(inner, types.FunctionType):
            obj = inner
    return obj


def _project_object(obj: Any, package: str) -> bool:
    obj = _plain(obj)
    module = getattr(obj, "__module__", None)
    return isinstance(obj, (types.FunctionType, type)) and isinstance(module, str) and _top_package(module) == package


def _file_stamp(path: str) -> list[int] | None:
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return [stat.st_mtime_ns, stat.st_size]


def code_fingerprint(fn: Callable[..., Any], *extra: Any) -> str:
    """Digest of ``fn`` (and ``extra`` objects) and the project code they use."""
    key = (fn, *extra)
    if key not in _MEMO:
        _MEMO[key] = _fingerprint(fn, extra)[0]
    return _MEMO[key]


def _source_file(obj: Any) -> str:
    """The file of the module ``obj`` is defined in ('' for none)."""
    module = sys.modules.get(getattr(obj, "__module__", "") or "")
    return str(getattr(module, "__file__", "") or "")


class CodeMemo:
    """Fingerprints remembered on disk with the mtime and size of each source file read.

    A later process skips parsing while those files are unchanged. New
    records are written by :meth:`flush` (after a successful run).
    """

    def __init__(self, memo_dir: Path | None) -> None:
        self._memo_dir = memo_dir
        self._pending: dict[Path, dict[str, Any]] = {}

    def fingerprint(self, fn: Callable[..., Any], *extra: Any) -> str:
        key = (fn, *extra)
        if key in _MEMO or self._memo_dir is None:
            return code_fingerprint(fn, *extra)
        # the scheme's version first: a record made by an older way of fingerprinting is not reused; each object's
        # file too: another checkout's module of the same name (a cache shared by two) is other code
        name = "|".join([_SCHEME, *(f"{getattr(o, '__module__', '')}.{getattr(o, '__qualname__', o)}@{_source_file(o)}" for o in key)])
        memo = self._memo_dir / f"{xxhash.xxh3_128_hexdigest(name.encode())}.json"
        try:
            record = read_json(memo)
            if record["name"] == name and all(_file_stamp(f) == stamp for f, stamp in record["files"].items()):
                _MEMO[key] = record["fingerprint"]
                return str(record["fingerprint"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
        digest, files = _fingerprint(fn, extra)
        _MEMO[key] = digest
        stamps = {f: _file_stamp(f) for f in files}
        if all(stamps.values()):
            self._pending[memo] = {"name": name, "fingerprint": digest, "files": stamps}
        return digest

    def flush(self) -> None:
        for memo, record in self._pending.items():
            try:
                memo.parent.mkdir(parents=True, exist_ok=True)
                write_text(memo, json.dumps(record))
            except OSError:  # the memo only saves time
                pass
        self._pending.clear()


def _imported_modules(tree: ast.AST, importer: str, package: str, *, local_only: bool) -> Iterable[str]:
    """Names of the modules of ``package`` that ``tree`` imports (inside functions only, if ``local_only``).

    ``from . import x`` yields the submodule ``pkg.x`` when there is one,
    else the package itself (``x`` is then a name defined in it).
    """
    scopes = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))] if local_only else [tree]
    for scope in scopes:
        for node in ast.walk(scope):
            if isinstance(node, ast.ImportFrom):
                try:
                    base = (
                        importlib.util.resolve_name("." * node.level + (node.module or ""), importer) if node.level else node.module or ""
                    )
                except (ImportError, ValueError):
                    continue
                if _top_package(base) != package:
                    continue
                for alias in node.names:
                    submodule = f"{base}.{alias.name}"
                    yield submodule if _module_file(submodule) else base
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if _top_package(alias.name) == package:
                        yield alias.name


def _module_file(name: str) -> str | None:
    """The source file of module ``name``, found without importing it or its parents (None if there is none).

    ``importlib.util.find_spec("a.b.c")`` imports ``a.b``; for ``from a.b import c`` the name ``a.b.c`` may be
    a function of ``a.b``, and importing ``a.b`` (which may import torch) is what a lazy import avoids.
    """
    module = sys.modules.get(name)
    origin = getattr(module, "__file__", None) if module is not None else None
    if origin is None:
        top, *parts = name.split(".")
        package = sys.modules.get(top)
        locations = getattr(package, "__path__", None)
        spec = None
        if locations is None or not parts:
            try:
                spec = importlib.util.find_spec(name)
            except (ImportError, ValueError, AttributeError):
                return None
        else:
            for part in parts:
                if locations is None:  # a module, not a package: the rest is an attribute of it
                    return None
                spec = importlib.machinery.PathFinder.find_spec(part, list(locations))
                if spec is None:
                    return None
                locations = spec.submodule_search_locations
        origin = spec.origin if spec is not None else None
    return origin if origin and origin.endswith(".py") else None


def _module_digest(name: str, path: str, package: str) -> tuple[str, list[str]]:
    """Digest of a module's docstring-free syntax tree and the same-package modules it imports (parsed once per file version)."""
    stamp = _file_stamp(path)
    known = _MODULES.get(path)
    if known is not None and known[0] == stamp:
        return known[1], known[2]
    try:
        tree = _strip_docstrings(ast.parse(Path(path).read_text()))
    except (OSError, SyntaxError, UnicodeDecodeError):
        return xxhash.xxh3_128_hexdigest(f"<unreadable module {name}>".encode()), []
    importer = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    digest = xxhash.xxh3_128_hexdigest(ast.dump(tree, annotate_fields=False, include_attributes=False).encode())
    imports = sorted(set(_imported_modules(tree, importer, package, local_only=False)))
    _MODULES[path] = (stamp, digest, imports)
    return digest, imports


def _module_fingerprints(names: Iterable[str], package: str, h: Any, files: set[str], seen: set[str]) -> None:
    """Add whole modules (and the same-package modules they import), in name order, to ``h``."""
    digests: dict[str, str] = {}
    pending = list(names)
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        path = _module_file(name)
        if path is None:
            continue
        files.add(path)
        digests[name], imports = _module_digest(name, path, package)
        pending.extend(imports)
    for name in sorted(digests):
        h.update(f"module {name}\0{digests[name]}\0".encode())


class _Definitions(NamedTuple):
    """A module file's top-level statements that define names: by the name they mention (assigned, imported,
    mutated: ``TABLE.update(...)``, ``TABLE[k] = v``), and the modules it star-imports."""

    statements: dict[str, list[ast.stmt]]
    star_imports: list[ast.ImportFrom]


def _definitions(path: str) -> _Definitions:
    """The defining statements of a module file (parsed once per file version); functions, classes and plain
    ``import`` statements are left out: functions and classes are followed as objects, modules as modules."""
    stamp = _file_stamp(path)
    known = _DEFINITIONS.get(path)
    if known is not None and known[0] == stamp:
        return known[1]
    found = _Definitions({}, [])
    try:
        tree = ast.parse(Path(path).read_text())
    except (OSError, SyntaxError, UnicodeDecodeError):
        tree = ast.Module(body=[], type_ignores=[])
    for statement in tree.body:
        if isinstance(statement, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Import)):
            continue
        names = set()
        for node in ast.walk(statement):
            if isinstance(node, ast.Name):
                names.add(node.id)
            elif isinstance(node, ast.ImportFrom):
                if any(alias.name == "*" for alias in node.names):
                    found.star_imports.append(node)
                names.update(alias.asname or alias.name for alias in node.names)
        for name in names:
            found.statements.setdefault(name, []).append(statement)
    _DEFINITIONS[path] = (stamp, found)
    return found


def _package_of(module: types.ModuleType) -> str:
    """The package a module's relative imports start from (its spec's parent: right for ``python -m`` too)."""
    spec = getattr(module, "__spec__", None)
    if spec is not None and spec.parent is not None:
        return str(spec.parent)
    return module.__name__ if getattr(module, "__path__", None) else module.__name__.rpartition(".")[0]


def _source_module(statement: ast.ImportFrom, module: types.ModuleType) -> types.ModuleType | None:
    """The module a ``from ... import`` of ``module`` reads, if it is loaded (None for one that is not)."""
    try:
        name = (
            importlib.util.resolve_name("." * statement.level + (statement.module or ""), _package_of(module))
            if statement.level
            else statement.module
        )
    except (ImportError, ValueError):
        return None
    return sys.modules.get(name or "")


class _Walk:
    """One fingerprint's traversal: project functions and classes to hash, constants to hash, what was seen."""

    def __init__(self, package: str, h: Any, files: set[str]) -> None:
        self.package, self.h, self.files = package, h, files
        self.objects: list[Any] = []
        self.constants: list[tuple[types.ModuleType, str]] = []
        self.seen_constants: set[tuple[str, str]] = set()

    def follow(self, chain: list[str], module: types.ModuleType | None, namespace: dict[str, Any]) -> None:
        """Queue the project function or class ``chain`` reaches, or the project constant it names: any other
        value a module of the package binds by a statement (a number, a table, ``numba.njit(...)``)."""
        owner = module
        for step, target in zip(chain, _resolve(chain, namespace)):
            if _project_object(target, self.package):
                self.objects.append(target)
            elif isinstance(target, types.ModuleType):
                owner = target
                continue
            elif owner is not None and _top_package(owner.__name__) == self.package:
                self.constants.append((owner, step))
            break

    def constant(self, module: types.ModuleType, name: str) -> None:
        """Hash the statements that define ``module.name``; a name imported from (or star-imported from) a
        module of the package is looked up there, and the names the statements use are followed."""
        path = getattr(module, "__file__", None)
        if not path or not path.endswith(".py") or (module.__name__, name) in self.seen_constants:
            return
        self.seen_constants.add((module.__name__, name))
        self.files.add(path)
        definitions = _definitions(path)
        statements = definitions.statements.get(name, [])
        imports = [node for statement in statements for node in ast.walk(statement) if isinstance(node, ast.ImportFrom)]
        if not statements:
            imports = definitions.star_imports
        for node in imports:
            origin = _source_module(node, module)
            if origin is None or _top_package(origin.__name__) != self.package:
                continue
            for alias in node.names:
                if alias.name == "*" or (alias.asname or alias.name) == name:
                    self.constants.append((origin, name if alias.name == "*" else alias.name))
        namespace = vars(module)
        for statement in statements:
            if isinstance(statement, ast.ImportFrom):
                continue
            text = ast.dump(statement, annotate_fields=False, include_attributes=False)
            self.h.update(f"constant {module.__name__}.{name}\0{text}\0".encode())
            for chain in _referenced_names(statement):
                self.follow(chain, module, namespace)


def _fingerprint(fn: Callable[..., Any], extra: tuple[Any, ...]) -> tuple[str, set[str]]:
    package = _top_package(fn.__module__)
    files: set[str] = set()
    h = xxhash.xxh3_128()
    seen: set[int] = set()
    lazily_imported: set[str] = set()
    walk = _Walk(package, h, files)
    walk.objects.extend([fn, *extra])
    while walk.objects or walk.constants:
        if not walk.objects:
            walk.constant(*walk.constants.pop())
            continue
        obj = _plain(walk.objects.pop())
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        parsed = _normalised_source(obj)
        if parsed is None:
            h.update(f"<unavailable {getattr(obj, '__qualname__', obj)!r}>".encode())
            continue
        text, tree = parsed
        h.update(f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', '')}\0{text}\0".encode())
        module = sys.modules.get(getattr(obj, "__module__", ""), None)
        source_file = getattr(module, "__file__", None)
        if source_file:
            files.add(source_file)
        namespace = dict(vars(module)) if module is not None else {}
        if isinstance(obj, types.FunctionType) and obj.__closure__:
            for name, cell in zip(obj.__code__.co_freevars, obj.__closure__):
                try:
                    namespace[name] = cell.cell_contents
                except ValueError:  # a cell not yet filled
                    pass
        for chain in _referenced_names(tree):
            walk.follow(chain, module, namespace)
        if module is not None:
            lazily_imported.update(_imported_modules(tree, _package_of(module), package, local_only=True))
    # sorted: the digest must not depend on the order in which functions were visited
    module_hash = xxhash.xxh3_128()
    _module_fingerprints(sorted(lazily_imported), package, module_hash, files, set())
    h.update(module_hash.hexdigest().encode())
    return h.hexdigest(), files
