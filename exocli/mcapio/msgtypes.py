"""msgspec decoders made from exo's JSON schemas: decode and check a message in one C pass.

:func:`typed_decoder` turns a channel's JSON schema (``exocli/schemas``) into a
``msgspec.json.Decoder`` of a ``TypedDict`` type: it returns the message as the ``dict``
:func:`json.loads` gives, and refuses every message whose known fields break the schema
or hold a non-finite number. The validation on read (:mod:`exocli.mcapio.validation`)
decodes each message with it; a message it refuses goes to the precise path
(``json.loads``, ``fastjsonschema``, the finite-number search), which names the field, so
the messages stay the same. It may therefore refuse more than the schema does, never less:

* ``number`` is ``int | float`` (JSON ``1`` stays the int 1, as :func:`json.loads` gives
  it); ``integer`` is ``int``, which also refuses ``1.0`` (the precise path decides it);
* msgspec refuses ``NaN``/``Infinity`` and a float beyond the float range (``1e999``), and
  every integer is bounded to 64 bits, so each number it accepts is finite;
* a field not in ``required`` is ``NotRequired`` (absent stays absent); ``enum`` is a
  ``Literal``; ``minimum``/``maximum``/``exclusiveMinimum``/``minItems`` are
  ``msgspec.Meta`` constraints.

What a ``TypedDict`` decoder does not see is a field the schema does not list: it drops
it. :attr:`TypedDecoder.members` counts the object members the decoded value holds; the
bytes hold one ``:`` per member plus those inside strings, so ``data.count(b":") ==
members(msg)`` proves that nothing was dropped (no unknown field, no repeated key) and the
value equals ``json.loads(data)``. Any other count goes to the precise path.

A schema keyword outside this list makes :func:`typed_decoder` return None: that channel
is checked by the precise path alone (slower, never wrong).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal, NotRequired, TypedDict

import msgspec

from exocli.mcapio.registry import load_schema

#: Keywords with no effect on which values a schema accepts.
_ANNOTATIONS = frozenset({"$schema", "title", "description", "x-exo-version"})
#: The keywords :func:`_type_of` translates, per JSON type. ``additionalProperties`` needs
#: no translation: an unknown field, allowed or not, goes to the precise path (member count).
_NUMBER_KEYS = frozenset({"type", "minimum", "maximum", "exclusiveMinimum", "enum"})
_OBJECT_KEYS = frozenset({"type", "properties", "required", "additionalProperties"})
_ARRAY_KEYS = frozenset({"type", "items", "minItems"})
_SCALAR_KEYS = frozenset({"type", "enum"})
#: Integers beyond 64 bits go to the precise path (which calls one beyond the float range
#: non-finite).
_INT_MIN, _INT_MAX = -(2**63), 2**63 - 1

#: The decode without a type (equal to :func:`json.loads` wherever msgspec accepts the
#: bytes): what ``read_mcap(validate=False)`` uses, the typed decode less its checks.
plain_decode = msgspec.json.Decoder().decode


class Unsupported(Exception):
    """A schema construct with no exact msgspec translation (internal to this module)."""


@dataclass(frozen=True)
class TypedDecoder:
    """The typed decoder of one schema.

    Attributes
    ----------
    decode : callable
        ``decode(data: bytes) -> dict``: the message, or a :class:`ValueError`
        (:class:`msgspec.DecodeError`, :class:`msgspec.ValidationError`, a
        :class:`UnicodeDecodeError` for a string that is not UTF-8) or a
        :class:`RecursionError` (absurd nesting) for a message it refuses.
    members : str
        A Python expression of ``msg`` (the decoded value): how many object members it
        holds (``"len(msg)"`` for a flat message).
    """

    decode: Callable[[bytes], Any]
    members: str


def _number(schema: dict[str, Any], integer: bool) -> Any:
    bounds = {k: schema[k] for k in ("minimum", "exclusiveMinimum", "maximum") if k in schema}
    for k, v in bounds.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise Unsupported(f"{k} {v!r}")
    if "minimum" in bounds and "exclusiveMinimum" in bounds:
        raise Unsupported("both minimum and exclusiveMinimum")
    # an integer >= x is >= ceil(x), > x is >= floor(x) + 1, <= x is <= floor(x)
    lo = _INT_MIN
    if "minimum" in bounds:
        lo = max(lo, math.ceil(bounds["minimum"]))
    if "exclusiveMinimum" in bounds:
        lo = max(lo, math.floor(bounds["exclusiveMinimum"]) + 1)
    hi = min(_INT_MAX, math.floor(bounds["maximum"])) if "maximum" in bounds else _INT_MAX
    int_t = Annotated[int, msgspec.Meta(ge=lo, le=hi)]
    if integer:
        return int_t
    meta = {{"minimum": "ge", "exclusiveMinimum": "gt", "maximum": "le"}[k]: v
            for k, v in bounds.items()}
    float_t = Annotated[float, msgspec.Meta(**meta)] if meta else float
    return int_t | float_t


def _types(schema: dict[str, Any]) -> list[Any]:
    t = schema.get("type")
    types = [t] if isinstance(t, str) else t
    if not isinstance(types, list) or not types:
        raise Unsupported("no type")
    return types


def _type_of(schema: Any, name: str) -> Any:
    """The msgspec type that accepts what ``schema`` accepts (or less); ``name`` names the
    TypedDicts made for objects."""
    if not isinstance(schema, dict):
        raise Unsupported("a schema that is not an object")
    keys = set(schema) - _ANNOTATIONS
    types = _types(schema)
    if len(types) > 1:  # a union of simple types, as ["string", "null"]
        if keys != {"type"} or not set(types) <= {"string", "boolean", "null", "number",
                                                   "integer"} or len(set(types)) < len(types) \
                or {"number", "integer"} <= set(types):
            raise Unsupported(f"the union {types}")
        out: Any = None
        for one in types:
            sub = _type_of({"type": one}, name)
            out = sub if out is None else out | sub
        return out
    (t,) = types
    if "enum" in schema:
        values = schema["enum"]
        if keys - _SCALAR_KEYS or not isinstance(values, list) or not values:
            raise Unsupported("enum")
        want = {"string": str, "integer": int}.get(t)
        if want is None or any(type(v) is not want for v in values):
            raise Unsupported(f"an enum of type {t}")
        return Literal[tuple(values)]
    if t in ("number", "integer"):
        if keys - _NUMBER_KEYS:
            raise Unsupported(f"{sorted(keys - _NUMBER_KEYS)}")
        return _number(schema, t == "integer")
    if t in ("string", "boolean", "null"):
        if keys - {"type"}:
            raise Unsupported(f"{sorted(keys - {'type'})}")
        return {"string": str, "boolean": bool, "null": None}[t]
    if t == "array":
        if keys - _ARRAY_KEYS or "items" not in schema:
            raise Unsupported("array")
        item = _type_of(schema["items"], name + "Item")
        n = schema.get("minItems")
        if n is None:
            return list[item]  # type: ignore[valid-type]
        if type(n) is not int:
            raise Unsupported(f"minItems {n!r}")
        return Annotated[list[item], msgspec.Meta(min_length=n)]  # type: ignore[valid-type]
    if t == "object":
        if keys - _OBJECT_KEYS or schema.get("additionalProperties", True) not in (True,
                                                                                   False):
            raise Unsupported("object")
        props = schema.get("properties", {})
        required = schema.get("required", [])
        if not isinstance(props, dict) or not isinstance(required, list) \
                or any(not isinstance(r, str) or r not in props for r in required):
            raise Unsupported("required names a field without properties")
        fields = {k: _type_of(sub, name + "_" + k) for k, sub in props.items()}
        make_typeddict: Any = TypedDict  # its functional form, with a name made at run time
        return make_typeddict(name, {k: v if k in required else NotRequired[v]
                                     for k, v in fields.items()})
    raise Unsupported(f"type {t!r}")


def _members(schema: dict[str, Any], var: str) -> str:
    """Python expression: the object members in ``var``, a value of the object ``schema``
    as the TypedDict decoder gives it. Nested objects are counted where they are required
    (an object field, or an array of objects); anything deeper is refused."""
    terms = [f"len({var})"]
    required = set(schema.get("required", ()))
    for k, sub in schema.get("properties", {}).items():
        types = set(_types(sub))
        here = f"{var}[{k!r}]"
        if "object" in types:
            if types != {"object"} or k not in required:
                raise Unsupported(f"an optional object {k!r}")
            terms.append(_members(sub, here))
        elif "array" in types:
            items = sub["items"]
            inner = set(_types(items))
            if "array" in inner or ("object" in inner and (inner != {"object"}
                                                           or k not in required)):
                raise Unsupported(f"nested arrays or optional objects in {k!r}")
            if "object" in inner:
                if _members(items, "x") != "len(x)":
                    raise Unsupported(f"objects nested in the items of {k!r}")
                terms.append(f"sum(map(len, {here}))")
    return " + ".join(terms)


@cache
def typed_decoder(schema_name: str) -> TypedDecoder | None:
    """The msgspec decoder that decodes and checks a message of ``schema_name`` in one pass.

    Parameters
    ----------
    schema_name : str
        A registered schema (``"exo.JointState"``).

    Returns
    -------
    TypedDecoder or None
        None when the schema is not an object or uses a construct this module does not
        translate.
    """
    schema = load_schema(schema_name)
    try:
        if _types(schema) != ["object"]:
            raise Unsupported("a message that is not an object")
        typ = _type_of(schema, schema_name.replace(".", "_").replace("/", "_"))
        members = _members(schema, "msg")
        return TypedDecoder(msgspec.json.Decoder(typ).decode, members)
    except (Unsupported, TypeError):  # TypeError: a type msgspec cannot decode into
        return None
