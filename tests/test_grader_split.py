"""Leave-subjects-out calibration of the grader: the split, its record, its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.demos import Demonstration, write_demonstration
from exocli.errors import ModelError
from exocli.grader import subject_split
from exocli.mcapio import McapWriter
from exocli.pipeline import demo_subjects, inspect_file, load_grader
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

runner = CliRunner()


def _people(n_people: int, per: int = 2, seed: int = 5) -> list[Demonstration]:
    demos = synthetic_demos(n_people * per, seed=seed)
    return [Demonstration(**{**d.__dict__, "subject": f"S{k // per + 1}"})
            for k, d in enumerate(demos)]


def test_subject_split_holds_out_whole_people():
    names = [f"S{k}" for k in range(1, 9)] * 3
    train, cal = subject_split(names, 0.25, seed=4)
    assert len(cal) == 2 and len(train) == 6
    assert set(train) | set(cal) == set(names) and not set(train) & set(cal)
    assert subject_split(names, 0.25, seed=4) == (train, cal)  # seeded
    assert {tuple(subject_split(names, 0.25, seed=s)[1]) for s in range(6)} != {tuple(cal)}
    # never all of them, never none
    assert len(subject_split(["a", "b"], 0.9, 0)[0]) == 1
    assert len(subject_split(["a", "b", "c"], 0.01, 0)[1]) == 1
    with pytest.raises(ModelError, match="at least 2 subjects"):
        subject_split(["a", "a"], 0.25, 0)


def test_session_files_name_their_person_by_subject_and_seed(tmp_path: Path):
    demos = _people(1, per=2)
    path = tmp_path / "s.mcap"
    with McapWriter(path, parameters={"stage": "run-session", "subject": 4},
                    seeds={"seed": 7}) as w:
        start = 0
        for i, d in enumerate(demos):
            start = write_demonstration(w, i, Demonstration(**{**d.__dict__,
                                                               "subject": "patient"}), start)
    assert demo_subjects(path, demos) == ["S5@7", "S5@7"]
    rec = write_demo_file(tmp_path / "r.mcap", _people(2))
    assert demo_subjects(rec, _people(2)) == ["S1@0", "S1@0", "S2@0", "S2@0"]


def test_train_grader_calibrates_on_held_out_people(tmp_path: Path):
    f = write_demo_file(tmp_path / "d.mcap", _people(4))
    out = tmp_path / "g.mcap"
    r = runner.invoke(app, ["train-grader", str(f), "-o", str(out), "--epochs", "6",
                            "--split", "subjects", "--json", "-q"])
    assert r.exit_code == 0, r.stderr
    sp = json.loads(r.stdout)["split"]
    assert sp["by"] == "subjects" and len(sp["calibration_subjects"]) == 1
    assert len(sp["train_subjects"]) == 3
    assert not set(sp["train_subjects"]) & set(sp["calibration_subjects"])
    assert set(sp["calibration_exceedance"]) == set(sp["calibration_subjects"])
    # one held-out person of 2 demonstrations: his own samples are the calibration set
    model = load_grader(out)
    assert model.split == sp
    assert model.n_held_out_samples == sum(len(d.t) for d in _people(4) if d.subject
                                           == sp["calibration_subjects"][0].split("@")[0])
    (ex,) = sp["calibration_exceedance"].values()
    assert ex == pytest.approx(model.held_out_exceed_fraction)
    meta = inspect_file(out)["models"][0]["meta"]
    assert meta["split"] == sp  # exo inspect shows it
    # split by demonstrations: everyone trains and calibrates
    out2 = tmp_path / "g2.mcap"
    r = runner.invoke(app, ["train-grader", str(f), "-o", str(out2), "--epochs", "6",
                            "--json", "-q"])  # the default
    assert r.exit_code == 0, r.stderr
    sp2 = json.loads(r.stdout)["split"]
    assert sp2["by"] == "demonstrations" and len(sp2["train_subjects"]) == 4
    a, b = load_grader(out).to_arrays(), load_grader(out2).to_arrays()
    assert not np.array_equal(a["w/enc0_W"], b["w/enc0_W"])


def test_train_grader_split_errors(tmp_path: Path):
    one = write_demo_file(tmp_path / "one.mcap", _people(1, per=3))
    out = tmp_path / "g.mcap"
    r = runner.invoke(app, ["train-grader", str(one), "-o", str(out), "--split", "subjects",
                            "-q"])
    _assert_clean_failure(r, out, "at least 2 people")
    r = runner.invoke(app, ["train-grader", str(one), "-o", str(out), "--split", "x", "-q"])
    _assert_clean_failure(r, out, "--split")
    r = runner.invoke(app, ["train-grader", str(one), "-o", str(out), "--epochs", "3", "-q"])
    assert r.exit_code == 0, r.stderr
