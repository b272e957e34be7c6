"""Code fingerprints: a stage's key changes when its code does, not its comments.

The fingerprint of a function is the digest of its abstract syntax tree with
docstrings removed (so comments, docstrings and formatting do not count),
together with the fingerprints of every function and class of the same
top-level package that it refers to by name, followed transitively. Code
from other packages (numpy, OpenCV, dagpipe itself) is identified by the
package versions recorded in an entry's provenance, not hashed.
"""

from __future__ import annotations

import ast
import inspect
import json
import os
import sys
import textwrap
import types
from pathlib import Path
from typing import Any, Callable, Iterable

import xxhash

__all__ = ["code_fingerprint", "CodeMemo"]

_MEMO: dict[Any, str] = {}


def _top_package(module_name: str) -> str:
    return module_name.split(".")[0]


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Module)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                if isinstance(body[0].value.value, str):
                    node.body = body[1:] or [ast.Pass()]
    return tree


def _normalised_source(obj: Any) -> tuple[str, ast.AST] | None:
    try:
        source = inspect.getsource(obj)
    except (OSError, TypeError):
        return None
    tree = _strip_docstrings(ast.parse(textwrap.dedent(source)))
    return ast.dump(tree, annotate_fields=False, include_attributes=False), tree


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
    found = []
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
    return (
        isinstance(obj, (types.FunctionType, type))
        and isinstance(module, str)
        and _top_package(module) == package
    )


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
        name = "|".join(f"{getattr(o, '__module__', '')}.{getattr(o, '__qualname__', o)}" for o in key)
        memo = self._memo_dir / f"{xxhash.xxh3_128_hexdigest(name.encode())}.json"
        try:
            record = json.loads(memo.read_text())
            if record["name"] == name and all(_file_stamp(f) == stamp for f, stamp in record["files"].items()):
                _MEMO[key] = record["fingerprint"]
                return record["fingerprint"]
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
                tmp = memo.with_name(f".{memo.name}.{os.getpid()}.partial")
                tmp.write_text(json.dumps(record))
                os.replace(tmp, memo)
            except OSError:  # the memo only saves time
                pass
        self._pending.clear()


def _fingerprint(fn: Callable[..., Any], extra: tuple[Any, ...]) -> tuple[str, set[str]]:
    package = _top_package(fn.__module__)
    files: set[str] = set()
    h = xxhash.xxh3_128()
    seen: set[int] = set()
    pending: list[Any] = [fn, *extra]
    while pending:
        obj = _plain(pending.pop())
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
        if getattr(module, "__file__", None):
            files.add(module.__file__)
        namespace = dict(vars(module)) if module is not None else {}
        if isinstance(obj, types.FunctionType) and obj.__closure__:
            for name, cell in zip(obj.__code__.co_freevars, obj.__closure__):
                try:
                    namespace[name] = cell.cell_contents
                except ValueError:  # a cell not yet filled
                    pass
        for chain in _referenced_names(tree):
            for target in _resolve(chain, namespace):
                if _project_object(target, package) and id(target) not in seen:
                    pending.append(target)
    return h.hexdigest(), files
