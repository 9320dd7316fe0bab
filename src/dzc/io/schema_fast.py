"""A proof that a manifest satisfies its JSON Schema, without importing jsonschema (~0.1 s of start-up).

:func:`verdict` knows the keywords the manifest schema uses, with jsonschema's meaning (draft 2020-12,
TOML datetimes counting as strings as in :mod:`dzc.io.schema`). It answers True (valid), False (invalid)
or None (not sure: a keyword or a value it does not decide); only True is used, as a shortcut for a
valid manifest; anything else goes to jsonschema, which finds and words the error.
"""

from __future__ import annotations

import datetime as _dt
import math

_ANNOTATIONS = {"$id", "$schema", "title", "description"}
_HANDLED = _ANNOTATIONS | {"type", "enum", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minLength",
                           "maxLength", "minItems", "maxItems", "items", "properties", "required",
                           "additionalProperties", "oneOf"}
_BOUNDS = {"minimum": lambda v, b: v >= b, "maximum": lambda v, b: v <= b,
           "exclusiveMinimum": lambda v, b: v > b, "exclusiveMaximum": lambda v, b: v < b}


def _is_type(value, name: str) -> bool | None:
    number = type(value) in (int, float)
    checks = {"string": isinstance(value, (str, _dt.datetime, _dt.date, _dt.time)),
              "integer": type(value) is int or (type(value) is float and value.is_integer()),
              "number": number, "object": type(value) is dict, "array": type(value) is list,
              "boolean": type(value) is bool, "null": value is None}
    return checks.get(name)


def _all(results) -> bool | None:
    """True if all are True, False if one is False, else None."""
    out: bool | None = True
    for r in results:
        if r is False:
            return False
        if r is None:
            out = None
    return out


def _scalar_keywords(schema: dict, value) -> bool | None:
    names = schema.get("type")
    if names is not None:
        kinds = [_is_type(value, n) for n in ([names] if isinstance(names, str) else names)]
        if None in kinds:
            return None
        if not any(kinds):
            return False
    if "enum" in schema:
        if type(value) not in (str, int) or any(type(e) not in (str, int) for e in schema["enum"]):
            return None  # 1.0 == 1, True != 1: left to jsonschema
        if value not in schema["enum"]:
            return False
    if type(value) in (int, float):
        if type(value) is float and not math.isfinite(value):
            return None
        for key, ok in _BOUNDS.items():
            if key in schema and not ok(value, schema[key]):
                return False
    if ("minLength" in schema or "maxLength" in schema) and _is_type(value, "string"):
        if type(value) is not str:
            return None
        if not schema.get("minLength", 0) <= len(value) <= schema.get("maxLength", math.inf):
            return False
    return True


def verdict(schema: dict, value) -> bool | None:
    """Whether ``value`` satisfies ``schema``: True, False, or None when not sure."""
    if not isinstance(schema, dict) or not set(schema) <= _HANDLED:
        return None
    checks = [_scalar_keywords(schema, value)]
    if type(value) is list:
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf):
            return False
        if "items" in schema:
            checks += [verdict(schema["items"], v) for v in value]
    if type(value) is dict:
        props = schema.get("properties", {})
        if any(k not in value for k in schema.get("required", ())):
            return False
        extra = schema.get("additionalProperties", True)
        if extra is False and any(k not in props for k in value):
            return False
        if extra is not True and extra is not False:
            return None
        checks += [verdict(props[k], v) for k, v in value.items() if k in props]
    if "oneOf" in schema:
        each = [verdict(s, value) for s in schema["oneOf"]]
        checks.append(None if None in each else each.count(True) == 1)
    return _all(checks)
