"""Validation of every message a stage reads: its JSON schema, then what a schema cannot say.

:func:`~exocli.mcapio.reader.read_mcap` hands every message of a registered channel to a
:class:`FileValidator`. A message is checked, in this order, for

1. its channel's JSON schema (``exocli/schemas``), compiled once per process with
   ``fastjsonschema``: required fields, types (``null`` or the string ``"NaN"`` where a
   number belongs), array item types, minimum values, no unknown fields;
2. finite numbers: no NaN or infinity anywhere (JSON ``NaN``, ``Infinity`` or ``1e999``);
3. joints: the same joint names in every message (and the expected joint set, when the
   caller gives one), every per-joint array as long as the joint names (also the joints of
   ``foxglove.JointStates``);
4. order: within one demonstration (repetition, or run of the friction tracking) the time
   ``t`` strictly increases (:func:`order_rule`; the exceptions: safety events may share
   a tick, the reference clock of ``/plan/phase`` never runs backwards);
5. demonstration indices: an integer, and, in a file with a ``/demos`` channel, one that
   has a ``/demos`` record (checked when the whole file is read).

Every violation is a :class:`~exocli.errors.MessageError`: one line naming the file, the
channel, the message index (counted from 1 within its channel) and the field. A validator
either raises the first one (``collect=False``, every stage) or collects them all
(``collect=True``, ``exo inspect --check``).

Two paths do these checks with the same outcome. The reader hands each message's bytes to
:meth:`FileValidator.decoder`, whose fast path decodes and checks 1-2 in one C pass
(msgspec, :mod:`exocli.mcapio.msgtypes`) and 3-4 in code compiled per channel
(:func:`_fast_path_source`); a message it does not pass takes the precise path
(:func:`json.loads`, then :meth:`FileValidator.check`: 1 with ``fastjsonschema``, which
names the field, and so on), which finds and words every problem.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from operator import itemgetter
from pathlib import Path
from typing import Any, Protocol

import fastjsonschema

from exocli.errors import DataError, ExoError, MessageError
from exocli.mcapio.msgtypes import typed_decoder
from exocli.mcapio.registry import CHANNELS, ChannelSpec, load_schema

#: How the file or the schema can be repaired, appended to a schema violation.
FIX_HINT = "re-create the file with exo, or fix the program that wrote it"

#: Channels whose time may repeat (``t`` never decreases, several records per tick), and
#: fields that must never decrease besides the strictly increasing ``t``.
NONDECREASING_T = frozenset({"/safety/events"})
NONDECREASING = {"/plan/phase": ("t_ref", "phase")}
#: Channels ordered by another field than ``t`` (strictly increasing, one series).
ORDER_FIELD = {"/grader/training": "epoch"}
#: Channels whose ``demo`` refers to a demonstration of another file (not checked against
#: this file's ``/demos``).
FOREIGN_DEMO = frozenset({"/promp/update"})
#: The channel that lists a file's demonstrations.
DEMOS = "/demos"


@dataclass(frozen=True)
class OrderRule:
    """How a channel's messages are ordered.

    Attributes
    ----------
    group : str or None
        Field that splits the channel into series (``"demo"``, ``"run"``), or None for one
        series.
    strict : str or None
        Field that strictly increases within a series.
    nondecreasing : tuple of str
        Fields that never decrease within a series.
    """

    group: str | None
    strict: str | None
    nondecreasing: tuple[str, ...] = ()


def order_rule(topic: str) -> OrderRule:
    """The :class:`OrderRule` of a registered channel (from its schema and the tables above)."""
    props = load_schema(CHANNELS[topic].schema_name).get("properties", {})
    group = "demo" if "demo" in props else ("run" if "run" in props else None)
    if topic in ORDER_FIELD:
        return OrderRule(None, ORDER_FIELD[topic])
    if "t" not in props:
        return OrderRule(group, None)
    if topic in NONDECREASING_T:
        return OrderRule(group, None, ("t",))
    return OrderRule(group, "t", NONDECREASING.get(topic, ()))


def _types(schema: Any) -> set[str]:
    if not isinstance(schema, dict):
        return set()
    t = schema.get("type")
    return {t} if isinstance(t, str) else set(t or ())


_NUMBER = {"number", "integer"}


def _is_number(schema: Any) -> bool:
    t = _types(schema)
    return bool(t) and t <= _NUMBER


FiniteCheck = Callable[[Any], "str | None"]


class Counted(Protocol):
    """Anything that counts messages (a reader's channel summary)."""

    count: int


def _finite_check(schema: dict[str, Any]) -> FiniteCheck | None:
    """A function that returns the path of the first non-finite number in a value the
    schema accepted (``"position[2]"``, ``"joints[0].velocity"``), or None; None when the
    schema holds no numbers."""
    t = _types(schema)
    if "array" in t:
        items = schema.get("items", {})
        if _is_number(items):
            def check_numbers(v: Any) -> str | None:
                bad = _first_nonfinite(v)
                return None if bad is None else f"[{bad}]"
            return check_numbers
        sub = _finite_check(items) if isinstance(items, dict) else None
        if sub is None:
            return None

        def check_items(v: Any) -> str | None:
            for i, x in enumerate(v):
                r = sub(x)
                if r is not None:
                    return f"[{i}]{r}"
            return None
        return check_items
    if "object" not in t:
        return None
    props = schema.get("properties", {})
    scalars = tuple(k for k, s in props.items() if _is_number(s))
    arrays = tuple(k for k, s in props.items()
                   if "array" in _types(s) and _is_number(s.get("items")))
    nested = tuple((k, c) for k, s in props.items()
                   if k not in scalars and k not in arrays
                   for c in (_finite_check(s),) if c is not None)
    if not (scalars or arrays or nested):
        return None

    def check_object(obj: Any) -> str | None:
        get = obj.get
        for k in scalars:
            v = get(k)
            if v is not None and (v - v != 0  # NaN and +-inf; int - int is 0
                                  or type(v) is int and abs(v) > 1.7e308):
                return f".{k}"
        for k in arrays:
            v = get(k)
            if v:
                bad = _first_nonfinite(v)
                if bad is not None:
                    return f".{k}[{bad}]"
        for k, c in nested:
            v = get(k)
            if v is not None:
                r = c(v)
                if r is not None:
                    return f".{k}{r}"
        return None
    return check_object


def _sum_terms(schema: dict[str, Any], var: str, depth: int = 0) -> list[str] | None:
    """Python expressions whose sum is the sum of every number in the object ``var`` that
    the (object) schema accepted; None where the schema leaves a number's place open (a
    type that may be a number or something else)."""
    props = schema.get("properties", {})
    required = set(schema.get("required", ()))
    terms: list[str] = []
    for k, sub in props.items():
        t = _types(sub)
        key = repr(k)  # the field name as a Python literal: safe in the source

        def get(default: str, key: str = key, k: str = k) -> str:
            return f"{var}[{key}]" if k in required else f"{var}.get({key}, {default})"
        if _is_number(sub):
            terms.append(get("0"))
        elif t & _NUMBER:
            return None  # a number or something else: only the exact search
        elif t == {"array"} and _is_number(sub.get("items")):
            terms.append(f"sum({get('()')})")
        elif t == {"array"} and _types(sub.get("items")) == {"object"}:
            x = f"x{depth}"
            inner = _sum_terms(sub["items"], x, depth + 1)
            if inner is None:
                return None
            if inner:
                terms.append(f"sum([{' + '.join(inner)} for {x} in {get('()')}])")
        elif t == {"object"}:
            inner = _sum_terms(sub, get("{}"), depth + 1)
            if inner is None:
                return None
            terms += inner
        elif _finite_check(sub) is not None:
            return None
    return terms


def _all_finite(schema: dict[str, Any]) -> Callable[[Any], bool]:
    """A fast test that every number of a message the schema accepted is finite: one sum
    over all of them (NaN or infinity if any of them is), compiled for the schema.

    False means a non-finite number or finite numbers whose sum overflows: then the exact
    search (:func:`_finite_check`) runs and names the field.
    """
    terms = _sum_terms(schema, "m") if "object" in _types(schema) else None
    if terms is None:
        return lambda m: False  # always the exact search
    if not terms:
        return lambda m: True
    src = ("def all_finite(m):\n"
           "    try:\n"
           f"        s = {' + '.join(terms)}\n"
           "    except (OverflowError, KeyError, TypeError):\n"
           "        return False\n"
           "    return s - s == 0\n")
    scope: dict[str, Any] = {}
    exec(compile(src, f"<exo all_finite {schema.get('title')}>", "exec"), scope)  # noqa: S102
    return scope["all_finite"]


def _first_nonfinite(values: list[Any]) -> int | None:
    """Index of the first NaN or infinity in a list of numbers, or None."""
    try:
        s = sum(values)  # NaN or inf when any item is (or when finite items overflow)
        if s - s == 0:
            return None
    except OverflowError:  # an integer beyond the float range
        pass
    for i, x in enumerate(values):
        if isinstance(x, float) and not math.isfinite(x):
            return i
        if isinstance(x, int) and abs(x) > 1.7e308:
            return i
    return None


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return f"the string {json.dumps(v[:20])}"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"
    if isinstance(v, list):
        return "an array"
    return "an object"


@dataclass(frozen=True)
class ChannelRules:
    """Everything checked on one registered channel's messages (built once per process)."""

    spec: ChannelSpec
    validate: Callable[[Any], Any]
    schema: dict[str, Any]
    finite: FiniteCheck | None
    all_finite: Callable[[Any], bool]
    order: OrderRule
    demo_ref: bool


@cache
def _compiled(schema_name: str) -> Callable[[Any], Any]:
    return fastjsonschema.compile(load_schema(schema_name), detailed_exceptions=True)


@cache
def channel_rules(topic: str) -> ChannelRules:
    """The :class:`ChannelRules` of a registered topic (the schema compiled once)."""
    spec = CHANNELS[topic]
    schema = load_schema(spec.schema_name)
    rule = order_rule(topic)
    return ChannelRules(spec, _compiled(spec.schema_name), schema, _finite_check(schema),
                        _all_finite(schema), rule,
                        rule.group == "demo" and topic not in FOREIGN_DEMO and topic != DEMOS)


def _schema_problem(rules: ChannelRules, msg: Any,
                    e: fastjsonschema.JsonSchemaValueException) -> tuple[str, str]:
    """(field, what is wrong) of a schema violation."""
    name = rules.spec.schema_name
    path = [str(p) for p in (e.path or ["data"])][1:]
    field = path[0] if path else ""
    for p in path[1:]:
        field += f"[{p}]" if p.isdigit() else f".{p}"
    definition = e.definition if isinstance(e.definition, dict) else {}
    rule = e.rule
    if rule == "required":
        obj = e.value if isinstance(e.value, dict) else {}
        missing = [k for k in definition.get("required", ()) if k not in obj]
        sub = missing[0] if missing else "?"
        return (f"{field}.{sub}" if field else sub), f"missing; {name} requires it"
    if rule == "additionalProperties":
        obj = e.value if isinstance(e.value, dict) else {}
        known = definition.get("properties", {})
        extra = sorted(k for k in obj if k not in known)
        sub = extra[0] if extra else "?"
        return (f"{field}.{sub}" if field else sub), f"is not a field of {name}"
    value = e.value
    if isinstance(value, float) and not math.isfinite(value):
        return field, "NaN or infinity; JSON data must be finite"
    if rule == "type":
        want = definition.get("type")
        want_s = " or ".join(want) if isinstance(want, list) else str(want)
        return field, f"is {_json_type(value)}; {name} wants {want_s} here"
    if rule == "minItems":
        n = len(value) if isinstance(value, list) else "?"
        return field, f"has {n} items; {name} wants at least {definition.get('minItems')}"
    if rule == "minimum":
        return field, f"is {value!r}, below the minimum {definition.get('minimum')} of {name}"
    text = str(e.message)
    return field, text.split(" ", 1)[1] if text.startswith("data") else text


def _within(order: OrderRule, key: Any) -> str:
    return "" if key is None else f" within {order.group} {key}"


def _fast_path_source(topic: str, rules: ChannelRules) -> str | None:
    """Python source of ``read(index, data)``, the fast path of one channel
    (:meth:`FileValidator.decoder`), or None for a channel whose messages always take the
    general checks (the demonstrations' records, and a channel ordered without a strictly
    increasing field).

    The code does what the general checks (:meth:`FileValidator.check`) do for a message
    that passes them, with the channel's fields written in (names from the registry and
    the schema, as Python literals); anything else returns ``slow(index, msg)``, the
    general checks. It is wrapped in ``make(check_typed, precise, slow, refused, last,
    first, v, joint_name)``, which binds its free names (the msgspec decoder, the precise
    path, the general checks, what msgspec raises, the channel's order state, the
    validator and a getter of ``name``) and returns it.
    """
    order = rules.order
    group, strict, nondec = order.group, order.strict, order.nondecreasing
    if topic == DEMOS or strict is None and nondec:
        return None
    spec = rules.spec
    typed = typed_decoder(spec.schema_name)
    if typed is None:
        return None
    lines = ["def read(index, data):",
             "    try:",
             "        msg = check_typed(data)  # decoded, its schema and finite numbers checked",
             "    except refused:",
             "        return precise(index, data)",
             # one ':' per member, more in strings: equal, no field was dropped
             f"    if data.count(b':') != {typed.members}:",
             "        return precise(index, data)"]
    if spec.schema_name == "foxglove.JointStates":
        lines += ["    if list(map(joint_name, msg['joints'])) != v.joints:",
                  "        return slow(index, msg)"]
    if spec.joint_arrays:
        same = " or ".join(f"len(msg[{f!r}]) != n" for f in spec.joint_arrays)
        lines += ["    names = msg['name']",
                  "    if names != v.joints:",
                  "        return slow(index, msg)",
                  "    n = len(names)",
                  f"    if {same}:",
                  "        return slow(index, msg)"]
        for f in spec.optional_arrays:
            lines += [f"    a = msg.get({f!r})",
                      "    if a is not None and len(a) != n:",
                      "        return slow(index, msg)"]
    if strict is not None:
        lines.append("    key = None" if group is None else f"    key = msg[{group!r}]")
        if group == "demo":
            lines += ["    if type(key) is not int:", "        return slow(index, msg)"]
        lines += [f"    t = msg[{strict!r}]",
                  "    prev = last.get(key)",
                  "    if prev is None:",
                  f"        last[key] = [t{''.join(f', msg[{f!r}]' for f in nondec)}]"]
        if rules.demo_ref:
            lines.append("        first[key] = index")
        lines += ["        return msg",
                  "    if not t > prev[0]:",
                  "        return slow(index, msg)"]
        for i, f in enumerate(nondec, 1):
            lines += [f"    if msg[{f!r}] < prev[{i}]:", "        return slow(index, msg)"]
        for i, f in enumerate(nondec, 1):
            lines.append(f"    prev[{i}] = msg[{f!r}]")
        lines.append("    prev[0] = t")
    lines.append("    return msg")
    return "".join(["def make(check_typed, precise, slow, refused, last, first, v, joint_name):\n",
                    *(f"    {line}\n" for line in lines),
                    "    return read\n"])


@cache
def _fast_path_factory(topic: str) -> Callable[..., Callable[[int, bytes], Any]] | None:
    """``make(...) -> read``: the compiled fast path of a channel (compiled once per
    process; its free names are bound per file by :meth:`FileValidator.decoder`)."""
    src = _fast_path_source(topic, channel_rules(topic))
    if src is None:
        return None
    scope: dict[str, Any] = {}
    exec(compile(src, f"<exo fast path {topic}>", "exec"), scope)  # noqa: S102
    return scope["make"]


class FileValidator:
    """Checks the messages of one file as they are read.

    Parameters
    ----------
    path : Path
        The file, for the messages.
    joint_names : sequence of str, optional
        Expected joint set; per-joint data with other names is refused.
    collect : bool
        Collect every problem in :attr:`problems` instead of raising the first.

    Attributes
    ----------
    problems : list of ExoError
        The problems found (``collect=True``).
    messages : int
        Messages checked.
    """

    def __init__(self, path: Path, joint_names: Sequence[str] | None = None,
                 collect: bool = False) -> None:
        self.path = path
        self.collect = collect
        self.problems: list[ExoError] = []
        self.checked = 0  # by check()
        self._counted: dict[int, Counted] = {}  # id -> the channels of the decoders
        self.expected = None if joint_names is None else list(joint_names)
        self.joints: list[str] | None = self.expected
        self._last: dict[str, dict[Any, list[Any]]] = {}
        self._first: dict[str, dict[Any, int]] = {}
        self._demo_ids: dict[Any, int] | None = None
        self._decoders: dict[str, Callable[[int, bytes], Any]] = {}
        self._not_json = 0

    def problem(self, err: ExoError) -> None:
        """Record a problem (``collect``) or raise it."""
        if not self.collect:
            raise err
        self.problems.append(err)

    def _message_error(self, topic: str, index: int, field: str, what: str,
                       hint: str = FIX_HINT) -> None:
        self.problem(MessageError(self.path, topic, index, field, f"{what}; {hint}"))

    def check(self, topic: str, index: int, msg: Any) -> bool:
        """Check one decoded message of a registered channel.

        Parameters
        ----------
        topic : str
        index : int
            Its index within the channel, from 1.
        msg : object
            The decoded JSON.

        Returns
        -------
        bool
            Whether the message is valid (only False with ``collect=True``).
        """
        self.checked += 1
        return self._check(topic, channel_rules(topic), index, msg)

    def decoder(self, topic: str, counted: Counted) -> Callable[[int, bytes], Any]:
        """The function ``(index, data) -> msg`` that decodes and checks one message of a
        topic from its bytes: the decoded JSON, or None for a message with a problem
        (``collect=True``; otherwise the problem is raised).

        ``counted`` counts the messages given to it (``count``, the reader's channel
        summary), for :attr:`messages`.

        The usual message (every check passes, the channel ordered by a strictly
        increasing ``t``) takes a fast path (:func:`_fast_path_source`): msgspec decodes
        it and checks its schema and finite numbers in one C pass
        (:func:`~exocli.mcapio.msgtypes.typed_decoder`), the count of ``:`` in its bytes
        shows that the decoded value has every field of the bytes, and code compiled for
        the channel checks the joints and the order. Any other message goes through the
        general checks, which name the problem: a message msgspec refuses, or whose count
        differs, is decoded with :func:`json.loads` first (msgspec refuses a little more
        than the schema, never less, so the general checks may still accept it). The
        outcome and the decoded message are therefore those of :meth:`check` on
        ``json.loads(data)`` for every input.
        """
        self._counted[id(counted)] = counted
        cached = self._decoders.get(topic)
        if cached is not None:
            return cached
        rules = channel_rules(topic)
        path = self.path
        problem = self.problem
        general = self._check

        def precise(index: int, data: bytes) -> Any:
            try:
                msg = json.loads(data)
            except (ValueError, RecursionError) as e:  # also UnicodeDecodeError
                problem(decode_error(path, topic, index, isinstance(e, RecursionError)))
                self._not_json += 1
                return None
            return msg if general(topic, rules, index, msg) else None

        def slow(index: int, msg: Any) -> Any:
            return msg if general(topic, rules, index, msg) else None

        typed = typed_decoder(rules.spec.schema_name)
        make = _fast_path_factory(topic)
        if typed is None or make is None:
            self._decoders[topic] = precise
            return precise
        read = make(typed.decode, precise, slow, (ValueError, RecursionError),
                    self._last.setdefault(topic, {}), self._first.setdefault(topic, {}), self,
                    itemgetter("name"))
        self._decoders[topic] = read
        return read

    def _check(self, topic: str, rules: ChannelRules, index: int, msg: Any) -> bool:
        """Every check of one message, naming the first problem."""
        try:
            rules.validate(msg)
        except fastjsonschema.JsonSchemaValueException as e:
            if not isinstance(msg, dict):
                self._message_error(topic, index, "", "is not a JSON object")
                return False
            field, what = _schema_problem(rules, msg, e)
            self._message_error(topic, index, field, what)
            return False
        if rules.finite is not None and not rules.all_finite(msg):
            bad = rules.finite(msg)
            if bad is not None:
                self._message_error(topic, index, bad.lstrip("."),
                                    "NaN or infinity; JSON data must be finite")
                return False
        spec = rules.spec
        if spec.joint_arrays and not self._check_joints(topic, index, msg, spec):
            return False
        if spec.schema_name == "foxglove.JointStates" and self.joints is not None:
            got = [j.get("name") for j in msg["joints"]]
            if got != self.joints:
                self._message_error(topic, index, "joints",
                                    f"wrong joint count or names: {got} where "
                                    f"{self.joints} was expected")
                return False
        order = rules.order
        if topic == DEMOS:
            return self._check_demo_record(index, msg)
        if order.strict is None and not order.nondecreasing:
            return True
        return self._check_order(topic, index, msg, order, rules.demo_ref)

    def _check_joints(self, topic: str, index: int, msg: dict[str, Any],
                      spec: ChannelSpec) -> bool:
        names = msg["name"]
        if self.joints is None:
            self.joints = list(names)
        elif names != self.joints:
            self._message_error(topic, index, "name",
                                f"wrong joint count or names: {names} where {self.joints} "
                                "was expected",
                                "give a file of the model's joints" if self.expected
                                else FIX_HINT)
            return False
        n = len(names)
        for f in spec.joint_arrays:
            if len(msg[f]) != n:
                self._message_error(topic, index, f, f"wrong joint count: {len(msg[f])} "
                                    f"values for {n} joints")
                return False
        for f in spec.optional_arrays:
            v = msg.get(f)
            if v is not None and len(v) != n:
                self._message_error(topic, index, f, f"wrong joint count: {len(v)} values "
                                    f"for {n} joints")
                return False
        return True

    def _check_demo_record(self, index: int, msg: dict[str, Any]) -> bool:
        if self._demo_ids is None:
            self._demo_ids = {}
        d = msg["demo"]
        if type(d) is not int:
            self._message_error(DEMOS, index, "demo", f"is {_json_type(d)}, not an integer")
            return False
        if d in self._demo_ids:
            self._message_error(DEMOS, index, "demo", f"demonstration {d} is described "
                                f"twice (also by message {self._demo_ids[d]})")
            return False
        self._demo_ids[d] = index
        return True

    def _check_order(self, topic: str, index: int, msg: dict[str, Any], order: OrderRule,
                     demo_ref: bool) -> bool:
        key = None
        if order.group is not None:
            key = msg.get(order.group)
            if order.group == "demo" and type(key) is not int:
                self._message_error(topic, index, "demo", f"is {_json_type(key)}, not an "
                                    "integer demonstration index")
                return False
        last_by = self._last.setdefault(topic, {})
        last = last_by.get(key)
        s = order.strict
        if last is None:
            last_by[key] = [msg[s] if s else None, *(msg[f] for f in order.nondecreasing)]
            if demo_ref:
                self._first.setdefault(topic, {})[key] = index
            return True
        if s is not None:
            v = msg[s]
            if not v > last[0]:
                self._message_error(topic, index, s, f"{s} = {v!r} after {last[0]!r}"
                                    f"{_within(order, key)}: time must strictly increase")
                return False
            last[0] = v
        if order.nondecreasing:
            for i, f in enumerate(order.nondecreasing, 1):
                v = msg[f]
                if v < last[i]:
                    self._message_error(topic, index, f, f"{f} = {v!r} after {last[i]!r}"
                                        f"{_within(order, key)}: it must never decrease")
                    return False
                last[i] = v
        return True

    @property
    def messages(self) -> int:
        """Messages checked: by :meth:`check`, and those handed to the decoders that were
        JSON (counted by their channels' summaries, so that counting costs the usual
        message nothing)."""
        return self.checked + sum(c.count for c in self._counted.values()) - self._not_json

    def finish(self) -> None:
        """The checks that need the whole file: every demonstration index has a record."""
        ids = self._demo_ids
        if ids is None:
            return
        have = sorted(ids)
        listed = (", ".join(map(str, have[:8])) + (", ..." if len(have) > 8 else "")
                  if have else "none")
        for topic, first in self._first.items():
            for d, index in first.items():
                if d not in ids:
                    self._message_error(topic, index, "demo",
                                        f"demonstration {d} has no {DEMOS} record (the "
                                        f"file's demonstrations: {listed})")


def decode_error(path: Path, topic: str, index: int, nested: bool = False) -> DataError:
    """The error of a message that is not valid JSON (``nested``: JSON nested too deeply
    for :func:`json.loads`, which no schema of exo's accepts)."""
    what = "is JSON nested too deeply to be read" if nested else "is not valid JSON"
    return MessageError(path, topic, index, "", f"{what}; {FIX_HINT}")
