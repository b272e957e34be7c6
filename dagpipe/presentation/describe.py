"""Describing stages for people (``dagpipe stages``) and editors (``dagpipe schema``)."""

from __future__ import annotations

from typing import Any

from pydantic.fields import FieldInfo

from dagpipe.model.primitives import Stage, file_fields
from dagpipe.model.registry import registry
from dagpipe.model.units import Scaled, scaled_fields
from dagpipe.tables import markdown_cell

__all__ = ["describe_stages", "graph_schema"]


def _bounds(info: FieldInfo) -> str:
    parts = []
    for meta in info.metadata:
        for attr, symbol in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            value = getattr(meta, attr, None)
            if value is not None:
                parts.append(f"{symbol} {value}")
    return ", ".join(parts)


def _type_label(info: FieldInfo) -> str:
    annotation = info.annotation
    text = getattr(annotation, "__name__", None) if isinstance(annotation, type) else None
    return text or str(annotation).replace("typing.", "")


def _unit_label(spec: Scaled) -> str:
    return f" (reference {spec.unit}{'²' if spec.power == 2 else ''}; '{spec.unit}' after a value: this data's own)"


def describe_stage(stage: Stage) -> dict[str, Any]:
    files = set(file_fields(stage.config))
    units = scaled_fields(stage.config)
    return {
        "name": stage.name,
        "summary": stage.summary,
        "doc": stage.doc,
        "module": stage.module,
        "inputs": [{"name": p.name, "type": p.type_label, "pinned": p.pinned} for p in stage.inputs.values()],
        "outputs": [{"name": p.name, "type": p.type_label} for p in stage.outputs.values()],
        "config": [
            {
                "name": name,
                "type": _type_label(info) + (" (file)" if name in files else "") + (_unit_label(units[name]) if name in units else ""),
                "default": None if info.is_required() else info.get_default(call_default_factory=True),
                "required": info.is_required(),
                "bounds": _bounds(info),
                "description": info.description or "",
            }
            for name, info in stage.config.model_fields.items()
        ],
    }


def describe_stages() -> list[dict[str, Any]]:
    return [describe_stage(s) for _, s in sorted(registry().items())]


def graph_schema() -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of graph files, with each stage's config schema."""
    stages = registry()
    defs: dict[str, Any] = {}
    branches = []
    for name, stage in sorted(stages.items()):
        schema = stage.config.model_json_schema(ref_template="#/$defs/{model}")
        defs.update(schema.pop("$defs", {}))
        for field, spec in scaled_fields(stage.config).items():  # a value pinned in the data's own unit: "8px"
            pinned: dict[str, Any] = {"type": "string", "pattern": rf"^\s*[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?\s*{spec.unit}\s*$"}
            declared = schema["properties"][field]
            if declared.get("type") == "array" or any(o.get("type") == "array" for o in declared.get("anyOf", [])):
                pinned = {"type": "array", "items": pinned}
            schema["properties"][field] = {"anyOf": [declared, pinned], "description": declared.get("description", "")}
        schema["additionalProperties"] = False
        branches.append(
            {
                "if": {"properties": {"stage": {"const": name}}, "required": ["stage"]},
                "then": {
                    "properties": {
                        "config": schema,
                        "inputs": {
                            "type": "object",
                            "propertyNames": {"enum": list(stage.inputs)},
                            "additionalProperties": {"type": "string"},
                        },
                        "previous": {
                            "type": "object",
                            "propertyNames": {"enum": [p for p, spec in stage.inputs.items() if spec.optional]},
                            "additionalProperties": {"type": "string"},
                        },
                    }
                },
            }
        )
    node = {
        "type": "object",
        "additionalProperties": False,
        "properties": {
            "stage": {"enum": sorted(stages)},
            "config": {"type": "object"},
            "inputs": {"type": "object", "additionalProperties": {"type": "string", "pattern": r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)?$"}},
            "previous": {"type": "object", "additionalProperties": {"type": "string", "pattern": r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)?$"}},
            "after": {"type": "string"},
        },
        "allOf": branches,
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "dagpipe graph file",
        "type": "object",
        "additionalProperties": False,
        "properties": {
            "name": {"type": "string"},
            "description": {"type": "string"},
            "extends": {"type": "string"},
            "nodes": {"type": "object", "propertyNames": {"pattern": r"^[A-Za-z_]\w*$"}, "additionalProperties": node},
            "drop": {"type": "array", "items": {"type": "string"}},
            "outputs": {"type": "array", "items": {"type": "string"}},
            "metrics": {"type": "string", "description": "the node whose output summarises a run (default: the node called 'metrics')"},
        },
        "$defs": defs,
    }


def stages_markdown(described: list[dict[str, Any]] | None = None) -> str:
    """The reference page of every registered stage (:func:`describe_stages`): ports, config fields with
    their types, defaults and bounds, and the docstring, as Markdown."""
    lines = [
        "# Stages",
        "",
        "Every stage of the registry, generated from the code when the site is built (`dagpipe stages` prints the",
        "same). A field's type says when its value is in *reference pixels*, scaled with the frame's width.",
        "",
    ]
    for info in described if described is not None else describe_stages():
        lines += [f"## `{info['name']}`", "", f"`{info['module']}`", ""]
        ports = [("input", p) for p in info["inputs"]] + [("output", p) for p in info["outputs"]]
        lines += [
            "| port | name | type |",
            "|---|---|---|",
            *(f"| {kind} | `{p['name']}` | `{markdown_cell(p['type'])}`{' (pinned)' if p.get('pinned') else ''} |" for kind, p in ports),
            "",
        ]
        if info["config"]:
            lines += ["| field | type | default | bounds | description |", "|---|---|---|---|---|"]
            for f in info["config"]:
                default = "*required*" if f["required"] else f"`{markdown_cell(repr(f['default']))}`"
                lines.append(
                    f"| `{f['name']}` | `{markdown_cell(f['type'])}` | {default} | {markdown_cell(f['bounds'])} | {markdown_cell(f['description'])} |"
                )
            lines.append("")
        if info["doc"]:
            lines += ["```text", info["doc"].strip("\n"), "```", ""]
    return "\n".join(lines)
