"""Validation on read: well-formed MCAP files whose messages break their schema or a rule the
schema cannot state, against every stage that reads files, and ``exo inspect --check``.

The broken files are copies of good files (the committed sample and small synthetic ones)
rewritten record by record with the ``mcap`` library, one message changed.
"""

from __future__ import annotations

import json
import math
import random
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from exocli import pipeline
from exocli.cli import app
from exocli.errors import DataError, MessageError
from exocli.mcapio import CHANNELS, check_mcap, read_mcap
from exocli.mcapio.msgtypes import typed_decoder
from exocli.mcapio.validation import FileValidator, _fast_path_factory, decode_error, order_rule
from exocli.runs import iterate
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_iterate import fake_session_stage

runner = CliRunner()
SAMPLES = Path(__file__).resolve().parents[1] / "sample_sessions"
#: The message changed in a broken file: the 5th of its channel (counted from 1).
INDEX = 5

Mutation = Callable[[dict[str, Any], dict[str, Any]], None]


def _first_array(msg: dict[str, Any]) -> str:
    return next(k for k, v in msg.items() if k != "name" and isinstance(v, list))


def _set_first_item(value: Any) -> Mutation:
    def mutate(msg: dict[str, Any], prev: dict[str, Any]) -> None:
        msg[_first_array(msg)][0] = value
    return mutate


def _backwards(field: str) -> Mutation:
    def mutate(msg: dict[str, Any], prev: dict[str, Any]) -> None:
        msg[field] = prev[field] / 2  # earlier than the message before (which is > 0)
    return mutate


#: name -> (mutation, the field the error must name, what the channel needs: a ``demo``
#: field, a number array, or nothing)
MUTATIONS: dict[str, tuple[Mutation, str, str | None]] = {
    "missing t": (lambda m, p: m.pop("t"), "t", None),
    "t wrong type": (lambda m, p: m.update(t=True), "t", None),
    "t null": (lambda m, p: m.update(t=None), "t", None),
    "t string": (lambda m, p: m.update(t="0.5"), "t", None),
    "short array": (lambda m, p: m.update({_first_array(m): m[_first_array(m)][:-1]}), "",
                    "array"),
    "string NaN": (_set_first_item("NaN"), "[0]", "array"),
    "NaN": (_set_first_item(math.nan), "[0]", "array"),
    "infinity": (_set_first_item(-math.inf), "[0]", "array"),
    "null item": (_set_first_item(None), "[0]", "array"),
    "t NaN": (lambda m, p: m.update(t=math.nan), "t", None),
    "unknown field": (lambda m, p: m.update(bogus=1), "bogus", None),
    "time backwards": (_backwards("t"), "t", None),
    "time repeated": (lambda m, p: m.update(t=p["t"]), "t", None),
    "demo string": (lambda m, p: m.update(demo=str(m["demo"])), "demo", "demo"),
    "demo float": (lambda m, p: m.update(demo=float(m["demo"])), "demo", "demo"),
    "demo unknown": (lambda m, p: m.update(demo=99), "demo", "demo"),
}


def rewrite(src: Path, dst: Path, topic: str, mutate: Mutation, index: int = INDEX,
            raw: bytes | None = None) -> Path:
    """Copy an MCAP file record by record, message ``index`` of ``topic`` changed (or
    replaced by the bytes ``raw``)."""
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        records = list(reader.iter_messages())
        attachments = list(reader.iter_attachments())
        metadata = list(reader.iter_metadata())
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        sids = {sid: w.register_schema(s.name, s.encoding, s.data)
                for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id],
                                        c.metadata) for cid, c in summary.channels.items()}
        count, prev = 0, None
        for _, channel, message in records:
            data = message.data
            if channel.topic == topic:
                count += 1
                msg = json.loads(data)
                if count == index:
                    mutate(msg, prev)
                    data = json.dumps(msg).encode() if raw is None else raw
                prev = msg
            w.add_message(cids[channel.id], message.log_time, data, message.publish_time,
                          message.sequence)
        assert count >= index, (src, topic, count)
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in metadata:
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Good inputs: the committed sample, a small synthetic recording and a run directory."""
    d = tmp_path_factory.mktemp("good")
    files = {k: SAMPLES / f"{k}.mcap" for k in ("promp", "grader", "friction")}
    files["session"] = SAMPLES / "session_damped-elbow.mcap"
    files["demos"] = write_demo_file(d / "demos.mcap", synthetic_demos(3, seed=4))
    run = d / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(pipeline, "run_session_stage", fake_session_stage)
    try:
        iterate(files["promp"], files["grader"], files["friction"], "damped-elbow", run,
                max_iterations=1, progress=False)
    finally:
        mp.undo()
    files["run"] = run
    return files


# stage -> (the input broken, its channel broken, command line: {bad} the broken file,
# {out} the output, {promp} etc. the good inputs)
STAGES: dict[str, tuple[str, str, list[str]]] = {
    "fit-promp": ("demos", "/robot/joint_state", ["fit-promp", "{bad}", "-o", "{out}"]),
    "update-promp session": ("session", "/plan/reference",
                             ["update-promp", "{promp}", "{bad}", "-o", "{out}"]),
    "update-promp phase": ("session", "/plan/phase",
                           ["update-promp", "{promp}", "{bad}", "-o", "{out}"]),
    "update-promp model": ("promp", "/promp/band",
                           ["update-promp", "{bad}", "{session}", "-o", "{out}"]),
    "train-grader": ("demos", "/robot/interaction_torque",
                     ["train-grader", "{demos}", "{bad}", "-o", "{out}", "--epochs", "1",
                      "--quiet"]),
    "identify-friction": ("promp", "/promp/band",
                          ["identify-friction", "{bad}", "-o", "{out}", "--quiet"]),
    "run-session friction": ("friction", "/friction/estimate",
                             ["run-session", "--promp", "{promp}", "--friction", "{bad}",
                              "--patient", "damped-elbow", "-o", "{out}", "--quiet"]),
    "run-session promp": ("promp", "/promp/band",
                          ["run-session", "--promp", "{bad}", "--friction", "{friction}",
                           "--patient", "damped-elbow", "-o", "{out}", "--quiet"]),
    "iterate": ("promp", "/promp/band",
                ["iterate", "--promp", "{bad}", "--friction", "{friction}", "--patient",
                 "damped-elbow", "-d", "{out}", "--max-iterations", "1", "--quiet"]),
    "iterate friction": ("friction", "/friction/tracking",
                         ["iterate", "--promp", "{promp}", "--friction", "{bad}",
                          "--patient", "damped-elbow", "-d", "{out}", "--max-iterations",
                          "1", "--quiet"]),
    "report": ("run", "/robot/joint_state",
               ["report", "{run}", "-o", "{out}", "--no-compare", "--quiet"]),
    "inspect": ("session", "/plan/reference", ["inspect", "{bad}"]),
    "inspect demos": ("demos", "/robot/sea_torque", ["inspect", "{bad}", "--json"]),
}


#: The kinds every stage meets; the stages in FULL meet every mutation.
CORE = ("missing t", "t wrong type", "t null", "short array", "string NaN", "time backwards",
        "demo string", "demo unknown")
FULL = ("fit-promp", "update-promp session", "update-promp phase", "inspect")


def _cases() -> list[tuple[str, str]]:
    out = []
    for stage, (_role, topic, _args) in STAGES.items():
        has = {"demo": order_rule(topic).group == "demo",
               "array": bool(CHANNELS[topic].joint_arrays), None: True}
        out += [(stage, name) for name, (_m, _f, need) in MUTATIONS.items()
                if has[need] and (stage in FULL or name in CORE)]
    return out


@pytest.mark.parametrize(("stage", "mutation"), _cases())
def test_broken_input_fails_cleanly(tmp_path: Path, good: dict[str, Path], stage: str,
                                    mutation: str):
    role, topic, args = STAGES[stage]
    mutate, field, _ = MUTATIONS[mutation]
    paths = {k: str(v) for k, v in good.items()}
    if role == "run":  # the run directory's session, broken
        run = tmp_path / "run"
        shutil.copytree(good["run"], run)
        bad = rewrite(good["session"], run / "session_1.mcap", topic, mutate)
        paths["run"] = str(run)
    else:
        bad = rewrite(good[role], tmp_path / f"bad_{role}.mcap", topic, mutate)
    out = tmp_path / ("out_dir" if stage.startswith(("iterate", "report")) else "out.mcap")
    argv = [a.format(bad=bad, out=out, **paths) for a in args]
    r = runner.invoke(app, argv)
    assert r.exit_code == 2, (argv, r.exit_code, r.stdout, r.stderr, r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith(f"exo: error: {bad}: {topic} message {INDEX}, field '"), line
    named = line.split("field '", 1)[1].split("'", 1)[0]
    if field:
        assert field in named, (field, line)
    else:  # the short array: the per-joint field named
        assert named and named not in ("t", "demo", "name"), line
    assert "Traceback" not in r.stdout + r.stderr
    assert not out.exists(), "an output was written"
    assert not out.with_name(out.name + ".partial").exists()


def test_phase_clock_backwards_rejected_standing_accepted(tmp_path: Path, good: dict[str, Path]):
    bad = rewrite(good["session"], tmp_path / "back.mcap", "/plan/phase", _backwards("t_ref"))
    out = tmp_path / "p.mcap"
    r = runner.invoke(app, ["update-promp", str(good["promp"]), str(bad), "-o", str(out)])
    assert r.exit_code == 2 and "field 't_ref'" in r.stderr and "never decrease" in r.stderr
    assert not out.exists()
    # a safe hold: the reference clock stands still while t runs on; that is valid
    hold = rewrite(good["session"], tmp_path / "hold.mcap", "/plan/phase",
                   lambda m, p: m.update(t_ref=p["t_ref"], phase=p["phase"]))
    assert check_mcap(hold).problems == []


def test_safety_events_may_share_a_tick(tmp_path: Path, good: dict[str, Path]):
    events = read_mcap(good["session"]).messages["/safety/events"]
    assert len(events) >= 2
    same = rewrite(good["session"], tmp_path / "ev.mcap", "/safety/events",
                   lambda m, p: m.update(t=p["t"], demo=p["demo"]), index=2)
    assert check_mcap(same).problems == []
    back = rewrite(good["session"], tmp_path / "evb.mcap", "/safety/events",
                   lambda m, p: m.update(t=p["t"] - 0.5, demo=p["demo"]), index=2)
    (err,) = check_mcap(back).problems
    assert isinstance(err, MessageError) and err.topic == "/safety/events" and err.index == 2


def test_channels_not_asked_for_are_validated(tmp_path: Path, good: dict[str, Path]):
    bad = rewrite(good["demos"], tmp_path / "b.mcap", "/foxglove/joint_states",
                  lambda m, p: m["joints"][1].update(position="NaN"))
    with pytest.raises(MessageError, match=r"field 'joints\[1\]\.position'") as info:
        read_mcap(bad, topics=("/demos",))
    assert info.value.index == INDEX
    # without validation (for measurements only) the file is read
    assert read_mcap(bad, topics=("/demos",), validate=False).messages["/demos"]


def test_good_files_have_no_problems(good: dict[str, Path]):
    for path in (*(SAMPLES.glob("*.mcap")), good["demos"], *good["run"].glob("*.mcap")):
        res = check_mcap(path)
        assert res.problems == [], (path, [str(e) for e in res.problems])
        counts = read_mcap(path, topics=(), validate=False).channels.values()
        assert res.messages == sum(c.count for c in counts)


def test_check_reports_every_problem(tmp_path: Path, good: dict[str, Path]):
    a = rewrite(good["demos"], tmp_path / "a.mcap", "/robot/joint_state",
                lambda m, p: m.pop("t"))
    b = rewrite(a, tmp_path / "b.mcap", "/robot/sea_torque",
                lambda m, p: m.update(torque=m["torque"][:1]), index=7)
    c = rewrite(b, tmp_path / "c.mcap", "/robot/interaction_torque",
                lambda m, p: m.update(demo=42), index=9)
    res = check_mcap(c)
    got = [(e.topic, e.index, e.field) for e in res.problems]
    assert got == [("/robot/joint_state", INDEX, "t"), ("/robot/sea_torque", 7, "torque"),
                   ("/robot/interaction_torque", 9, "demo")], [str(e) for e in res.problems]
    assert all(isinstance(e, DataError) for e in res.problems)
    r = runner.invoke(app, ["inspect", "--check", str(c)])
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 3 and all(ln.startswith(f"exo: error: {c}: ") for ln in lines)
    assert "Traceback" not in r.stdout + r.stderr
    r = runner.invoke(app, ["inspect", "--check", "--json", str(c)])
    assert r.exit_code == 2 and len(json.loads(r.stdout)["problems"]) == 3
    # without --check, the first problem ends the command
    r = runner.invoke(app, ["inspect", str(c)])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1
    r = runner.invoke(app, ["inspect", "--check", str(good["session"])])
    assert r.exit_code == 0 and "no problems" in r.stdout, r.stderr


def test_check_reports_a_truncated_file(tmp_path: Path, good: dict[str, Path]):
    data = Path(good["demos"]).read_bytes()
    (tmp_path / "t.mcap").write_bytes(data[: len(data) // 2])
    r = runner.invoke(app, ["inspect", "--check", str(tmp_path / "t.mcap")])
    assert r.exit_code == 2 and "truncated" in r.stderr, r.stderr


def test_finite_numbers_exactly(tmp_path: Path, good: dict[str, Path]):
    # finite values whose sum overflows are finite: accepted
    big = rewrite(good["demos"], tmp_path / "big.mcap", "/robot/joint_state",
                  lambda m, p: m.update(position=[1e308, 1e308, -1e308]))
    assert check_mcap(big).problems == []
    # a NaN nested in foxglove.JointStates is named by its path
    nested = rewrite(good["demos"], tmp_path / "n.mcap", "/foxglove/joint_states",
                     lambda m, p: m["joints"][2].update(velocity=math.inf))
    (err,) = check_mcap(nested).problems
    assert (err.topic, err.index, err.field) == ("/foxglove/joint_states", INDEX,
                                                 "joints[2].velocity")
    assert "NaN or infinity" in str(err)


# -- the fast path (msgspec) against the precise path (json.loads + every check) ----------

#: Bytes that make JSON wrong or different in every way the checks must see: quotes,
#: separators, digits, signs and exponents, the letters of NaN, Infinity, true, null, a
#: backslash, a colon in a string, a byte that is not UTF-8.
_ALPHABET = [*b'"{}[],: -+.0123456789eENaInfitysrulx\\', 0xFF]
#: Whole-token changes: values msgspec and the schema may judge differently.
_TOKENS = [b"1e999", b"-1e999", b"NaN", b"Infinity", b"1.0", b"-0", b"-0.0", b"true", b"null",
           b'"NaN"', b'"a:b"', b"1" + b"0" * 25, b"1" + b"0" * 320, b"1.75e308", b"9" * 19,
           b"[]", b"{}", b'"\\ud800"', b'"\\u003a"', b"5e-324", b"1E2"]


def _raw_messages(path: Path, per_channel: int) -> list[tuple[str, bytes]]:
    """(topic, bytes) of the first ``per_channel`` messages of every registered channel."""
    out, seen = [], {}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            if channel.topic in CHANNELS and seen.get(channel.topic, 0) < per_channel:
                seen[channel.topic] = seen.get(channel.topic, 0) + 1
                out.append((channel.topic, bytes(message.data)))
    return out


def _mutate(data: bytes, rng: random.Random) -> bytes:
    """One random change of a message's bytes (or of one of its values)."""
    kind = rng.randrange(8)
    i = rng.randrange(len(data))
    if kind == 0:
        return data[:i] + bytes([rng.choice(_ALPHABET)]) + data[i + 1:]
    if kind == 1:
        return data[:i] + bytes([rng.choice(_ALPHABET)]) + data[i:]
    if kind == 2:
        return data[:i] + data[i + 1:]
    if kind == 3:  # a number (or a token) replaced by another token
        starts = [m.start() for m in re.finditer(rb"-?\d[\d.eE+-]*|true|false|null", data)]
        if starts:
            j = rng.choice(starts)
            end = re.compile(rb"-?\d[\d.eE+-]*|true|false|null").match(data, j).end()
            return data[:j] + rng.choice(_TOKENS) + data[end:]
    if kind == 4:  # a field repeated, with another value
        msg = json.loads(data)
        if isinstance(msg, dict) and msg:
            k = rng.choice(list(msg))
            return data[:-1] + b',"' + k.encode() + b'":' + rng.choice(_TOKENS) + b"}"
    if kind == 5:  # an unknown field, maybe with a colon in a string
        return data[:-1] + rng.choice([b',"x":1}', b',"x":"a:b"}', b',"x":{"y":2}}',
                                       b',"x":NaN}', b',"x":1e999}'])
    if kind == 6:  # the same message with other white space or another encoding
        return rng.choice([data.replace(b":", b" : "), data.replace(b",", b",\n"),
                           b"\xef\xbb\xbf" + data, data.decode().encode("utf-16"),
                           b" " + data + b"\t"])
    # a string with a colon where the joint names are
    return data.replace(b'"J2"', b'"J:2"', 1) if b'"J2"' in data else data + b"x"


def _compare(path: Path, messages: list[tuple[str, bytes]]) -> list[bool]:
    """Feed the messages to the fast path and to the precise path; assert the same
    decoded values (key order too), the same problems and the same counts. Returns which
    messages were accepted."""
    fast = FileValidator(path, collect=True)
    ref = FileValidator(path, collect=True)
    counters: dict[str, Any] = {}
    index: dict[str, int] = {}
    accepted = []
    for topic, data in messages:
        counter = counters.setdefault(topic, type("Count", (), {"count": 0})())
        counter.count += 1
        index[topic] = index.get(topic, 0) + 1
        got = fast.decoder(topic, counter)(index[topic], data)
        try:
            msg = json.loads(data)
        except ValueError:
            ref.problem(decode_error(path, topic, index[topic]))
            want = None
        else:
            want = msg if ref.check(topic, index[topic], msg) else None
        assert got == want, (topic, data)
        if want is not None:
            assert json.dumps(got) == json.dumps(want), (topic, data)  # the key order
        accepted.append(want is not None)
        assert [str(e) for e in fast.problems] == [str(e) for e in ref.problems], data
    before = len(ref.problems)
    fast.finish()
    ref.finish()
    # the demonstration indices without a record: the same, listed channel by channel
    # (the fast path's channels in the order of their decoders, the reference's in the
    # order of their first demonstration index)
    assert sorted(str(e) for e in fast.problems[before:]) == \
        sorted(str(e) for e in ref.problems[before:])
    assert fast.messages == ref.messages
    return accepted


@pytest.mark.parametrize("name", ["session_damped-elbow", "promp", "grader", "friction",
                                  "demos"])
def test_fast_path_equals_precise_path_on_mutated_messages(name: str):
    path = SAMPLES / f"{name}.mcap"
    rng = random.Random(f"fast-path {name}")  # seeded
    good = _raw_messages(path, per_channel=30)
    assert all(_compare(path, good))  # the good file: every message accepted
    outcomes = []  # (changed, accepted) of every message
    for _ in range(max(12, 1600 // len(good))):  # files with 1 in 4 messages changed
        msgs = [(t, _mutate(d, rng) if rng.random() < 0.25 else d) for t, d in good]
        outcomes += zip([m != g for m, g in zip(msgs, good, strict=True)],
                        _compare(path, msgs), strict=True)
    # the comparison saw both outcomes of changed messages: most broken, some still valid
    # (white space, a BOM, UTF-16, a value that fits)
    changed = [acc for ch, acc in outcomes if ch]
    assert len(changed) > 300 and 0.02 < sum(changed) / len(changed) < 0.5, \
        (len(changed), sum(changed))


def test_fast_path_covers_every_ordered_channel():
    # every registered schema has its msgspec decoder; every channel but the demonstration
    # records and the safety events (time may repeat) its fast path
    for topic, spec in CHANNELS.items():
        assert typed_decoder(spec.schema_name) is not None, spec.schema_name
        slow_only = topic in ("/demos", "/safety/events")
        assert (_fast_path_factory(topic) is None) == slow_only, topic


def test_unchecked_read_decodes_as_json_loads(tmp_path: Path, good: dict[str, Path]):
    # read_mcap(validate=False), the benchmark's baseline, gives what json.loads gives
    # (msgspec, json.loads where msgspec refuses): also for NaN, 1e999 and big integers
    bad = rewrite(good["demos"], tmp_path / "b.mcap", "/robot/joint_state",
                  lambda m, p: m.update(position=[math.nan, 10**30, 1.5]))
    for path in (good["session"], good["demos"], bad):
        want: dict[str, list[Any]] = {}
        with open(path, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages():
                want.setdefault(channel.topic, []).append(json.loads(message.data))
        got = read_mcap(path, validate=False).messages
        for topic, msgs in got.items():
            assert [json.dumps(m) for _, m in msgs] == [json.dumps(m) for m in want[topic]]
    assert read_mcap(bad, validate=False).messages["/robot/joint_state"][INDEX - 1][1][
        "position"][1] == 10**30
    with pytest.raises(MessageError, match=r"field 'position\[0\]'.*NaN or infinity"):
        read_mcap(bad)


def test_values_msgspec_refuses_but_the_schema_accepts(tmp_path: Path, good: dict[str, Path]):
    # an integer beyond 64 bits, 1.0 in an integer field: msgspec refuses them, the precise
    # path accepts them (as before msgspec), with json.loads's values
    cases: list[tuple[str, Mutation, str, Any]] = [
        ("/robot/joint_state", lambda m, p: m["position"].__setitem__(0, 10**30), "position",
         [10**30]),
        ("/demos", lambda m, p: m.update(start_time_ns=float(m["start_time_ns"])),
         "start_time_ns", float),
    ]
    for topic, mutate, field, want in cases:
        path = rewrite(good["demos"], tmp_path / "c.mcap", topic, mutate, index=1)
        f = read_mcap(path)
        value = f.messages[topic][0][1][field]
        if isinstance(want, list):
            assert value[: len(want)] == want and type(value[0]) is int
        else:
            assert type(value) is want


@pytest.mark.parametrize("data", [b"[" * 100_000 + b"]" * 100_000, b'{"t": 1',
                                  b"\xff\xfe{}", b"NaN"])
def test_message_not_json_or_nested_too_deeply(tmp_path: Path, good: dict[str, Path],
                                               data: bytes):
    bad = rewrite(good["demos"], tmp_path / "deep.mcap", "/robot/joint_state",
                  lambda m, p: None, raw=data)
    nested = data.startswith(b"[[")
    what = "nested too deeply" if nested else ("is not a JSON object" if data == b"NaN"
                                               else "is not valid JSON")
    for validate in (True, False):
        if not validate and data == b"NaN":
            continue  # json.loads reads NaN; only the checks refuse it
        with pytest.raises(MessageError, match=what) as info:
            read_mcap(bad, validate=validate)
        assert (info.value.topic, info.value.index) == ("/robot/joint_state", INDEX)
    r = runner.invoke(app, ["inspect", "--check", str(bad)])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stdout + r.stderr and what in r.stderr
