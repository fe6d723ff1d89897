"""The report's learning-settings section: the gap arithmetic and the side-by-side table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from exocli.errors import InputFileError
from exocli.promp import updates_needed
from exocli.report_settings import gap_closed, read_beside, settings_markdown


def test_gap_closed_is_the_papers_one_more_demonstration():
    # forgetting 1, weight 1: the remaining gap after k updates is n0 / (n0 + k)
    for n0, k in ((7, 1), (7, 36), (21, 36)):
        assert gap_closed(n0, k) == pytest.approx(1 - n0 / (n0 + k), rel=1e-12)
    assert gap_closed(7, 0) == 0.0
    # forgetting: the effective count tends to w / (1 - lambda), so the gap closes faster
    assert gap_closed(21, 10, forgetting=0.8) > gap_closed(21, 10)
    # the same recursion as updates_needed: its count is the first k reaching the target
    k = updates_needed(5.0, 2.0, n0=7)
    assert 1 - gap_closed(7, k) <= 0.4 < 1 - gap_closed(7, k - 1)


def _res(preset: str, n0: int, hist: list[float], fig: tuple[float, ...]) -> dict:
    side = {"rmse_deg": {"J1": fig[0]}, "mean_abs_tau_e_nm": fig[2], "mean_w": fig[4]}
    indiv = {"rmse_deg": {"J1": fig[1]}, "mean_abs_tau_e_nm": fig[3], "mean_w": fig[5]}
    return {"run_dir": f"run_{preset}", "iterations": len(hist), "converged": hist[-1] < 2,
            "rmse_deg_history": [{"J1": h} for h in hist],
            "comparison": {"original": side, "individualized": indiv},
            "settings": {"preset": preset, "initial_demos": n0, "weight": 1.0,
                         "forgetting": 1.0 if preset == "paper" else 0.8,
                         "stop_window": 1 if preset == "paper" else 3,
                         "band_width": "updated" if preset == "paper" else "fitted",
                         "timing": "patient",
                         "grader": {"grader": "g.mcap", "state_weight": 0.0,
                                    "torque_weight": 1.0,
                                    "split": {"by": "subjects", "train_subjects": ["a", "b"],
                                              "calibration_subjects": ["c"],
                                              "calibration_exceedance": {"c": 0.0125}}}}}


def test_settings_table_side_by_side(tmp_path: Path):
    default = _res("default", 21, [5.0, 3.0, 1.9, 1.8, 1.7], (5, 1.5, 4, 3, 9, 8))
    paper = _res("paper", 7, [5.2, 4.0, 1.9], (5.2, 1.9, 4.1, 3.5, 9.1, 8.5))
    (tmp_path / "report.json").write_text(json.dumps(paper))
    lines = settings_markdown(default, read_beside(tmp_path))
    text = "\n".join(lines)
    assert "## Learning settings" in text
    row = {ln.split(" | ")[0]: ln for ln in lines if ln.startswith("| ")}
    assert row["| preset"] == "| preset | default | paper |"
    assert row["| initial demonstrations n_0"].endswith("| 21 | 7 |")
    assert row["| iterations (converged)"].endswith("| 5 (yes) | 3 (yes) |")
    assert "3 sessions in a row" in row["| stop rule"] and "the first session" in row[
        "| stop rule"]
    assert "held-out c; above the threshold c 1.2 %" in row["| grader"]
    # 7 demonstrations, 3 updates, nothing forgotten: 3 / 10 of the gap, first update 1/8
    assert row["| gap to a fixed patient closed by the updates (first update)"].endswith(
        "| 30 % (1 / 8) |")
    assert "| 5.000 -> 1.500 | 5.200 -> 1.900 |" in text
    assert "- this run: 5.00, 3.00, 1.90, 1.80, 1.70" in text
    # one column without --beside
    assert settings_markdown(default, None)[3] == "| | this run |"


def test_beside_needs_a_report_of_this_version(tmp_path: Path):
    with pytest.raises(InputFileError, match="missing or not JSON"):
        read_beside(tmp_path)
    (tmp_path / "report.json").write_text(json.dumps({"comparison": {}}))
    with pytest.raises(InputFileError, match="no learning settings"):
        read_beside(tmp_path)
