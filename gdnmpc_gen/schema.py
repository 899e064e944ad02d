"""JSON Schema (draft 2020-12) of a spec, generated from the loader's key table.

Every property comes from `spec.KEYS` (kind, required, default, range, choices, doc) and
every name rule from the constants `spec._check_name` uses, so the schema and the loader
cannot drift: a key the loader accepts is in the schema and the schema knows no other.
The schema checks what a JSON Schema can: key names, required keys, types, integer
ranges, choices, the name rules and the characters of an expression. What needs the
whole spec (list lengths n and m, matrix definiteness, names resolving, f affine in u,
the order of definitions) is checked by `gdnmpc-gen check`, which stays the authority.

Editors: a spec whose first line is `# yaml-language-server: $schema=<path or URL>` is
validated and completed by the YAML language server (VS Code's YAML extension, and any
editor using it); `gdnmpc-gen init` writes that line.
"""

from __future__ import annotations

import json
from typing import Any

from . import __version__, expr, settings, spec

DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: The file name `gdnmpc-gen init` points its modeline at (next to the spec).
DEFAULT_FILE = "gdnmpc-spec.schema.json"

# The characters of an expression (expr._tokens): numbers, names, operators, whitespace.
_EXPR_PATTERN = r"^[\s]*[0-9A-Za-z_.+\-(][0-9A-Za-z_.+\-*/(),\s]*$"


def _defs() -> dict[str, Any]:
    reserved = sorted(spec.C_KEYWORDS | spec.C_MACROS | spec.PY_KEYWORDS | expr.RESERVED)
    spec_reserved = sorted(spec.C_KEYWORDS | spec.C_MACROS | spec.PY_KEYWORDS
                           | {"numpy", "casadi", "sympy"})
    text = {"type": "string", "minLength": 1, "maxLength": expr.MAX_CHARS,
            "pattern": _EXPR_PATTERN,
            "description": "an expression: numbers, names, + - * / ** ( ) and "
                           + " ".join(expr.FUNCTIONS) + ", pi"}
    return {
        "expression_text": text,
        "expression": {"anyOf": [{"type": "number"}, {"$ref": "#/$defs/expression_text"}]},
        "constant": {"anyOf": [{"type": "number"}, {"$ref": "#/$defs/expression_text"}],
                     "description": "a number or an expression of parameters and pi"},
        "positive": {"anyOf": [{"type": "number", "exclusiveMinimum": 0},
                               {"$ref": "#/$defs/expression_text"}],
                     "description": "a number > 0 (or a constant expression)"},
        "nonnegative": {"anyOf": [{"type": "number", "minimum": 0},
                                  {"$ref": "#/$defs/expression_text"}],
                        "description": "a number >= 0 (or a constant expression)"},
        "name": {"type": "string", "pattern": r"^[A-Za-z_][A-Za-z0-9_]*$",
                 "maxLength": spec.MAX_NAME_CHARS, "not": {"enum": reserved},
                 "description": "an ASCII identifier, not a C or Python keyword, a standard "
                                "C macro, pi or a function name"},
        "spec_name": {"type": "string", "pattern": r"^[a-z][a-z0-9_]*$",
                      "maxLength": spec.MAX_SPEC_NAME_CHARS, "not": {"enum": spec_reserved}},
    }


def _kind(key: spec.Key) -> dict[str, Any]:
    k = key.kind
    if k == "spec_name":
        return {"$ref": "#/$defs/spec_name"}
    if k == "text":
        return {"type": ["string", "null"]}
    if k == "names":
        return {"type": "array", "items": {"$ref": "#/$defs/name"}, "minItems": key.lo,
                "maxItems": key.hi, "uniqueItems": True}
    if k == "constants":
        return {"type": ["object", "null"],
                "propertyNames": {"allOf": [{"$ref": "#/$defs/name"},
                                            {"not": {"const": spec.TIME_NAME}}]},
                "additionalProperties": {"anyOf": [
                    {"$ref": "#/$defs/constant"},
                    {"type": "object", "required": ["value"], "additionalProperties": False,
                     "description": "a runtime parameter: set at run time through "
                                    "set_parameters, starting from value",
                     "properties": {"value": {"$ref": "#/$defs/constant"},
                                    "runtime": {"type": "boolean"}}}]}}
    if k == "expressions":
        return {"type": ["object", "null"], "maxProperties": key.hi,
                "propertyNames": {"allOf": [{"$ref": "#/$defs/name"},
                                            {"not": {"const": spec.TIME_NAME}}]},
                "additionalProperties": {"$ref": "#/$defs/expression"}}
    if k == "section":
        sub = [s for s in spec.KEYS if s.section == key.path]
        out: dict[str, Any] = {"type": "object",
                               "properties": {s.name: _property(s) for s in sub},
                               "additionalProperties": False}
        req = [s.name for s in sub if s.required]
        if req:
            out["required"] = req
        if key.path == "expansion":  # or the word exact (docs/exact.md); the object keywords
            del out["type"]          # apply to a mapping only
            out["anyOf"] = [{"type": "object"}, {"const": "exact"}]
        if key.path == "dynamics":   # the loader's "either f, or F and G" (spec._dynamics)
            out["oneOf"] = [
                {"required": ["f"], "not": {"anyOf": [{"required": ["F"]},
                                                      {"required": ["G"]}]}},
                {"required": ["F", "G"], "not": {"required": ["f"]}}]
        return out
    if k == "expr_list":
        return {"type": "array", "items": {"$ref": "#/$defs/expression"}, "minItems": 1,
                "maxItems": spec.MAX_STATES}
    if k == "expr_rows":
        return {"type": "array", "minItems": 1, "maxItems": spec.MAX_STATES,
                "items": {"type": "array", "items": {"$ref": "#/$defs/expression"},
                          "minItems": 1, "maxItems": spec.MAX_INPUTS}}
    if k == "weight":
        return {"type": "array", "minItems": 1, "maxItems": spec.MAX_STATES, "anyOf": [
            {"items": {"$ref": "#/$defs/constant"}},
            {"items": {"type": "array", "items": {"$ref": "#/$defs/constant"}}}]}
    if k == "const_list":
        return {"type": "array", "items": {"$ref": "#/$defs/constant"}, "minItems": 1,
                "maxItems": spec.MAX_STATES}
    if k == "integer":
        return {"type": "integer", "minimum": key.lo, "maximum": key.hi}
    if k == "positive":
        return {"$ref": "#/$defs/positive"}
    if k == "nonnegative_or_list":
        return {"anyOf": [{"$ref": "#/$defs/nonnegative"},
                          {"type": "array", "items": {"$ref": "#/$defs/nonnegative"},
                           "minItems": 1, "maxItems": spec.MAX_STATES}]}
    if k == "bound_list":
        return {"type": "array", "minItems": 1, "maxItems": spec.MAX_INPUTS,
                "items": {"anyOf": [{"$ref": "#/$defs/constant"}, {"type": "null"},
                                    {"enum": ["inf", "-inf", "+inf"]}]}}
    if k == "boolean":
        return {"type": "boolean"}
    if k == "choice":   # a bare on/off is a YAML 1.1 boolean, which the loader takes
        return {"enum": list(key.choices) + ([True, False] if set(key.choices) == {"on", "off"} else [])}
    if k == "tolerances":
        return {"type": "object", "propertyNames": {"enum": list(key.choices)},
                "additionalProperties": {"$ref": "#/$defs/positive"}}
    raise ValueError(f"key {key.path!r} has kind {k!r}, which schema.py does not know")


def _property(key: spec.Key) -> dict[str, Any]:
    out = {"description": key.doc + (" (required)" if key.required else "")}
    kind = _kind(key)
    if "$ref" in kind:   # draft-07 readers ignore a $ref's siblings: keep the description
        kind = {"allOf": [kind]}
    out.update(kind)
    if key.default is not None and not key.required:
        out["default"] = key.default
    return out


def schema() -> dict[str, Any]:
    """The JSON Schema of a spec, as a dict."""
    top = [k for k in spec.KEYS if not k.section]
    return {
        "$schema": DIALECT,
        "title": "gdnmpc-gen spec",
        "description": f"A gdnmpc-gen {__version__} spec: an input-affine system "
                       "xdot = F(x) + G(x) u, its cost, expansion and controller settings. "
                       "Generated by `gdnmpc-gen schema`; `gdnmpc-gen check` is the "
                       "authority (list lengths, definiteness, names resolving).",
        "type": "object",
        "properties": {k.path: _property(k) for k in top},
        "required": list(spec.REQUIRED_TOP),
        "additionalProperties": False,
        "allOf": rules(),
        "$defs": _defs(),
    }


def rules() -> list[dict[str, Any]]:
    """The settings' rules a JSON Schema can state (settings.Rule), as if/then clauses on
    the whole spec: a newton-only key requires `algorithm: newton`, `shooting: multiple`
    conflicts with a constraints section. The others (relative to series.order, to the
    sample time, to runtime parameters) are in the keys' descriptions; `check` has them all."""
    out = []
    for row in settings.CONTROLLER_SETTINGS:
        for rule in row.rules:
            fact = settings.FACTS[rule.fact].schema
            when = ({"required": ["controller"], "properties": {"controller": {"required": [row.key]}}}
                    if rule.when == "given" else settings.FACTS[rule.when].schema)
            if fact is None or when is None:
                continue
            out.append({"description": f"controller.{row.key}: {settings.describe_rule(rule)}",
                        "if": when, "then": fact if rule.kind == "requires" else {"not": fact}})
    return out


def text() -> str:
    """The schema as JSON text (deterministic: same table, same bytes)."""
    return json.dumps(schema(), indent=2) + "\n"


def modeline(location: str = DEFAULT_FILE) -> str:
    """The first line of a spec that points the YAML language server at the schema."""
    return f"# yaml-language-server: $schema={location}"
