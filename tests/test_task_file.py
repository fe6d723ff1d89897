"""The task from the input (exocli.taskfile): exo record --task FILE, the task stored with
the plan by fit-promp and kept by update-promp, run-session / iterate --task."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.demos import load_demonstrations
from exocli.mcapio import read_mcap
from exocli.pipeline import load_promp
from exocli.sim.patients import Patient, load_profile
from exocli.sim.tasks import TASKS, TrajectoryTask, session_task
from exocli.taskfile import load_demos_and_task, read_task
from tests.conftest import JOINTS, synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

runner = CliRunner()


def _ok(args: list[str]) -> None:
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.stderr


def _wipe(path: Path) -> Path:
    """Three imported-like (source csv) demonstrations of a task 'wipe'."""
    demos = [dataclasses.replace(d, task="wipe", source="csv")
             for d in synthetic_demos(3, seed=7)]
    return write_demo_file(path, demos)


@pytest.fixture(scope="module")
def wipe(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("wipe")
    demos = _wipe(d / "wipe.mcap")
    promp = d / "wipe_promp.mcap"
    _ok(["fit-promp", str(demos), "-o", str(promp)])
    rec = d / "rec.mcap"
    _ok(["record", "--task", str(demos), "-o", str(rec), "--subjects", "2", "--repetitions",
         "1", "--seed", "3", "--quiet"])
    return {"demos": demos, "promp": promp, "rec": rec}


def test_fit_promp_stores_the_demonstrations_mean_movement(wipe):
    loaded = load_promp(wipe["promp"])
    task = loaded.movement
    assert isinstance(task, TrajectoryTask) and task.name == "wipe" and loaded.task == "wipe"
    assert task.duration == pytest.approx(loaded.model.duration_mean)
    z = np.linspace(0.0, 1.0, 51)
    mean, _ = loaded.model.mean_trajectory(z * loaded.model.duration_mean)
    np.testing.assert_allclose(task.evaluate(z)[0], mean, atol=1e-9)
    # run-session --task plan: the stored movement
    assert session_task(loaded.model, loaded.task, "plan", movement=task) == ("wipe", task)


def test_record_performs_the_task_of_a_demonstration_file(wipe):
    f = read_mcap(wipe["rec"])
    stored = read_task(f)
    plan = load_promp(wipe["promp"])
    # the recording stores the task its subjects performed: the demonstrations' mean
    assert stored is not None and stored.name == "wipe"
    np.testing.assert_allclose(stored.table_q, plan.movement.table_q, atol=1e-12)
    assert f.provenance["parameters"]["task"] == "wipe"
    assert any(Path(k).name == "wipe.mcap" for k in f.provenance["inputs_sha256"])
    demos = load_demonstrations(wipe["rec"])
    assert [d.task for d in demos] == ["wipe", "wipe"]
    # the simulated subjects' intent: around the demonstrated movement, each his own style
    intent = {m["demo"]: [] for _, m in f.messages["/demos"]}
    for _, m in f.messages["/sim/intent"]:
        intent[m["demo"]].append(m["position"])
    for k, d in enumerate(demos):
        qi = np.asarray(intent[k])
        t = d.t[: len(qi)]
        p = Patient(k, stored, seed=3, repetition=0, joint_names=JOINTS,
                    profile=load_profile("healthy"))
        mean, _ = plan.model.mean_trajectory(np.clip(t / p.duration, 0, 1)
                                             * plan.model.duration_mean)
        for j in range(3):
            assert np.corrcoef(qi[:, j], mean[:, j])[0, 1] > 0.97
        assert np.abs(qi - mean).max() < 0.35
        # and the robot followed it (transparent mode)
        assert np.rad2deg(np.sqrt(np.mean((d.q[: len(qi)] - qi) ** 2, axis=0))).max() < 5.0
    assert demos[0].duration != demos[1].duration


def test_the_task_goes_from_recording_to_plan_and_through_updates(wipe, tmp_path: Path):
    # fit-promp on the recording keeps the recorded task, not the mean of its two
    # demonstrations
    promp = tmp_path / "rec_promp.mcap"
    _ok(["fit-promp", str(wipe["rec"]), "-o", str(promp)])
    _, stored = load_demos_and_task(wipe["rec"])
    np.testing.assert_array_equal(load_promp(promp).movement.table_q, stored.table_q)
    # update-promp keeps the stored task while the plan's mean moves
    up = tmp_path / "up.mcap"
    other = write_demo_file(tmp_path / "other.mcap", [
        dataclasses.replace(d, q=0.8 * d.q, qd=0.8 * d.qd) for d in synthetic_demos(2, 11)])
    _ok(["update-promp", str(promp), str(other), "-o", str(up), "--weight", "4"])
    before, after = load_promp(promp), load_promp(up)
    assert after.updates == 2
    np.testing.assert_array_equal(after.movement.table_q, before.movement.table_q)
    assert after.movement.duration == before.movement.duration
    z = np.linspace(0, 1, 101)
    m0, _ = before.model.mean_trajectory(z * before.model.duration_mean)
    m1, _ = after.model.mean_trajectory(z * after.model.duration_mean)
    assert np.abs(m1 - m0).max() > 0.05  # the plan moved, the task did not
    name, task = session_task(after.model, after.task, "plan", movement=after.movement)
    assert task is after.movement
    assert session_task(after.model, after.task, "mean")[1].table_q.shape == (1001, 3)


def test_record_from_a_slowed_promp(wipe, tmp_path: Path):
    slow = tmp_path / "slow.mcap"
    _ok(["fit-promp", str(wipe["demos"]), "-o", str(slow), "--time-scale", "1.5"])
    fitted, slowed = load_promp(wipe["promp"]), load_promp(slow)
    assert slowed.movement.duration == pytest.approx(1.5 * fitted.movement.duration)
    np.testing.assert_allclose(slowed.movement.table_q, fitted.movement.table_q, atol=1e-12)
    rec = tmp_path / "rec.mcap"
    _ok(["record", "--task", str(slow), "-o", str(rec), "--subjects", "1", "--repetitions",
         "1", "--quiet"])
    (d,) = load_demonstrations(rec)
    p = Patient(0, slowed.movement, seed=0, repetition=0, joint_names=JOINTS)
    from exocli.pipeline import RECORD_SETTLE_S

    assert d.duration == pytest.approx(p.duration + RECORD_SETTLE_S, abs=0.011)
    assert 0.8 * 1.5 * fitted.movement.duration <= p.duration <= 1.2 * 1.5 * \
        fitted.movement.duration


def test_built_in_recordings_store_no_task(tmp_path: Path):
    """exo record --task drink and the plan fitted on it name the template, as before; a
    time-scaled plan of it stores the template sampled, slowed."""
    rec = tmp_path / "rec.mcap"
    _ok(["record", "-o", str(rec), "--subjects", "1", "--repetitions", "2", "--task", "reach",
         "--quiet"])
    assert read_task(read_mcap(rec)) is None
    promp = tmp_path / "p.mcap"
    _ok(["fit-promp", str(rec), "-o", str(promp)])
    loaded = load_promp(promp)
    assert loaded.movement is None and loaded.task == "reach"
    assert session_task(loaded.model, loaded.task)[1] is TASKS["reach"]
    # --task on that plan records the template itself: the same file as --task reach
    again = tmp_path / "again.mcap"
    _ok(["record", "-o", str(again), "--subjects", "1", "--repetitions", "2", "--task",
         str(promp), "--quiet"])
    a, b = load_demonstrations(rec), load_demonstrations(again)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.q, y.q)
    slow = tmp_path / "slow.mcap"
    _ok(["fit-promp", str(rec), "-o", str(slow), "--time-scale", "2"])
    task = load_promp(slow).movement
    assert task.name == "reach" and task.duration == pytest.approx(2 * TASKS["reach"].duration)
    z = np.linspace(0, 1, 101)
    np.testing.assert_allclose(task.evaluate(z)[0], TASKS["reach"].evaluate(z)[0], atol=1e-3)


def test_record_task_file_errors(tmp_path: Path, wipe):
    out = tmp_path / "o.mcap"
    other = write_demo_file(tmp_path / "two.mcap", synthetic_demos(3, joints=("J1", "J2")))
    friction = tmp_path / "f.mcap"
    from exocli.mcapio import McapWriter

    with McapWriter(friction, parameters={"stage": "test"}) as w:
        w.add_metadata("exo.note", {"x": "1"})
    cases = [
        (["--task", str(tmp_path / "missing.mcap")], "missing.mcap: no such file"),
        (["--task", "juggle"], "unknown task 'juggle'"),
        (["--task", str(other)], "two.mcap: the demonstrations are of joints"),
        (["--task", str(friction)], "holds neither demonstrations nor a ProMP"),
        (["--task", str(wipe["promp"]), "-o", str(wipe["promp"])], "would replace the input"),
    ]
    for extra, needle in cases:
        target = out if "-o" not in extra else wipe["promp"]
        args = ["record", "--subjects", "1", "--repetitions", "1", "--quiet", *extra]
        if "-o" not in extra:
            args += ["-o", str(out)]
        r = runner.invoke(app, args)
        if target == out:
            _assert_clean_failure(r, out, needle)
        else:
            assert r.exit_code == 2 and needle in r.stderr
            assert load_promp(wipe["promp"]).movement is not None  # the input is untouched


def test_record_refuses_a_file_task_too_fast(tmp_path: Path):
    fast = [dataclasses.replace(d, t=d.t / 3, qd=d.qd * 3, task="wipe", source="csv")
            for d in synthetic_demos(3, seed=4)]
    demos = write_demo_file(tmp_path / "fast.mcap", fast)
    out = tmp_path / "o.mcap"
    r = runner.invoke(app, ["record", "--task", str(demos), "-o", str(out), "--subjects", "1",
                            "--repetitions", "1", "--quiet"])
    _assert_clean_failure(r, out, f"{demos}: task 'wipe' at its fastest tempo")
    assert re.search(rf"joint J\d at t = [\d.]+ s needs speed [\d.]+ rad/s, above the limit "
                     rf"2.70 rad/s .*exo fit-promp {demos} --time-scale [\d.]+\) and record",
                     r.stderr), r.stderr
    # a ProMP that passes at its mean tempo, not at the subjects' fastest (0.8 x)
    promp = tmp_path / "p.mcap"
    _ok(["fit-promp", str(demos), "-o", str(promp)])
    scale = float(re.search(r"--time-scale ([\d.]+)", r.stderr).group(1))
    _ok(["fit-promp", str(demos), "-o", str(promp), "--time-scale", str(0.8 * scale)])
    r = runner.invoke(app, ["record", "--task", str(promp), "-o", str(out), "--subjects", "1",
                            "--repetitions", "1", "--quiet"])
    _assert_clean_failure(r, out, f"{promp}: task 'wipe' at its fastest tempo")
    assert "fit this ProMP again with a --time-scale" in r.stderr
    _ok(["fit-promp", str(demos), "-o", str(promp), "--time-scale", str(scale)])
    _ok(["record", "--task", str(promp), "-o", str(out), "--subjects", "1", "--repetitions",
         "1", "--quiet"])


def test_iterate_task_option(tmp_path: Path, wipe, monkeypatch):
    from exocli import pipeline

    seen: list[str] = []

    def fake(*args, task: str = "plan", **kw):
        seen.append(task)
        raise pipeline.ParameterError("stop here")

    monkeypatch.setattr(pipeline, "run_session_stage", fake)
    from exocli.runs import iterate

    fr = tmp_path / "friction.mcap"
    pipeline.identify_friction_stage(wipe["promp"], fr, duration_s=1.0, progress=False)
    for task in ("plan", "reach"):
        run = tmp_path / f"run_{task}"
        with pytest.raises(pipeline.ParameterError, match="stop here"):
            iterate(wipe["promp"], None, fr, "healthy", run, progress=False, task=task)
        assert json.loads((run / "run.json").read_text())["parameters"]["task"] == task
    assert seen == ["plan", "reach"]
    r = runner.invoke(app, ["iterate", "--promp", str(wipe["promp"]), "--friction", str(fr),
                            "--patient", "healthy", "-d", str(tmp_path / "r3"), "--task",
                            "mean"])
    _assert_clean_failure(r, tmp_path / "r3", "--task must be plan or a built-in task")


def _peak_speed_ratio(task, subjects: int = 200) -> np.ndarray:
    """Per subject: his fastest phase speed over the task's, the worst joint."""
    from exocli.sim.wearers import HealthySubject

    z = np.linspace(0.0, 1.0, 1001)
    dq0 = np.abs(task.evaluate(z)[1]).max(axis=0)
    return np.array([(np.abs(task.evaluate(z, HealthySubject(s, task, seed=0).via_phase)[1])
                      .max(axis=0) / dq0).max() for s in range(subjects)])


def test_learnt_task_timing_varies_as_drink():
    """A subject's timing knots speed the fastest part of a learnt task up as much as
    drink's via-points speed up drink (TRAJECTORY_KNOTS); seven knots would do more."""
    from exocli.sim.tasks import TRAJECTORY_KNOTS, task_from_trajectory

    drink = TASKS["drink"]
    q = drink.evaluate(np.linspace(0.0, 1.0, 1001))[0]
    ref = np.percentile(_peak_speed_ratio(drink), [50, 95])
    five = np.percentile(_peak_speed_ratio(task_from_trajectory("d", 5.0, q, JOINTS)), [50, 95])
    seven = np.percentile(_peak_speed_ratio(task_from_trajectory("d", 5.0, q, JOINTS,
                                                                 knots=7)), [50, 95])
    print(f"peak phase speed ratio p50/p95: drink {ref.round(3)}, {TRAJECTORY_KNOTS} knots "
          f"{five.round(3)}, 7 knots {seven.round(3)}")
    assert TRAJECTORY_KNOTS == 5
    np.testing.assert_allclose(five, ref, atol=0.02)
    assert seven[1] > ref[1] + 0.1
