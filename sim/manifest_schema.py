"""The JSON Schema of an exported policy's manifest (manifest.schema.json, shipped inside the package and read through
importlib.resources) and the small validator that checks a manifest against it.

The validator covers the subset of JSON Schema (draft 2020-12) the schema uses: type, properties, required,
additionalProperties, items, enum, const, minimum, exclusiveMinimum, maximum, minItems, maxItems, minLength,
pattern, $ref to #/$defs/... . Anything else in the schema is refused when the schema is read, so the schema cannot
silently say more than is checked. Errors name the path of the offending value (files.leader.sha256)."""

from __future__ import annotations

import json
import re
from functools import lru_cache
from importlib import resources
from typing import Any

SCHEMA_FILE = "manifest.schema.json"
KNOWN_KEYWORDS = {"$schema", "$id", "$defs", "$ref", "$comment", "title", "description", "examples", "type",
                  "properties", "required", "additionalProperties", "items", "enum", "const", "minimum",
                  "exclusiveMinimum", "maximum", "minItems", "maxItems", "minLength", "pattern"}
TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


class SchemaError(ValueError):
    """A value the schema refuses; the message starts with the path of the value."""


@lru_cache(maxsize=1)
def manifest_schema() -> dict:
    """The manifest schema as shipped with this build."""
    schema = json.loads(resources.files("sim").joinpath(SCHEMA_FILE).read_text())
    _check_keywords(schema, "#")
    return schema


def _check_keywords(node: Any, where: str) -> None:
    if isinstance(node, dict):
        unknown = set(node) - KNOWN_KEYWORDS
        if unknown:
            raise ValueError(f"{SCHEMA_FILE} {where}: keywords {sorted(unknown)} are not checked by this validator")
        for key in ("properties", "$defs"):
            for name, sub in node.get(key, {}).items():
                _check_keywords(sub, f"{where}/{key}/{name}")
        for key in ("items", "additionalProperties"):
            if isinstance(node.get(key), dict):
                _check_keywords(node[key], f"{where}/{key}")


def _is_type(value: Any, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, TYPES[name])


def _name(path: str) -> str:
    return path or "(the manifest)"


def validate(value: Any, schema: dict | None = None, path: str = "", root: dict | None = None) -> None:
    """Raise SchemaError at the first value `schema` (default: the manifest schema) refuses."""
    root = root or manifest_schema()
    schema = root if schema is None else schema
    if "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/$defs/"):
            raise ValueError(f"{SCHEMA_FILE}: only #/$defs/ references are supported, got {ref!r}")
        schema = root["$defs"][ref[len("#/$defs/"):]]
    where = _name(path)
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(value, t) for t in types):
            raise SchemaError(f"{where}: {value!r:.60} is not of type {' or '.join(types)}")
    if "const" in schema and value != schema["const"]:
        raise SchemaError(f"{where}: {value!r:.60} must be {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        raise SchemaError(f"{where}: {value!r:.60} must be one of {schema['enum']}")
    if _is_type(value, "number"):
        if "minimum" in schema and value < schema["minimum"]:
            raise SchemaError(f"{where}: {value} is below the minimum {schema['minimum']}")
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            raise SchemaError(f"{where}: {value} must be greater than {schema['exclusiveMinimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            raise SchemaError(f"{where}: {value} is above the maximum {schema['maximum']}")
    if isinstance(value, str):
        if len(value) < schema.get("minLength", 0):
            raise SchemaError(f"{where}: {value!r} is shorter than {schema['minLength']} characters")
        if "pattern" in schema and not re.search(schema["pattern"], value):
            raise SchemaError(f"{where}: {value!r:.80} does not match the pattern {schema['pattern']}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0):
            raise SchemaError(f"{where}: {len(value)} items, at least {schema['minItems']} expected")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            raise SchemaError(f"{where}: {len(value)} items, at most {schema['maxItems']} expected")
        if isinstance(schema.get("items"), dict):
            for k, item in enumerate(value):
                validate(item, schema["items"], f"{path}[{k}]", root)
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                raise SchemaError(f"{_name(path)}: the field '{key}' is missing")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            sub = f"{path}.{key}" if path else key
            if key in props:
                validate(item, props[key], sub, root)
            elif extra is False:
                raise SchemaError(f"{sub}: not a field of this manifest version")
            elif isinstance(extra, dict):
                validate(item, extra, sub, root)
