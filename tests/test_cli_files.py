"""`exo import-csv` and `exo inspect` from the command line, good and bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.demos import load_demonstrations

runner = CliRunner()


def _csv(path: Path, t: np.ndarray, q_deg: np.ndarray, names=("J1", "J2", "J4"),
         tau: np.ndarray | None = None) -> Path:
    cols = ["time"] + [f"q_{n}" for n in names]
    data = [t] + [q_deg[:, j] for j in range(len(names))]
    if tau is not None:
        cols += [f"tau_{n}" for n in names]
        data += [tau[:, j] for j in range(len(names))]
    lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row) for row in zip(*data,
                                                                              strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def _good_csv(path: Path, dur: float = 4.0, offset: float = 0.0) -> Path:
    t = np.arange(0, dur, 0.01) + 12.5  # a real log does not start at 0
    z = (t - t[0]) / dur
    q = np.column_stack([20 * np.sin(np.pi * z) + offset, 40 * np.sin(np.pi * z),
                         80 * np.sin(np.pi * z) + 5])
    tau = np.column_stack([np.cos(np.pi * z)] * 3)
    return _csv(path, t, q, tau=tau)


def test_import_csv_round_trip(tmp_path: Path):
    files = [_good_csv(tmp_path / f"s1_{i}.csv", 4.0 + 0.3 * i, i) for i in range(3)]
    out = tmp_path / "demos.mcap"
    r = runner.invoke(app, ["import-csv", *map(str, files), "-o", str(out), "--units", "deg",
                            "--subject", "P01", "--task", "drink"])
    assert r.exit_code == 0, r.stderr
    demos = load_demonstrations(out)
    assert len(demos) == 3
    assert [d.repetition for d in demos] == [0, 1, 2]
    d0 = demos[0]
    assert d0.joint_names == ("J1", "J2", "J4")
    assert d0.t[0] == 0.0 and d0.source == "csv" and d0.subject == "P01"
    np.testing.assert_allclose(np.rad2deg(d0.q[:, 1]).max(), 40.0, atol=0.01)
    assert d0.tau_e is not None and d0.tau_e.shape == d0.q.shape
    # velocities are the derivative of the angles (rad/s)
    peak_rate = np.deg2rad(40) * np.pi / 4.0
    np.testing.assert_allclose(np.abs(d0.qd[:, 1]).max(), peak_rate, rtol=0.01)
    np.testing.assert_allclose(demos[2].duration, 4.6 - 0.01, atol=1e-9)


def test_import_csv_radians(tmp_path: Path):
    t = np.linspace(0, 2, 201)
    q = np.column_stack([np.sin(t), np.cos(t)])
    f = _csv(tmp_path / "a.csv", t, q, names=("J2", "J4"))
    out = tmp_path / "o.mcap"
    r = runner.invoke(app, ["import-csv", str(f), "-o", str(out), "--units", "rad"])
    assert r.exit_code == 0, r.stderr
    d = load_demonstrations(out)[0]
    np.testing.assert_allclose(d.q, q, rtol=1e-8)
    assert d.joint_names == ("J2", "J4") and d.tau_e is None


def test_inspect_json_and_text(tmp_path: Path, demo_file: Path):
    r = runner.invoke(app, ["inspect", str(demo_file), "--json"])
    assert r.exit_code == 0, r.stderr
    info = json.loads(r.stdout)
    for key in ("channels", "duration_s", "demos", "provenance"):
        assert key in info
    assert info["demos"]["count"] == 3
    assert info["demos"]["subjects"] == ["S0", "S1"]
    js = info["channels"]["/robot/joint_state"]
    assert js["schema"] == "exo.JointState" and js["rate_hz"] == pytest.approx(100, rel=0.01)
    assert info["channels"]["/foxglove/joint_states"]["schema"] == "foxglove.JointStates"
    assert info["provenance"]["seeds"] == {"seed": 0}
    r = runner.invoke(app, ["inspect", str(demo_file)])
    assert r.exit_code == 0 and "demos: 3" in r.stdout and "/robot/joint_state" in r.stdout


def _assert_clean_failure(r, out: Path | None, needle: str):
    assert r.exit_code == 2, (r.exit_code, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("exo: error:")
    assert needle in lines[0], lines[0]
    assert "Traceback" not in r.stderr + r.stdout
    if out is not None:
        assert not out.exists()
        assert not out.with_name(out.name + ".partial").exists()


H = "time,q_J1,q_J2,q_J4\n"
BAD_CSVS = {
    "empty": ("", "empty"),
    "header only": (H, "fewer than two samples"),
    "no time": ("t,q_J1,q_J2,q_J4\n0,1,1,1\n1,2,2,2\n", "'time'"),
    "no joints": ("time,x\n0,1\n1,2\n", "q_<joint>"),
    "nan": (H + "0,1,1,1\n0.01,nan,1,1\n0.02,3,1,1\n", "finite"),
    "inf": (H + "0,1,1,1\n0.01,1,inf,1\n", "finite"),
    "non numeric": (H + "0,1,1,1\n0.01,abc,1,1\n", "not a number"),
    "time backwards": (H + "0,1,1,1\n0.02,2,1,1\n0.01,3,1,1\n", "strictly increasing"),
    "time repeated": (H + "0,1,1,1\n0,2,1,1\n", "strictly increasing"),
    "ragged row": (H + "0,1,2,3\n0.01,1\n", "fields"),
    "duplicate column": ("time,q_J1,q_J2,q_J4,q_J4\n0,1,1,1,1\n0.01,1,1,1,1\n", "duplicate"),
    "partial velocity": ("time,q_J1,q_J2,q_J4,qd_J1\n0,1,2,3,0\n0.01,1,2,3,0\n", "qd_"),
    "partial torque": ("time,q_J1,q_J2,q_J4,tau_J1\n0,1,2,3,0\n0.01,1,2,3,0\n", "tau_"),
    "wrong joints": ("time,q_J1,q_J2\n0,1,2\n0.01,1,2\n", "wrong joint count"),
    "binary": ("\udcff\x00\x01", "UTF-8"),
}


@pytest.mark.parametrize("kind", sorted(BAD_CSVS))
def test_import_csv_bad_files(tmp_path: Path, kind: str):
    text, needle = BAD_CSVS[kind]
    good = _good_csv(tmp_path / "good.csv")
    bad = tmp_path / "bad.csv"
    bad.write_bytes(text.encode("utf-8", "surrogateescape"))
    out = tmp_path / "demos.mcap"
    # the bad file comes second: nothing may be written for the good first one either
    r = runner.invoke(app, ["import-csv", str(good), str(bad), "-o", str(out)])
    _assert_clean_failure(r, out, needle)
    assert "bad.csv" in r.stderr


def test_import_csv_other_failures(tmp_path: Path):
    out = tmp_path / "demos.mcap"
    r = runner.invoke(app, ["import-csv", str(tmp_path / "missing.csv"), "-o", str(out)])
    _assert_clean_failure(r, out, "no such file")
    a = _good_csv(tmp_path / "a.csv")
    b = _csv(tmp_path / "b.csv", np.arange(3.0), np.ones((3, 2)), names=("J1", "J2"))
    r = runner.invoke(app, ["import-csv", str(a), str(b), "-o", str(out)])
    _assert_clean_failure(r, out, "wrong joint count")
    r = runner.invoke(app, ["import-csv", str(a), "-o", str(out), "--joints", "J1,J2"])
    _assert_clean_failure(r, out, "required")
    r = runner.invoke(app, ["import-csv", str(a), "-o", str(out), "--units", "grad"])
    _assert_clean_failure(r, out, "--units")
    r = runner.invoke(app, ["import-csv", str(a), "-o", str(a)])
    _assert_clean_failure(r, None, "replace the input")
    assert a.read_text().startswith("time,")
    r = runner.invoke(app, ["import-csv", str(a), "-o", str(tmp_path / "no" / "x.mcap")])
    _assert_clean_failure(r, None, "does not exist")


def test_inspect_bad_files(tmp_path: Path, demo_file: Path):
    data = demo_file.read_bytes()
    bad = {
        "missing.mcap": None,
        "empty.mcap": b"",
        "text.mcap": b"time,q_J1\n0,1\n",
        "truncated.mcap": data[: len(data) // 2],
        "tail-cut.mcap": data[:-20],
        "magic.mcap": b"\x00" * 8 + data[8:],
        "flip.mcap": data[:400] + bytes([data[400] ^ 0x55]) + data[401:],
        "huge-length.mcap": data[:8] + b"\x01" + b"\xff" * 8 + data[17:],
    }
    needles = {"missing.mcap": "no such file", "empty.mcap": "empty",
               "text.mcap": "not an MCAP", "magic.mcap": "not an MCAP"}
    for name, content in bad.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        r = runner.invoke(app, ["inspect", str(p), "--json"])
        _assert_clean_failure(r, None, needles.get(name, name))
        assert r.stdout == ""
    r = runner.invoke(app, ["inspect", str(tmp_path)])
    _assert_clean_failure(r, None, "directory")
