"""The runtime without the simulator: planner + controller on a synthetic robot.

The robot here is written in the test (two SEA joints on unit-free inertias, no PyBullet):
it checks that the runtime is what a driver can call, that limits hold over a whole
repetition, that a NaN measurement gives a safe hold, and that the controller never trusts
the planner (a missing or out-of-limit answer is refused and answered by a hold).
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from exocli.friction import FrictionModel
from exocli.promp import fit_promp
from exocli.runtime import (
    Controller,
    Measurement,
    Plan,
    Planner,
    PlanRequest,
    Robot,
    RuntimeConfig,
    reference_tables,
)
from exocli.safety import SafetyLimits

RUNTIME = Path(__file__).resolve().parents[1] / "exocli" / "runtime"
NAMES = ("A", "B")
K = (500.0, 300.0)  # SEA springs, Nm/rad
B = (0.15, 0.08)  # motor inertias, kg m^2
INERTIA = (0.25, 0.12)  # link inertias, kg m^2
DT = 0.001


class _DiagonalModel:
    """Rigid-body model of two decoupled links without gravity (the DynamicsModel
    protocol of exocli.control)."""

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return np.zeros(2)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return np.zeros(2)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return np.diag(INERTIA)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        return np.asarray(INERTIA) * np.asarray(qdd)


class _TorqueGrader:
    """A grader whose score grows with the interaction torque: ``s = |tau|^2 / 4``."""

    joint_names = NAMES
    threshold = 3.0

    def evaluator(self):  # noqa: ANN201 - the protocol's callable
        def ev(q, qd, tau):  # noqa: ANN001, ANN202
            t = np.asarray(tau, dtype=float)
            return float(t @ t / 4.0), np.zeros(2), np.zeros(2), t / 2.0
        return ev


class _SyntheticRobot:
    """Two links driven through SEAs, semi-implicit Euler at 1 kHz; the wearer pushes
    with ``push`` Nm on joint B from ``t_push`` on."""

    def __init__(self, q0: list[float], push: float = 0.0, t_push: float = 1.0) -> None:
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(2)
        self.th = self.q.copy()
        self.thd = np.zeros(2)
        self.push, self.t_push, self.t = push, t_push, 0.0

    def measure(self) -> Measurement:
        tau = np.asarray(K) * (self.th - self.q)
        return Measurement(self.q.tolist(), self.qd.tolist(), tau.tolist(), self.th.tolist(),
                           self.thd.tolist())

    def step(self, u: list[float]) -> None:
        tau = np.asarray(K) * (self.th - self.q)
        tau_h = np.array([0.0, self.push if self.t >= self.t_push else 0.0]) - 0.5 * self.qd
        self.thd += DT * (np.asarray(u) - tau) / np.asarray(B)
        self.th += DT * self.thd
        self.qd += DT * (tau + tau_h) / np.asarray(INERTIA)
        self.q += DT * self.qd
        self.t += DT


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(3)
    demos = []
    for _ in range(6):
        d = 2.0 * (1.0 + 0.05 * rng.standard_normal())
        t = np.linspace(0.0, d, 200)
        ph = t / d
        q = np.stack([0.3 + 0.4 * np.sin(np.pi * ph), 0.5 + 0.3 * (1 - np.cos(np.pi * ph))],
                     axis=1) + 0.01 * rng.standard_normal(2)
        demos.append((t, q))
    promp = fit_promp(demos, NAMES, n_bases=8)
    limits = SafetyLimits(NAMES, (-0.5, -0.5), (1.5, 1.6), (3.0, 3.0), (30.0, 20.0))
    cfg = RuntimeConfig(limits=limits, dt=DT, band_k=2.0)
    robot = Robot(_DiagonalModel(), FrictionModel(NAMES, np.zeros((2, 3)), 0.2), K, B)
    return promp, cfg, robot


def _controller(setup, planner=None, **overrides):
    promp, cfg, robot = setup
    cfg = cfg.with_overrides(**overrides) if overrides else cfg
    source = planner if planner is not None else Planner(promp, _TorqueGrader(), cfg)
    return Controller(robot, cfg, reference_tables(promp, cfg), source)


def _run(ctrl: Controller, plant: _SyntheticRobot, nan_at: int | None = None,
         max_ticks: int = 8000) -> list:
    ctrl.reset()
    cmds = []
    for k in range(max_ticks):
        m = plant.measure()
        if nan_at is not None and nan_at <= k < nan_at + 30:
            m.q[1] = math.nan
            m.qd[1] = math.nan
        cmd = ctrl.step(m)
        cmds.append(cmd)
        plant.step(cmd.u)
        if ctrl.done:
            break
    return cmds


def test_runtime_files_import_no_simulator_pybullet_mcap_or_torch():
    banned = ("exocli.sim", "pybullet", "mcap", "torch")
    for path in RUNTIME.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                assert not any(name == b or name.startswith(b + ".") for b in banned), \
                    f"{path.name} imports {name}"
    code = ("import sys, exocli.runtime, exocli.runtime.service; "
            "print(sorted(m for m in ('pybullet', 'mcap', 'torch', 'exocli.sim') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_whole_repetition_on_a_synthetic_robot_keeps_every_limit(setup):
    promp, cfg, _ = setup
    ctrl = _controller(setup)
    tab = ctrl.tables
    plant = _SyntheticRobot(tab.q[0], push=4.0, t_push=0.8)
    cmds = _run(ctrl, plant)
    assert ctrl.done and len(cmds) == tab.ticks_plan  # no hold: the clock never stopped
    u = np.array([c.u for c in cmds])
    q_d = np.array([c.q_d for c in cmds])
    qd_d = np.array([c.qd_d for c in cmds])
    lim = cfg.limits
    assert np.all(np.abs(u) <= np.asarray(lim.torque_limit) + 1e-12)
    assert np.all(q_d >= np.asarray(lim.inner_lower) - 1e-12)
    assert np.all(q_d <= np.asarray(lim.inner_upper) + 1e-12)
    assert np.all(np.abs(qd_d) <= np.asarray(cfg.mpc_config.v_max) + 1e-9)
    # the MPC yields to the push on B (lower interaction torque than the plan asks for):
    # the adjusted reference moves in the push's direction
    pushed = np.array([c.clock for c in cmds]) > 1200
    assert np.mean((q_d[:, 1] - np.array(tab.q)[: len(cmds), 1])[pushed]) > 1e-3
    # w follows eq. 17 of the planner's score, first-order low-passed over its ticks
    # (RuntimeConfig.weight_attack_s / weight_filter_s), at every tick
    w = np.array([c.w for c in cmds])
    a_fall = 1.0 - np.exp(-cfg.mpc_every * cfg.dt / cfg.weight_filter_s)
    a_rise = 1.0 - np.exp(-cfg.mpc_every * cfg.dt / cfg.weight_attack_s)
    sf, want = None, []
    for c in cmds:
        if c.plan is not None:
            sf = c.plan.s if sf is None else sf + (a_rise if c.plan.s > sf else a_fall) * (
                c.plan.s - sf)
        want.append(cfg.weighting(sf))
    np.testing.assert_allclose(w, want, rtol=0, atol=1e-12)
    assert w.max() > cfg.weighting(0.0) + 1.0  # the push raised the score and w
    # the tracking is close where nobody pushes
    free = ~pushed & (np.array([c.clock for c in cmds]) > 100)
    err = np.array([c.q for c in cmds])[free] - q_d[free]
    assert np.sqrt(np.mean(err ** 2)) < 0.02


def test_nan_measurement_holds_on_its_tick_and_resumes(setup):
    ctrl = _controller(setup)
    plant = _SyntheticRobot(ctrl.tables.q[0])
    cmds = _run(ctrl, plant, nan_at=600)
    hold = np.array([c.holding for c in cmds])
    assert not hold[:600].any() and hold[600]  # caught on the tick the NaN appears
    ev = ctrl.all_events()
    kinds = [e["kind"] for e in ev]
    assert "sensor_nan" in kinds and "hold_start" in kinds and "hold_end" in kinds
    first = next(e for e in ev if e["kind"] == "hold_start")
    assert first["t"] == pytest.approx(0.6)
    held = [c for c in cmds if c.holding]
    # a controlled stop: the reference decelerates from its state at the fault within the
    # MPC's a_max (no velocity step), then rests; w keeps its value from before the hold
    a_max = ctrl.config.mpc_config.a_max
    v = np.array([cmds[599].qd_d] + [c.qd_d for c in held])
    assert np.abs(v[0]).max() > 0.05  # the reference was moving when the fault came
    assert np.all(np.abs(np.diff(v, axis=0)) <= a_max * ctrl.dt + 1e-12)
    assert np.all(np.diff(np.abs(v), axis=0) <= 1e-12) and np.all(v[-1] == 0.0)
    assert all(c.w == cmds[599].w for c in held)
    clocks = [c.clock for c in held]
    assert len(set(clocks)) == 1  # the reference clock is frozen during the hold
    assert ctrl.done  # it resumed and finished the movement
    assert all(np.all(np.isfinite(c.u)) for c in cmds)


class _Corrupting:
    """A planner that answers badly on the given planner ticks (by request count)."""

    def __init__(self, planner: Planner, bad: dict[int, str]) -> None:
        self.planner, self.bad, self.count = planner, bad, 0

    def reset(self) -> None:
        self.planner.reset()
        self.count = 0

    def plan(self, req: PlanRequest) -> Plan | None:
        self.count += 1
        p = self.planner.plan(req)
        how = self.bad.get(self.count)
        if how == "dead":
            return None
        if how == "range":
            return replace(p, q_d=[[q + 3.0 for q in row] for row in p.q_d])
        if how == "w":
            return replace(p, w=100.0)
        if how == "short":
            return replace(p, q_d=p.q_d[:2], qd_d=p.qd_d[:2], qdd_d=p.qdd_d[:1])
        return p


@pytest.mark.parametrize("how", ["dead", "range", "w", "short"])
def test_bad_or_missing_planner_answer_is_refused_and_held_within_20_ms(setup, how):
    promp, cfg, _ = setup
    src = _Corrupting(Planner(promp, _TorqueGrader(), cfg), {30: how})
    ctrl = _controller(setup, planner=src)
    cmds = _run(ctrl, _SyntheticRobot(ctrl.tables.q[0]))
    ev = ctrl.all_events()
    refused = [e for e in ev if e["kind"] == "planner_refused"]
    assert len(refused) == 1
    t_bad = refused[0]["t"]
    k_bad = int(round(t_bad / DT))
    assert cmds[k_bad].holding  # the refusing tick already holds (<= 20 ms)
    assert not any(c.holding for c in cmds[:k_bad])
    assert any(e["kind"] == "planner_lost" for e in ev)
    assert any(e["kind"] == "planner_lost_end" for e in ev)  # it answers again
    # nothing of the bad answer reached the motors: the reference stayed in range
    q_d = np.array([c.q_d for c in cmds])
    assert np.all(q_d <= np.asarray(cfg.limits.inner_upper) + 1e-12)
    assert ctrl.done


def test_planner_that_never_answers_keeps_the_robot_in_a_hold(setup):
    promp, cfg, _ = setup
    src = _Corrupting(Planner(promp, _TorqueGrader(), cfg), {i: "dead" for i in range(1, 10 ** 6)})
    ctrl = _controller(setup, planner=src)
    plant = _SyntheticRobot(ctrl.tables.q[0])
    cmds = _run(ctrl, plant, max_ticks=500)
    assert all(c.holding for c in cmds)  # from the first tick: no plan, no motion
    assert np.max(np.abs(np.array([c.q for c in cmds]) - np.array(ctrl.tables.q[0]))) < 0.01
