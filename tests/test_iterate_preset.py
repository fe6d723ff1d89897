"""`exo iterate --preset`: the default (make reproduce's) and the paper's setting, the
README's by-hand example as printed, and fit-promp --demos (the paper's seven)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from exocli import pipeline
from exocli.cli import app
from exocli.errors import ParameterError
from exocli.runs import PRESETS, preset_settings, read_run
from tests import test_iterate
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

ROOT = Path(__file__).resolve().parents[1]
run_inputs = test_iterate.run_inputs  # fixtures: the real ProMP, grader, friction; the
fake_sessions = test_iterate.fake_sessions  # fake patient of test_iterate
runner = CliRunner()


def _readme_iterate() -> list[str]:
    """The iterate example of the README's command table, as printed."""
    text = (ROOT / "README.md").read_text()
    (cmd,) = re.findall(r"\| `iterate` \|[^|]*\| `(exo iterate [^`]*)` \|", text)
    return shlex.split(cmd)[1:]


def test_presets_and_overrides():
    assert PRESETS["paper"].forgetting == 1.0 and PRESETS["paper"].stop_window == 1
    assert PRESETS["paper"].band_width == "updated" and PRESETS["paper"].weight == 1.0
    # the paper's session is one more demonstration, its duration too; the default
    # re-times the plan to the patient at once (docs/decisions.md, "Timing the patient's
    # motion")
    assert PRESETS["paper"].timing == "average" and PRESETS["default"].timing == "patient"
    d = preset_settings("default", forgetting=None, stop_window=2)
    assert d.stop_window == 2 and d.forgetting == PRESETS["default"].forgetting
    with pytest.raises(ParameterError, match="--preset"):
        preset_settings("papr")


def test_make_reproduce_runs_iterate_with_its_defaults():
    """make reproduce passes no learning option to iterate: its settings are the CLI's."""
    mk = (ROOT / "Makefile").read_text()
    (line,) = [x for x in mk.splitlines() if "exo iterate" in x and "$(OUT)/run " in x]
    assert "$(LEARN)" in line and "--preset" not in line
    for var in ("FORGET", "TIMING", "STOP", "BAND"):
        assert re.search(rf"^{var}\s*\?=\s*$", mk, re.M), var  # empty: the preset's value


def test_readme_by_hand_example_converges_with_the_defaults(tmp_path: Path, run_inputs,
                                                            fake_sessions, monkeypatch):
    args = _readme_iterate()
    files = {"promp.mcap": run_inputs["promp"], "grader.mcap": run_inputs["grader"],
             "friction.mcap": run_inputs["friction"]}
    monkeypatch.chdir(tmp_path)
    for name, src in files.items():
        Path(name).symlink_to(src)
    r = runner.invoke(app, [*args, "--json", "--quiet"])
    assert r.exit_code == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["converged"] is True and res["preset"] == "default"
    rec = read_run(tmp_path / "run")
    d = PRESETS["default"]
    assert {k: rec["parameters"][k] for k in ("weight", "forgetting", "stop_window",
                                               "band_width", "timing")} == {
        "weight": d.weight, "forgetting": d.forgetting, "stop_window": d.stop_window,
        "band_width": d.band_width, "timing": d.timing}
    assert rec["initial_demos"] == 3  # the synthetic ProMP's demonstrations
    # the largest RMSE falls towards the patient and the last stop_window are below 2 deg
    h = [x["max_rmse_deg"] for x in rec["history"]]
    assert h[-1] < 2.0 < h[0] and all(x["converged"] for x in rec["history"][-3:])


def test_paper_preset_stops_at_the_first_session_below(tmp_path: Path, run_inputs,
                                                      fake_sessions):
    base = ["iterate", "--promp", str(run_inputs["promp"]), "--grader",
            str(run_inputs["grader"]), "--friction", str(run_inputs["friction"]),
            "--patient", "damped-elbow", "--json", "-q"]
    r = runner.invoke(app, [*base, "-d", str(tmp_path / "p"), "--preset", "paper"])
    assert r.exit_code == 0, r.stderr
    res = json.loads(r.stdout)
    rec = read_run(tmp_path / "p")
    assert rec["preset"] == "paper" and rec["parameters"]["forgetting"] == 1.0
    assert rec["parameters"]["stop_window"] == 1
    assert rec["parameters"]["band_width"] == "updated"
    assert rec["parameters"]["timing"] == "average"
    conv = [x["converged"] for x in rec["history"]]
    assert res["converged"] and conv[-1] and not any(conv[:-1])
    # an explicit option overrides the preset
    r = runner.invoke(app, [*base, "-d", str(tmp_path / "q"), "--preset", "paper",
                            "--max-iterations", "1", "--forgetting", "0.9"])
    assert r.exit_code == 0, r.stderr
    assert read_run(tmp_path / "q")["parameters"]["forgetting"] == 0.9
    r = runner.invoke(app, [*base, "-d", str(tmp_path / "x"), "--preset", "none"])
    _assert_clean_failure(r, None, "--preset")
    assert not (tmp_path / "x").exists()


def test_fit_promp_demos_takes_them_spread_over_subjects(tmp_path: Path):
    demos = synthetic_demos(8)  # subjects S0, S1 alternate
    f = write_demo_file(tmp_path / "d.mcap", demos)
    picked = pipeline.take_demonstrations(demos, 3, f)
    assert [(d.subject, d.repetition) for d in picked] == [("S0", 0), ("S1", 0), ("S0", 1)]
    out = tmp_path / "p.mcap"
    r = runner.invoke(app, ["fit-promp", str(f), "-o", str(out), "--demos", "3",
                            "--bases", "8", "--json"])
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["demos"] == 3
    assert pipeline.load_promp(out).initial_demos == 3
    meta = pipeline.inspect_file(out)["models"][0]["meta"]
    assert meta["initial_demos"] == 3
    r = runner.invoke(app, ["fit-promp", str(f), "-o", str(tmp_path / "q.mcap"),
                            "--demos", "9"])
    _assert_clean_failure(r, tmp_path / "q.mcap", "--demos 9")
