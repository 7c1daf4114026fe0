"""The JSON Schema subset the recorder writes, and values checked against it.

:func:`check_structure` covers exactly the keywords ``sims.recording.json_schema`` emits
and fails loudly on any other, so a schema that grows a keyword a viewer might not
understand is caught here first; :func:`validate` checks a value with the ``jsonschema``
package (a test dependency).
"""

from __future__ import annotations

from typing import Any

import jsonschema

ANNOTATIONS = {"$schema", "title", "description", "default"}
KEYWORDS = {"type", "properties", "required", "additionalProperties", "items", "minItems", "maxItems", "enum",
            "const", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "anyOf", "propertyNames",
            "minLength", "maxLength", "pattern"}


class Invalid(AssertionError):
    pass


def check_structure(schema: Any, where: str = "$") -> None:
    """Every node uses known keywords only, no $ref remains, every property has one type."""
    if not isinstance(schema, dict):
        raise Invalid(f"{where}: a schema must be an object")
    unknown = set(schema) - KEYWORDS - ANNOTATIONS
    if unknown:
        raise Invalid(f"{where}: unexpected keywords {sorted(unknown)}")
    for name, sub in schema.get("properties", {}).items():
        if not isinstance(sub.get("type"), str):
            raise Invalid(f"{where}.{name}: a property needs a single 'type' for viewers")
        check_structure(sub, f"{where}.{name}")
    for key in ("items", "propertyNames"):
        if isinstance(schema.get(key), dict):
            check_structure(schema[key], f"{where}[{key}]")
    if isinstance(schema.get("additionalProperties"), dict):
        check_structure(schema["additionalProperties"], f"{where}[*]")
    for k, sub in enumerate(schema.get("anyOf", [])):
        check_structure(sub, f"{where}|{k}")


def validate(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """``value`` against ``schema`` by the ``jsonschema`` package (the draft the schema
    names); the first error as :class:`Invalid`."""
    cls = jsonschema.validators.validator_for(schema)
    error = jsonschema.exceptions.best_match(cls(schema).iter_errors(value))
    if error is not None:
        raise Invalid(f"{where}{'.' if error.path else ''}{'.'.join(map(str, error.path))}: {error.message}")
