"""Simulated patients perform the plan's task (run-session --task): a built-in template
when the plan names one, else the plan's own mean movement (TrajectoryTask)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.errors import ParameterError
from exocli.pipeline import load_promp
from exocli.sim.patients import Patient, load_profile
from exocli.sim.tasks import TrajectoryTask, get_task, session_task, task_from_trajectory
from exocli.sim.wearers import HealthySubject
from tests.conftest import JOINTS, synthetic_demos, write_demo_file

runner = CliRunner()


def _table(m: int = 801) -> np.ndarray:
    z = np.linspace(0.0, 1.0, m)
    return np.column_stack([0.2 + 0.3 * np.sin(np.pi * z) ** 2, 0.1 + z * (1 - z),
                            0.3 + 1.2 * np.sin(np.pi * z) ** 2])


def test_trajectory_task_reproduces_and_warps():
    q = _table()
    task = task_from_trajectory("wipe", 4.0, q, JOINTS, knots=7)
    z = np.linspace(0.0, 1.0, 801)
    qz, dqz, _ = task.evaluate(z)
    np.testing.assert_allclose(qz, q, atol=1e-12)
    # a subject's own timing knots: the same path, reached at other phases, with
    # derivatives that are the phase derivative of the warped position
    vp = task.via_phase.copy()
    vp[1:-1] += np.array([0.03, -0.02, 0.02, 0.01, -0.03])
    qw, dqw, ddqw = task.evaluate(z, vp)
    assert np.abs(qw - q).max() > 0.01
    np.testing.assert_allclose(qw[0], q[0]) and np.testing.assert_allclose(qw[-1], q[-1])
    num = np.gradient(qw, z, axis=0)
    assert np.abs(num - dqw)[5:-5].max() < 0.02 * np.abs(dqw).max()
    assert np.isfinite(ddqw).all()


def _loaded(tmp_path: Path, task: str):
    demos = [dataclasses.replace(d, task=task) for d in synthetic_demos(3, seed=2)]
    f = write_demo_file(tmp_path / f"{task}.mcap", demos)
    out = tmp_path / f"{task}_promp.mcap"
    r = runner.invoke(app, ["fit-promp", str(f), "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    return load_promp(out)


def test_session_task_follows_the_plan(tmp_path: Path):
    custom = _loaded(tmp_path, "wipe-table")
    assert custom.task == "wipe-table"
    name, task = session_task(custom.model, custom.task)
    assert name == "wipe-table" and isinstance(task, TrajectoryTask)
    assert task.duration == pytest.approx(custom.model.duration_mean)
    # the patient intends the plan's mean (up to his own amplitude, offset, tempo, timing)
    p = Patient(0, task, seed=0, repetition=0, joint_names=JOINTS,
                profile=load_profile("healthy"))
    t = np.linspace(0.0, p.duration, 200)
    intent = np.array([p.intent(ti)[0] for ti in t])
    mean, _ = custom.model.mean_trajectory(t / p.duration * custom.model.duration_mean)
    for j in range(len(JOINTS)):
        assert np.corrcoef(intent[:, j], mean[:, j])[0, 1] > 0.97
    assert np.abs(intent - mean).max() < 0.35
    # a drink template subject moves differently from this plan
    drink = HealthySubject(0, "drink", seed=0)
    td = np.linspace(0.0, drink.duration, 200)
    di = np.array([drink.intent(ti)[0] for ti in td])
    assert np.abs(di - mean).max() > 0.5

    reach = _loaded(tmp_path, "reach")
    name, task = session_task(reach.model, reach.task)
    assert name == "reach" and task is get_task("reach")
    assert session_task(reach.model, reach.task, "mean")[1].__class__ is TrajectoryTask
    assert session_task(reach.model, reach.task, "drink")[0] == "drink"
    assert session_task(reach.model, None)[0] == "drink"  # a plan file without a task
    with pytest.raises(ParameterError, match="--task"):
        session_task(reach.model, reach.task, "juggle")
