"""`exocli.report.make_report`: figures, report.md, Table II, comparison runs, bad input.

The run directory is made by :func:`exocli.runs.iterate` with the fake session stage of
tests/test_iterate.py (the real closed loop takes minutes per session).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import pytest

from exocli import pipeline
from exocli.errors import InputFileError, ParameterError
from exocli.report import (
    PAPER,
    compare_models,
    friction_table,
    make_report,
    per_trial_lower,
    profiles_summary,
)
from exocli.runs import iterate
from tests.test_iterate import fake_session_stage, run_inputs  # noqa: F401 (fixture)

FIGURES = ("rmse_vs_iteration", "fig6_promp", "fig9_trajectories", "fig7_session",
           "fig10_comparison")
FRICTION_FIGURES = ("friction_convergence", "friction_curves", "friction_tracking")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, run_inputs) -> Path:  # noqa: F811
    d = tmp_path_factory.mktemp("report") / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(pipeline, "run_session_stage", fake_session_stage)
    try:
        iterate(run_inputs["promp"], run_inputs["grader"], run_inputs["friction"],
                "damped-elbow", d, max_iterations=2, progress=False)
    finally:
        mp.undo()
    return d


def test_report_writes_every_figure_and_the_numbers(tmp_path: Path, run_dir: Path,
                                                    run_inputs):  # noqa: F811
    out = tmp_path / "report"
    res = make_report(run_dir, out, friction_path=run_inputs["friction"],
                      demos_path=run_inputs["demos"], compare=False)
    for name in FIGURES + FRICTION_FIGURES:
        assert (out / f"{name}.png").stat().st_size > 10_000, name
        assert (out / f"{name}.pdf").stat().st_size > 1_000, name
        assert str(out / f"{name}.png") in res["files"]
    assert not (out / "promp_fig6.png").exists()  # renamed to fig6_promp
    assert res["iterations"] == 2 and res["converged"] is False
    assert len(res["rmse_deg_history"]) == 2
    md = (out / "report.md").read_text()
    assert str(out / "report.md") in res["files"]
    assert "Iterations: **2**" in md
    assert "converged (every joint's RMSE < 2 deg in 3 sessions in a row): **no**" in md
    assert "stop window 3" in md and "| below 2 deg |" in md
    assert "band width fitted" in md
    for name in FIGURES + FRICTION_FIGURES:
        assert f"]({name}.png)" in md and f"({name}.pdf)" in md
    assert "compare=False" in md
    # every measured number is printed next to the paper's
    te = res["friction"]["tracking_error_rad"]
    assert f"{te['with']:.4f} | {PAPER['tracking_error_with_rad']}" in md
    assert f"{te['without']:.4f} | {PAPER['tracking_error_without_rad']}" in md
    assert str(PAPER["demonstrations_to_converge"]) in md
    for j, v in res["rmse_deg_history"][-1].items():
        assert f"{j} {v:.3f}" in md
    cmp_ = res["comparison"]
    assert cmp_["sessions"]["original"].endswith("session_1.mcap")
    assert cmp_["sessions"]["individualized"].endswith("session_2.mcap")
    assert f"{cmp_['original']['mean_w']:.3f} | {cmp_['individualized']['mean_w']:.3f}" in md
    # the fake patient: the second session is planned closer to the patient
    assert "| mean w [-] |" in md and re.search(r"RMSE J4 \[deg\].*\| yes \| lower \|", md)
    # Table II: identified vs true (the plant attached to the friction file)
    p = res["friction"]["params"]
    assert set(p) == {"J1", "J2", "J4"}
    assert p["J1"]["true"] == pytest.approx(list(PAPER["friction"]["J1"]))
    assert "| J4 | " in md and "16.428" in md
    json.dumps(res)  # JSON-ready
    stored = json.loads((out / "report.json").read_text())
    assert stored["patient"] == "damped-elbow" and stored["iterations"] == 2
    assert stored["comparison"]["original"]["mean_w"] == pytest.approx(
        cmp_["original"]["mean_w"])
    # the table over profiles (make profiles): one row per report, measured numbers
    table = profiles_summary([out, out])
    rows = [r for r in table.splitlines() if r.startswith("| damped-elbow | 0 |")]
    assert len(rows) == 2 and f"| 0 | 2 | no | {res['final_max_rmse_deg']:.2f} |" in rows[0]
    assert "| damped-elbow | 2 | " in table  # two reports of one patient: the seed count
    assert stored["seed"] == 0 and stored["subject"] == 0
    o, i = cmp_["original"], cmp_["individualized"]
    assert f"{o['mean_w']:.2f} -> {i['mean_w']:.2f}" in rows[0]
    with pytest.raises(InputFileError, match="report.json"):
        profiles_summary([tmp_path])


def test_compare_models_runs_both_models_on_the_same_patient(
        tmp_path: Path, run_dir: Path, monkeypatch: pytest.MonkeyPatch,
        run_inputs: dict[str, Path]):  # noqa: F811
    calls: list[dict[str, Any]] = []

    def fake(*args: Any, **kwargs: Any) -> dict[str, Any]:
        calls.append({"promp": Path(args[0]).name, "patient": args[3], **kwargs})
        return fake_session_stage(*args, **kwargs)

    monkeypatch.setattr(pipeline, "run_session_stage", fake)
    res = make_report(run_dir, tmp_path / "r", compare=True, mpc_trials=0)
    assert [c["promp"] for c in calls] == ["promp_0.mcap", "promp_2.mcap"]
    assert {c["seed"] for c in calls} == {0} and {c["patient"] for c in calls} == {"damped-elbow"}
    assert res["comparison"]["sessions"]["individualized"].endswith("compare_individualized.mcap")
    assert (tmp_path / "r" / "compare_original.mcap").is_file()
    assert "same patient" in (tmp_path / "r" / "report.md").read_text()
    assert res["friction"] is None
    # five new trials of the patient, after the run's two sessions, for both models
    assert {c["repetitions"] for c in calls} == {5} and {c["first_repetition"] for c in calls} \
        == {2}
    compare_models(run_dir, tmp_path / "r")  # made from the same models: reused
    assert len(calls) == 2
    compare_models(run_dir, tmp_path / "r", trials=2)  # another number of trials: redone
    assert len(calls) == 4 and calls[-1]["repetitions"] == 2
    # the run continued by one session: both comparisons are made again, on the trials
    # after session 3 (promp_0 is the same file, but its comparison ran on those after 2)
    longer = tmp_path / "run3"
    shutil.copytree(run_dir, longer)
    iterate(run_inputs["promp"], run_inputs["grader"], run_inputs["friction"], "damped-elbow",
            longer, max_iterations=3, progress=False)
    shutil.copytree(tmp_path / "r", tmp_path / "r3")
    n = len(calls)
    compare_models(longer, tmp_path / "r3", trials=2)
    assert len(calls) == n + 2 and {c["first_repetition"] for c in calls[-2:]} == {3}
    compare_models(longer, tmp_path / "r3", trials=2)  # and then reused
    assert len(calls) == n + 2
    with pytest.raises(ParameterError, match="compare-trials"):
        make_report(run_dir, tmp_path / "r0", compare_trials=0)
    assert not (tmp_path / "r0").exists()


def test_report_runs_every_impaired_profile_with_the_mpc_on_and_off(
        tmp_path: Path, run_dir: Path, monkeypatch: pytest.MonkeyPatch):
    calls: list[dict[str, Any]] = []

    def fake(*args: Any, **kwargs: Any) -> dict[str, Any]:
        calls.append({"promp": Path(args[0]).name, "patient": args[3],
                      "out": Path(args[4]).name, **kwargs})
        return fake_session_stage(*args, **kwargs)

    monkeypatch.setattr(pipeline, "run_session_stage", fake)
    out = tmp_path / "r"
    res = make_report(run_dir, out, compare=True, compare_trials=1)
    onoff = [c for c in calls if c["out"].startswith("mpc_")]
    assert len(onoff) == 8  # four impaired profiles, MPC on and off
    assert {c["patient"] for c in onoff} == {"damped-elbow", "spasm", "spastic-elbow",
                                             "weak-shoulder"}
    assert {c["promp"] for c in onoff} == {"promp_2.mcap"}  # the final model
    # the same trials: seed, subject, trials and first trial equal with the MPC on and off
    assert {(c["seed"], c["subject"], c["repetitions"], c["first_repetition"])
            for c in onoff} == {(0, 0, 2, 2)}
    assert sorted(c["adjust"] for c in onoff) == [False] * 4 + [True] * 4
    assert set(res["mpc_on_off"]) == {"damped-elbow", "spasm", "spastic-elbow",
                                      "weak-shoulder"}
    md = (out / "report.md").read_text()
    assert "| profile | trials | MPC on | MPC off | lower with the MPC |" in md
    row = res["mpc_on_off"]["spasm"]
    assert f"| spasm | 2 | {row['unsafe_on']:.3f} | {row['unsafe_off']:.3f} |" in md
    # the fake sessions carry no forecast channel: no figure, and the report says so
    assert res["score_forecast"] == {} and not (out / "score_forecast.png").exists()
    assert "is not measured" in md
    make_report(run_dir, out, compare=True, compare_trials=1)  # the same inputs: reused
    assert len([c for c in calls if c["out"].startswith("mpc_")]) == 8
    with pytest.raises(ParameterError, match="mpc_trials"):
        make_report(run_dir, tmp_path / "r1", mpc_trials=-1)
    assert not (tmp_path / "r1").exists()


def test_missing_run_dir_or_run_json(tmp_path: Path, run_dir: Path):
    with pytest.raises(InputFileError, match="exo iterate"):
        make_report(tmp_path / "none", tmp_path / "r")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputFileError, match=r"run\.json.*exo iterate"):
        make_report(empty, tmp_path / "r")
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    (broken / "session_2.mcap").unlink()
    with pytest.raises(InputFileError, match="session_2.mcap"):
        make_report(broken, tmp_path / "r", compare=False)


def test_friction_table_truth_from_a_plant_file(tmp_path: Path, run_inputs):  # noqa: F811
    from exocli.sim.params import DEFAULT_PLANT

    table = friction_table(run_inputs["friction"], plant_path=DEFAULT_PLANT)
    assert table["params"]["J4"]["true"] == pytest.approx(list(PAPER["friction"]["J4"]))
    assert table["tracking_error_rad"]["with"] < table["tracking_error_rad"]["without"]
    with pytest.raises(InputFileError, match="no such plant file"):
        friction_table(run_inputs["friction"], plant_path=tmp_path / "none.toml")


def test_per_trial_lower_counts_paired_trials():
    def rep(r1: float, r4: float, tau: float, w: float) -> dict[str, Any]:
        return {"rmse_deg": {"J1": r1, "J4": r4}, "mean_abs_tau_e_nm": tau, "mean_w": w}

    orig = {"per_repetition": [rep(1, 4, 6, 10), rep(1, 3, 5, 9), rep(2, 1, 4, 8)]}
    ind = {"per_repetition": [rep(1, 3, 6.5, 9), rep(3.5, 2, 4, 9), rep(1, 1.5, 3, 7)]}
    # largest joint: 4 -> 3 lower, 3 -> 3.5 not, 2 -> 1.5 lower; equal w is not lower
    assert per_trial_lower(orig, ind) == {"trials": 3, "max_rmse_deg": 2,
                                          "mean_abs_tau_e_nm": 2, "mean_w": 2}
    assert per_trial_lower({}, ind) is None  # a summary of an older version
    assert per_trial_lower(orig, {"per_repetition": ind["per_repetition"][:2]}) is None


def _fake_report(d: Path, patient: str, seed: int, orig: tuple[float, float, float],
                 ind: tuple[float, float, float]) -> Path:
    d.mkdir(parents=True)

    def m(v: tuple[float, float, float]) -> dict[str, Any]:
        return {"rmse_deg": {"J1": v[0] / 2, "J4": v[0]}, "mean_abs_tau_e_nm": v[1],
                "mean_w": v[2]}

    (d / "report.json").write_text(json.dumps({
        "patient": patient, "seed": seed, "iterations": 3, "converged": True,
        "final_max_rmse_deg": 1.5, "comparison": {"original": m(orig), "individualized": m(ind),
                                                  "per_trial": None}}))
    return d


def test_profiles_summary_counts_the_seeds_of_each_patient(tmp_path: Path):
    """make robustness: one row per (patient, seed) and, with several seeds of a patient,
    the number of seeds in which the individualized model is lower on each measure."""
    dirs = [_fake_report(tmp_path / "a0", "spasm", 0, (3, 2.0, 7), (2, 2.1, 6.9)),
            _fake_report(tmp_path / "a1", "spasm", 1, (3, 2.0, 7), (3.5, 1.9, 6.5)),
            _fake_report(tmp_path / "a2", "spasm", 2, (3, 2.0, 7), (2, 1.5, 6.0)),
            _fake_report(tmp_path / "b0", "weak-shoulder", 0, (3, 2, 7), (2, 1, 6))]
    text = profiles_summary(dirs)
    assert "| spasm | 1 | 3 | yes | 1.50 | 3.00 -> 3.50 (not lower) |" in text
    assert "| spasm | 3 | 2/3 | 2/3 | 3/3 | 1/3 |" in text
    assert "| weak-shoulder | 1 | 1/1 | 1/1 | 1/1 | 1/1 |" in text
    # one seed per patient (make profiles): no count table
    assert "seeds" not in profiles_summary(dirs[:1] + dirs[3:])


def test_report_converged_follows_the_stop_window(tmp_path: Path, run_inputs):  # noqa: F811
    """Every session below a loose tolerance: converged only once the window is full; a
    run.json with a nonsense window is refused before anything is written."""
    mp = pytest.MonkeyPatch()
    mp.setattr(pipeline, "run_session_stage", fake_session_stage)
    try:
        for window, its in ((3, 2), (2, 2)):
            d = tmp_path / f"w{window}"
            iterate(run_inputs["promp"], run_inputs["grader"], run_inputs["friction"],
                    "damped-elbow", d, max_iterations=its, tolerance_deg=40.0,
                    stop_window=window, progress=False)
            res = make_report(d, tmp_path / f"rep{window}", compare=False)
            assert res["converged"] is (window <= its), window
            md = (tmp_path / f"rep{window}" / "report.md").read_text()
            assert f"in {window} sessions in a row): **{'yes' if window <= its else 'no'}**" in md
    finally:
        mp.undo()
    rec = json.loads((tmp_path / "w2" / "run.json").read_text())
    rec["parameters"]["stop_window"] = 0
    (tmp_path / "w2" / "run.json").write_text(json.dumps(rec))
    with pytest.raises(InputFileError, match="stop_window 0"):
        make_report(tmp_path / "w2", tmp_path / "bad", compare=False)
    assert not (tmp_path / "bad").exists()
