"""YAML that a hostile file cannot turn into a bomb: data only, bounded, unambiguous.

:func:`safe_load` reads YAML with PyYAML's safe loader (tags that construct
objects are refused) and also refuses what the safe loader lets through:
aliases that expand a small file into an exponential value ("billion
laughs"), nesting deep enough to exhaust the interpreter's stack, and
duplicate keys in a mapping, which YAML resolves silently by keeping the
last. Problems are :class:`YamlProblem` (a ``ValueError``) with the line.
"""

from __future__ import annotations

from typing import Any

import yaml

__all__ = ["MAX_VALUES", "YamlProblem", "safe_load"]

MAX_VALUES = 1_000_000  # scalars and collections in the value as if every alias were written out
MAX_CHARACTERS = 10_000_000  # characters of its scalars, likewise: one long string repeated is a bomb too
MAX_DEPTH = 200


class YamlProblem(ValueError):
    """What is wrong with a YAML text; ``line`` is 1-based, or None."""

    def __init__(self, message: str, line: int | None = None) -> None:
        self.message = message
        self.line = line
        super().__init__(f"{message} (line {line})" if line else message)


def _line(node: yaml.Node | None) -> int | None:
    mark = getattr(node, "start_mark", None)
    return mark.line + 1 if mark is not None else None


class _Loader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML ships no types
    def construct_document(self, node: yaml.Node) -> Any:
        _check_size(node)
        return super().construct_document(node)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: the safe loader's own error follows
                break
            if duplicate:
                raise YamlProblem(f"duplicate key {key!r:.80}: a mapping must name each key once", _line(key_node))
            seen.add(key)
        return dict(super().construct_mapping(node, deep=deep))


def _check_size(root: yaml.Node) -> None:
    """Refuse a document that expands beyond :data:`MAX_VALUES` values or :data:`MAX_CHARACTERS`
    characters, or nests beyond :data:`MAX_DEPTH`."""
    sizes: dict[int, tuple[int, int]] = {}  # node -> (values, characters) once expanded
    # iterative post-order walk: shared (aliased) nodes are measured once, their size counted each time used
    stack: list[tuple[yaml.Node, int, bool]] = [(root, 1, False)]
    while stack:
        node, depth, expanded = stack.pop()
        if depth > MAX_DEPTH:
            raise YamlProblem(f"the value nests deeper than {MAX_DEPTH} levels", _line(node))
        if id(node) in sizes:
            continue
        children = _children(node)
        if not expanded and children:
            stack.append((node, depth, True))
            stack.extend((child, depth + 1, False) for child in children if id(child) not in sizes)
            continue
        values = 1 + sum(sizes.get(id(child), (1, 0))[0] for child in children)
        characters = sum(sizes.get(id(child), (1, 0))[1] for child in children) if children else len(str(node.value))
        if values > MAX_VALUES or characters > MAX_CHARACTERS:
            raise YamlProblem(
                f"the value expands to more than {MAX_VALUES:,} values or {MAX_CHARACTERS:,} characters through "
                "YAML aliases (&anchor/*alias); write it out instead",
                _line(node),
            )
        sizes[id(node)] = (values, characters)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []


def safe_load(text: str) -> Any:
    """The data of a YAML (or JSON) text, or :class:`YamlProblem`."""
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - the loader is a SafeLoader
    except YamlProblem:
        raise
    except yaml.constructor.ConstructorError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise YamlProblem(f"YAML tags that construct objects are not allowed: {exc.problem}", mark.line + 1 if mark else None) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise YamlProblem(f"invalid YAML{where}: {getattr(exc, 'problem', None) or exc}") from None
    except RecursionError:
        raise YamlProblem(f"the value nests too deeply (more than {MAX_DEPTH} levels)") from None
