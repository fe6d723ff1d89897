"""`exocli.runs.iterate`: run-directory layout, run.json, resume, parameter checks.

The orchestration tests replace ``pipeline.run_session_stage`` with
:func:`fake_session_stage`: a deterministic stand-in that writes a session file with the
channels of the real one (joint state, plan, grader score, impedance error, interaction
torque, summary). The ProMP update, the friction model and the grader are the real ones.
One test runs the real simulator (three short sessions).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exocli import pipeline
from exocli.demos import Demonstration, next_start_ns, write_demonstration, write_series
from exocli.errors import InputFileError, OutputFileError, ParameterError
from exocli.mcapio import McapWriter, read_mcap
from exocli.pipeline import load_promp
from exocli.runs import (
    RUN_JSON,
    _postfix,
    iterate,
    read_run,
    run_converged,
    session_seed,
    tau_summary,
)
from tests.conftest import synthetic_demos, write_demo_file

#: The fake patient's intended amplitude per joint (the synthetic demos: 0.6, 1.0, 1.5 rad).
PATIENT_AMP = np.array([0.6, 0.85, 1.2])


def fake_session_stage(promp_path: str | Path, grader_path: str | Path,
                       friction_path: str | Path, patient: str | Path, output: str | Path, *,
                       repetitions: int = 1, seed: int = 0,
                       plant_path: str | Path | None = None, subject: int = 0,
                       first_repetition: int = 0, adjust: bool = True,
                       mpc_solver: str = "proxsuite", progress: bool = True,
                       task: str = "plan") -> dict[str, Any]:
    """Stand-in for ``run_session_stage``: the actual motion lies between plan and intent.

    The patient intends ``bump(t / T) * PATIENT_AMP + 0.1``; the robot yields 60 % of the
    way from the plan (the ProMP mean) to the intent; seeded sensor noise is added.
    """
    for p in (promp_path, grader_path, friction_path):
        if not Path(p).is_file():
            raise InputFileError("no such file", p)
    model = load_promp(promp_path).model
    names = tuple(model.joint_names)
    rng = np.random.default_rng([seed, subject, first_repetition])
    dur = float(model.duration_mean)
    t = np.arange(0.0, dur, 0.01)
    z = t / dur
    bump = np.sin(np.pi * (10 * z**3 - 15 * z**4 + 6 * z**5))
    intent = bump[:, None] * PATIENT_AMP[None, :] + 0.1
    plan, plan_qd = model.mean_trajectory(t)
    with McapWriter(output, inputs=[promp_path, grader_path, friction_path],
                    seeds={"seed": seed}, parameters={
                        "stage": "fake-session", "patient": str(patient),
                        "repetitions": repetitions, "subject": subject,
                        "first_repetition": first_repetition, "grader": "file",
                        "mpc": adjust, "mpc_solver": mpc_solver}) as w:
        start = 0
        tau_all, w_all, rmse_sq = [], [], []
        for k in range(repetitions):
            q = plan + 0.6 * (intent - plan) + 0.001 * rng.standard_normal(plan.shape)
            qd = np.gradient(q, t, axis=0)
            tau = 20.0 * (intent - plan) + 0.05 * rng.standard_normal(plan.shape)
            s = np.abs(tau).sum(axis=1)
            ws = 10.0 + np.minimum(s, 20.0)
            demo = Demonstration(joint_names=names, t=t, q=q, qd=qd, tau_e=tau, tau_sea=tau,
                                 subject="patient", repetition=k, task="drink", source="sim",
                                 wearer=str(patient))
            write_demonstration(w, k, demo, start)
            write_series(w, "/plan/reference", k, start, t, names,
                         {"position": plan, "velocity": plan_qd})
            write_series(w, "/control/impedance_error", k, start, t, names,
                         {"torque": 0.1 * tau})
            write_series(w, "/sim/interaction_torque", k, start, t, names, {"torque": tau})
            for tt, si, wi in zip(t.tolist(), s.tolist(), ws.tolist(), strict=True):
                w.write("/grader/score", start + int(round(tt * 1e9)),
                        {"demo": k, "t": tt, "s": si, "w": wi, "safe": si < 3.0})
            start = next_start_ns(start, t)
            tau_all.append(np.abs(tau))
            w_all.append(ws)
            rmse_sq.append(np.rad2deg(q - plan) ** 2)
        summary = {
            "rmse_deg": dict(zip(names, np.sqrt(np.mean(np.concatenate(rmse_sq), axis=0))
                                 .tolist(), strict=True)),
            "mean_abs_tau_e_nm": float(np.mean(np.concatenate(tau_all))),
            "mean_abs_tau_e_per_joint_nm": dict(zip(
                names, np.mean(np.concatenate(tau_all), axis=0).tolist(), strict=True)),
            "mean_w": float(np.mean(np.concatenate(w_all))), "safety_events": []}
        w.add_metadata("exo.session.summary", {"json": json.dumps(summary)})
    return {**summary, "output": str(output)}


@pytest.fixture(scope="session")
def run_inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A real ProMP (synthetic demos), a 3-epoch grader and a 2-s friction identification."""
    d = tmp_path_factory.mktemp("inputs")
    demos = write_demo_file(d / "demos.mcap", synthetic_demos(3))
    pipeline.fit_promp_stage(demos, d / "promp.mcap", n_bases=10)
    pipeline.train_grader_stage(demos, d / "grader.mcap", epochs=3, progress=False)
    pipeline.identify_friction_stage(d / "promp.mcap", d / "friction.mcap", duration_s=2.0,
                                     progress=False)
    return {"demos": demos, "promp": d / "promp.mcap", "grader": d / "grader.mcap",
            "friction": d / "friction.mcap"}


@pytest.fixture
def fake_sessions(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """Route iterate's sessions through the fake; the list collects every session written."""
    calls: list[Path] = []

    def fake(*args: Any, **kwargs: Any) -> dict[str, Any]:
        calls.append(Path(args[4]))
        return fake_session_stage(*args, **kwargs)

    monkeypatch.setattr(pipeline, "run_session_stage", fake)
    return calls


def _run(inp: dict[str, Path], run_dir: Path, **kw: Any) -> dict[str, Any]:
    return iterate(inp["promp"], inp["grader"], inp["friction"], "damped-elbow", run_dir,
                   progress=False, **kw)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    loaded = load_promp(path)
    return {**loaded.model.to_arrays(), "updates": np.array(loaded.updates)}


def _assert_same_model(a: Path, b: Path) -> None:
    x, y = _arrays(a), _arrays(b)
    assert x.keys() == y.keys()
    for k in x:
        np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_two_iterations_layout_and_run_json(tmp_path: Path, run_inputs, fake_sessions):
    run_dir = tmp_path / "run"
    res = _run(run_inputs, run_dir, max_iterations=2, seed=3)
    assert res["iterations"] == 2 and res["converged"] is False
    assert res["final_promp"] == str(run_dir / "promp_2.mcap")
    assert sorted(p.name for p in run_dir.iterdir()) == [
        "promp_0.mcap", "promp_1.mcap", "promp_2.mcap", RUN_JSON, "session_1.mcap",
        "session_2.mcap"]
    assert (run_dir / "promp_0.mcap").read_bytes() == run_inputs["promp"].read_bytes()
    assert fake_sessions == [run_dir / "session_1.mcap", run_dir / "session_2.mcap"]
    rec = read_run(run_dir)
    assert rec["parameters"]["seed"] == 3 and rec["parameters"]["tolerance_deg"] == 2.0
    assert rec["inputs"]["grader"]["sha256"] and rec["inputs"]["plant"] is None
    assert rec["iterations"] == 2 and rec["final_promp"] == "promp_2.mcap"
    hist = rec["history"]
    assert [h["iteration"] for h in hist] == [1, 2]
    assert [h["session_seed"] for h in hist] == [session_seed(3, 1), session_seed(3, 2)]
    for h, r in zip(hist, res["rmse_deg_history"], strict=True):
        assert set(h["rmse_deg"]) == {"J1", "J2", "J4"} and h["rmse_deg"] == r
        assert all(np.isfinite(v) and v >= 0 for v in r.values())
        assert h["max_rmse_deg"] == max(r.values()) and h["converged"] is False
        assert set(h["mean_abs_tau_e_per_joint_nm"]) == {"J1", "J2", "J4"}
        assert h["mean_abs_tau_e_nm"] > 0 and h["mean_w"] > 0
    # the update moves the plan towards the patient: the largest error falls
    assert hist[1]["max_rmse_deg"] < hist[0]["max_rmse_deg"]
    assert load_promp(run_dir / "promp_2.mcap").updates == 2
    # the default --band-width fitted: the updated models' safe band keeps promp_0's width
    assert rec["parameters"]["band_width"] == "fitted"
    first, last = load_promp(run_dir / "promp_0.mcap").model, load_promp(
        run_dir / "promp_2.mcap").model
    np.testing.assert_array_equal(last.band_Sigma_w, first.Sigma_w)
    np.testing.assert_array_equal(last.band_noise_var, first.noise_var)
    assert not np.array_equal(last.Sigma_w, first.Sigma_w)


def test_resume_gives_the_same_models_as_an_uninterrupted_run(tmp_path: Path, run_inputs,
                                                              fake_sessions):
    whole = _run(run_inputs, tmp_path / "whole", max_iterations=2)
    first = _run(run_inputs, tmp_path / "resumed", max_iterations=1)
    assert first["iterations"] == 1
    second = _run(run_inputs, tmp_path / "resumed", max_iterations=2)
    assert second["iterations"] == 2
    assert second["rmse_deg_history"] == whole["rmse_deg_history"]
    for name in ("promp_1.mcap", "promp_2.mcap"):
        _assert_same_model(tmp_path / "whole" / name, tmp_path / "resumed" / name)
    assert len(fake_sessions) == 4  # 2 + 1 + 1: the resumed call ran only iteration 2


def test_killed_iteration_is_redone(tmp_path: Path, run_inputs, fake_sessions):
    run_dir = tmp_path / "run"
    _run(run_inputs, run_dir, max_iterations=1)
    reference = _run(run_inputs, tmp_path / "ref", max_iterations=2)
    # a kill during iteration 2's session leaves a partial file ...
    (run_dir / "session_2.mcap.partial").write_bytes(b"half a file")
    (run_dir / "run.json.partial").write_text("{")
    res = _run(run_inputs, run_dir, max_iterations=2)
    assert res["iterations"] == 2
    assert not list(run_dir.glob("*.partial"))
    _assert_same_model(run_dir / "promp_2.mcap", tmp_path / "ref" / "promp_2.mcap")
    # ... a kill during its update leaves a session without its ProMP: redone
    (run_dir / "promp_2.mcap").unlink()
    n = len(fake_sessions)
    res = _run(run_inputs, run_dir, max_iterations=2)
    assert fake_sessions[n:] == [run_dir / "session_2.mcap"]
    assert res["rmse_deg_history"] == reference["rmse_deg_history"]
    _assert_same_model(run_dir / "promp_2.mcap", tmp_path / "ref" / "promp_2.mcap")
    # files that run.json does not record (killed before run.json was written) are redone
    rec = json.loads((run_dir / RUN_JSON).read_text())
    rec["history"] = rec["history"][:1]
    (run_dir / RUN_JSON).write_text(json.dumps(rec))
    n = len(fake_sessions)
    res = _run(run_inputs, run_dir, max_iterations=2)
    assert fake_sessions[n:] == [run_dir / "session_2.mcap"] and res["iterations"] == 2


def test_converged_run_returns_immediately(tmp_path: Path, run_inputs, fake_sessions):
    run_dir = tmp_path / "run"
    res = _run(run_inputs, run_dir, max_iterations=5, tolerance_deg=40.0, stop_window=1)
    assert res["converged"] is True and res["iterations"] == 1
    assert not (run_dir / "session_2.mcap").exists()
    again = _run(run_inputs, run_dir, max_iterations=5, tolerance_deg=40.0, stop_window=1)
    assert again == res and len(fake_sessions) == 1
    assert read_run(run_dir)["converged"] is True


def test_stop_window_needs_consecutive_converged_sessions(tmp_path: Path, run_inputs,
                                                         fake_sessions):
    """The default stop rule: three sessions in a row below the tolerance."""
    res = _run(run_inputs, tmp_path / "w3", max_iterations=5, tolerance_deg=40.0)
    assert res["converged"] is True and res["iterations"] == 3
    rec = read_run(tmp_path / "w3")
    assert rec["parameters"]["stop_window"] == 3 and rec["converged"] is True
    assert [h["converged"] for h in rec["history"]] == [True, True, True]
    # not converged while fewer than the window, whatever each session says
    res = _run(run_inputs, tmp_path / "w4", max_iterations=2, tolerance_deg=40.0,
               stop_window=4)
    assert res["converged"] is False and res["iterations"] == 2
    # a run written before --stop-window existed resumes as the paper's rule (window 1)
    run_dir = tmp_path / "old"
    _run(run_inputs, run_dir, max_iterations=5, tolerance_deg=40.0, stop_window=1)
    rec = json.loads((run_dir / RUN_JSON).read_text())
    del rec["parameters"]["stop_window"]
    (run_dir / RUN_JSON).write_text(json.dumps(rec))
    n = len(fake_sessions)
    again = _run(run_inputs, run_dir, max_iterations=5, tolerance_deg=40.0, stop_window=1)
    assert again["converged"] is True and len(fake_sessions) == n
    with pytest.raises(ParameterError, match=r"\(stop_window\)"):
        _run(run_inputs, run_dir, max_iterations=5, tolerance_deg=40.0)


def test_run_converged_rule():
    h = [{"converged": c, "rmse_deg": {"J1": 1.0}} for c in (True, False, True, True)]
    assert run_converged(h, 1) and run_converged(h, 2)
    assert not run_converged(h, 3) and not run_converged(h, 5)
    assert not run_converged([], 1)
    # the progress bar shows the run of converged sessions against the window
    assert _postfix(h, 3) == {"J1": "1.00°", "below": "2/3"}
    assert _postfix(h[:2], 3)["below"] == "0/3" and _postfix(h, 1)["below"] == "1/1"


def test_parameter_or_input_mismatch_is_refused(tmp_path: Path, run_inputs, fake_sessions):
    run_dir = tmp_path / "run"
    _run(run_inputs, run_dir, max_iterations=1)
    for kw in ({"seed": 1}, {"weight": 2.0}, {"tolerance_deg": 1.0}, {"timing": "plan"},
               {"band_width": "updated"}):
        with pytest.raises(ParameterError, match="choose another run directory"):
            _run(run_inputs, run_dir, max_iterations=2, **kw)
    other = tmp_path / "other_promp.mcap"
    pipeline.fit_promp_stage(run_inputs["demos"], other, n_bases=8)
    with pytest.raises(ParameterError, match="input promp"):
        _run({**run_inputs, "promp": other}, run_dir, max_iterations=2)
    with pytest.raises(ParameterError, match="patient"):
        iterate(run_inputs["promp"], run_inputs["grader"], run_inputs["friction"], "spasm",
                run_dir, max_iterations=2, progress=False)
    assert len(fake_sessions) == 1 and read_run(run_dir)["iterations"] == 1


def test_run_from_before_band_width_resumes_as_updated(tmp_path: Path, run_inputs,
                                                      fake_sessions):
    run_dir = tmp_path / "run"
    _run(run_inputs, run_dir, max_iterations=1, band_width="updated")
    rec = json.loads((run_dir / "run.json").read_text())
    assert rec["parameters"]["band_width"] == "updated"
    del rec["parameters"]["band_width"]  # a run.json written before --band-width existed
    (run_dir / "run.json").write_text(json.dumps(rec))
    with pytest.raises(ParameterError, match=r"\(band_width\)"):
        _run(run_inputs, run_dir, max_iterations=2)
    assert _run(run_inputs, run_dir, max_iterations=2, band_width="updated")["iterations"] == 2
    assert load_promp(run_dir / "promp_2.mcap").model.band_Sigma_w is None


def test_run_from_before_timing_resumes_as_plan(tmp_path: Path, run_inputs, fake_sessions):
    run_dir = tmp_path / "run"
    _run(run_inputs, run_dir, max_iterations=1, timing="plan")
    rec = json.loads((run_dir / "run.json").read_text())
    del rec["parameters"]["timing"]  # a run.json written before --timing existed
    (run_dir / "run.json").write_text(json.dumps(rec))
    with pytest.raises(ParameterError, match=r"\(timing\)"):
        _run(run_inputs, run_dir, max_iterations=2)
    assert _run(run_inputs, run_dir, max_iterations=2, timing="plan")["iterations"] == 2


@pytest.mark.parametrize("kw, match", [
    ({"max_iterations": 0}, "--max-iterations"),
    ({"tolerance_deg": 0.0}, "--tolerance-deg"),
    ({"tolerance_deg": float("nan")}, "--tolerance-deg"),
    ({"repetitions": 0}, "--repetitions"),
    ({"forgetting": 1.5}, "--forgetting"),
    ({"timing": "wallclock"}, "--timing"),
    ({"stop_window": 0}, "--stop-window"),
    ({"band_width": "wide"}, "--band-width"),
])
def test_bad_parameters(tmp_path: Path, run_inputs, fake_sessions, kw, match):
    with pytest.raises(ParameterError, match=match):
        _run(run_inputs, tmp_path / "run", **kw)
    assert not (tmp_path / "run").exists() and not fake_sessions


def test_bad_inputs_and_directories(tmp_path: Path, run_inputs, fake_sessions):
    with pytest.raises(InputFileError, match="no such grader"):
        _run({**run_inputs, "grader": tmp_path / "none.mcap"}, tmp_path / "run")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputFileError, match="is a file"):
        _run(run_inputs, tmp_path / "afile")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(OutputFileError, match="not empty"):
        _run(run_inputs, busy)
    assert (busy / "notes.txt").exists() and not fake_sessions


def test_real_sessions_iterate_resume_and_report(tmp_path: Path, run_inputs):
    """The real closed loop (about 3 s per session on this machine): one iteration, then
    the same run directory resumed to a second one (only iteration 2 runs: iteration 1's
    record and models are untouched), then the report."""
    from exocli.impedance import WeightingFunction
    from exocli.report import make_report

    run_dir = tmp_path / "run"
    res = _run(run_inputs, run_dir, max_iterations=1)
    assert res["iterations"] == 1
    assert all(np.isfinite(v) for v in res["rmse_deg_history"][0].values())
    h = read_run(run_dir)["history"][0]
    w_lo, w_hi = WeightingFunction().bounds  # 6 and 15: the session's w lies in between
    assert np.isfinite(h["mean_abs_tau_e_nm"]) and w_lo <= h["mean_w"] <= w_hi
    assert set(h["mean_abs_tau_e_per_joint_nm"]) == {"J1", "J2", "J4"}
    # --timing patient (default): the one update re-timed the model to the patient's
    # estimated duration (damped-elbow is slower than his template: longer)
    d0 = load_promp(run_dir / "promp_0.mcap").model.duration_mean
    upd = read_mcap(run_dir / "promp_1.mcap").messages["/promp/update"][0][1]
    assert upd["time_scale"] > 1.0 and upd["time_scale_used"] and upd["duration_s"] > d0
    assert h["model_duration_s"] == load_promp(run_dir / "promp_1.mcap").model.duration_mean
    assert h["model_duration_s"] == pytest.approx(upd["duration_s"], rel=1e-12)
    # resume: iteration 2 from promp_1, iteration 1 kept as it was
    first_model = (run_dir / "promp_1.mcap").read_bytes()
    first_session = (run_dir / "session_1.mcap").read_bytes()
    res2 = _run(run_inputs, run_dir, max_iterations=2)
    assert res2["iterations"] == 2
    assert res2["rmse_deg_history"][0] == res["rmse_deg_history"][0]
    hist = read_run(run_dir)["history"]
    assert [x["iteration"] for x in hist] == [1, 2] and hist[0] == h
    assert (run_dir / "promp_1.mcap").read_bytes() == first_model
    assert (run_dir / "session_1.mcap").read_bytes() == first_session
    assert (run_dir / "promp_2.mcap").is_file() and (run_dir / "session_2.mcap").is_file()
    assert load_promp(run_dir / "promp_2.mcap").updates == 2
    assert w_lo <= hist[1]["mean_w"] <= w_hi
    rep = make_report(run_dir, tmp_path / "report", compare=True, compare_trials=2)
    assert (tmp_path / "report" / "compare_individualized.mcap").is_file()
    for side in ("original", "individualized"):
        assert w_lo <= rep["comparison"][side]["mean_w"] <= w_hi


def test_real_iterate_without_grader_runs_at_fixed_impedance(tmp_path: Path, run_inputs):
    """No grader: every session at s = 0, w = w(0) (fixed impedance); report still works."""
    from exocli.impedance import WeightingFunction
    from exocli.report import make_report

    run_dir = tmp_path / "run"
    res = iterate(run_inputs["promp"], None, run_inputs["friction"], "damped-elbow", run_dir,
                  max_iterations=1, progress=False)
    assert res["iterations"] == 1
    rec = read_run(run_dir)
    assert rec["inputs"]["grader"] is None
    assert rec["history"][0]["mean_w"] == pytest.approx(float(WeightingFunction()(0.0)))
    rep = make_report(run_dir, tmp_path / "report", compare=True, compare_trials=2)
    for side in ("original", "individualized"):
        assert rep["comparison"][side]["mean_w"] == pytest.approx(
            float(WeightingFunction()(0.0)))


def test_killed_real_iterate_resumes_to_the_uninterrupted_result(tmp_path: Path, run_inputs):
    """``exo iterate`` in a subprocess, killed (SIGKILL) after its first complete iteration,
    then run again: the same decoded models and RMSE history as an uninterrupted run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    exe = [sys.executable, "-m", "exocli.cli"]

    def cmd(run_dir: Path) -> list[str]:
        return [*exe, "iterate", "--promp", str(run_inputs["promp"]), "--grader",
                str(run_inputs["grader"]), "--friction", str(run_inputs["friction"]),
                "--patient", "damped-elbow", "-d", str(run_dir), "--max-iterations", "3",
                "--tolerance-deg", "0.01", "--json", "-q"]

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd(killed), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (killed / "run.json").is_file() and read_run(killed)["history"]:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(read_run(killed)["history"]) == 1
    again = subprocess.run(cmd(killed), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    whole = subprocess.run(cmd(tmp_path / "whole"), capture_output=True, text=True,
                           timeout=600)
    assert whole.returncode == 0, whole.stderr
    a, b = json.loads(again.stdout), json.loads(whole.stdout)
    assert a["iterations"] == b["iterations"] == 3
    assert a["rmse_deg_history"] == b["rmse_deg_history"]
    for k in range(4):
        ma = load_promp(killed / f"promp_{k}.mcap").model.to_arrays()
        mb = load_promp(tmp_path / "whole" / f"promp_{k}.mcap").model.to_arrays()
        assert ma.keys() == mb.keys()
        for key in ma:
            np.testing.assert_array_equal(ma[key], mb[key], err_msg=f"promp_{k} {key}")

def test_tau_summary_reads_both_summary_layouts():
    assert tau_summary({"mean_abs_tau_e_nm": 2.0, "mean_abs_tau_e_per_joint_nm": {"J1": 1.0,
                                                                                  "J2": 3.0}}
                       ) == (2.0, {"J1": 1.0, "J2": 3.0})
    assert tau_summary({"mean_abs_tau_e_nm": {"J1": 1.0, "J2": 3.0}}) == (2.0, {"J1": 1.0,
                                                                                "J2": 3.0})
    overall, per = tau_summary({})
    assert np.isnan(overall) and per == {}
