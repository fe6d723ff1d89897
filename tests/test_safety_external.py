"""Safety supervisor: external faults (a planner that stopped answering), the hold they share
with the sensor faults, the control period's validation and the replacement of a suspected
frozen reading only while it repeats (survivors of ``make mutation MODULE=safety``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.safety import SafetyLimits, SafetySupervisor
from exocli.sim.params import load_plant
from tests.test_safety_limits import DT, Q0, TAU, K, _Clock, _kinds, _nan_fault


@pytest.fixture
def lim() -> SafetyLimits:
    return SafetyLimits.from_params(load_plant())


@pytest.fixture
def sup(lim) -> SafetySupervisor:
    return SafetySupervisor(lim, K)


def test_external_fault_holds_at_the_last_valid_pose_and_releases_when_cleared(sup):
    c = _Clock(sup)
    for _ in range(3):
        qv, _ = c.tick(noise=0.0, q=Q0 + 0.01)
    sup.set_external_fault(0.5, "planner_lost", True, "no plan for 30 ms")
    assert sup.holding and sup.hold_t == 0.5 and sup.external_faults == {"planner_lost"}
    assert sup.hold_pose == pytest.approx(list(Q0 + 0.01), abs=1e-15) and sup.hold_pose == qv
    ev = sup.events
    assert [(e["kind"], e["joint"], e["t"]) for e in ev] == [
        ("planner_lost", None, 0.5), ("hold_start", None, 0.5)]
    assert ev[0]["detail"] == "no plan for 30 ms"
    assert ev[1]["detail"] == "safe hold at 0.2100, 0.5100, 1.0100 rad"
    # raised again: nothing new
    sup.set_external_fault(0.6, "planner_lost", True, "still none")
    assert len(sup.events) == 2
    # clearing an external fault that is not raised: nothing
    sup.set_external_fault(0.6, "other", False, "x")
    assert len(sup.events) == 2 and sup.holding
    sup.set_external_fault(0.75, "planner_lost", False, "the planner answers again")
    assert not sup.holding and sup.hold_pose is None and sup.hold_t is None
    assert sup.external_faults == frozenset()
    assert [(e["kind"], e["t"]) for e in sup.events[2:]] == [
        ("planner_lost_end", 0.75), ("hold_end", 0.75)]
    assert sup.events[2]["detail"] == "the planner answers again"
    assert sup.events[3]["detail"] == "hold released after 0.250 s"


def test_external_fault_before_any_measurement_holds_at_zero(sup):
    sup.set_external_fault(0.0, "planner_lost", True, "never answered")
    assert sup.holding and sup.hold_pose == [0.0, 0.0, 0.0] and sup.hold_t == 0.0


def test_external_fault_during_a_sensor_hold_keeps_it_until_both_are_gone(sup):
    c = _Clock(sup)
    _nan_fault(sup, c)
    assert sup.holding
    pose, t0 = list(sup.hold_pose), sup.hold_t
    sup.set_external_fault(c.t, "planner_lost", True, "lost")
    assert sup.holding and sup.hold_pose == pose and sup.hold_t == t0
    assert "hold_end" not in _kinds(sup) and _kinds(sup).count("hold_start") == 1
    # the sensor recovers (100 consistent readings): the external fault still holds
    for _ in range(100):
        c.tick()
    assert not sup.faulty[0] and "sensor_recovered" in _kinds(sup)
    assert sup.holding and "hold_end" not in _kinds(sup)
    sup.set_external_fault(c.t, "planner_lost", False, "back")
    assert not sup.holding and _kinds(sup)[-2:] == ["planner_lost_end", "hold_end"]


def test_two_external_faults_hold_until_the_last_is_cleared(sup):
    sup.set_external_fault(0.0, "a", True, "a")
    sup.set_external_fault(0.1, "b", True, "b")
    sup.set_external_fault(0.2, "a", False, "a gone")
    assert sup.holding and sup.external_faults == {"b"}
    sup.set_external_fault(0.3, "b", False, "b gone")
    assert not sup.holding
    assert _kinds(sup) == ["a", "hold_start", "b", "a_end", "b_end", "hold_end"]


def test_reset_clears_the_external_faults(sup):
    sup.set_external_fault(0.0, "planner_lost", True, "lost")
    sup.reset()
    assert sup.external_faults == frozenset() and not sup.holding and sup.events == []
    sup.set_external_fault(0.1, "planner_lost", True, "lost again")
    assert sup.holding and _kinds(sup) == ["planner_lost", "hold_start"]


@pytest.mark.parametrize("dt", [0.0, -0.001, math.nan, math.inf])
def test_control_period_must_be_positive_and_finite(lim, dt):
    with pytest.raises(ParameterError, match=rf"^safety dt {dt} must be a positive number "
                                             r"of seconds$"):
        SafetySupervisor(lim, K, dt=dt)
    assert SafetySupervisor(lim, K, dt=1e-9).dt == 1e-9


def test_suspected_frozen_reading_replaced_only_while_it_repeats(sup):
    """J2's reading repeats for 2 ticks (fewer than frozen_ticks) while the motor moves: on
    those ticks the motor-side estimate replaces it; once it changes again it is used as
    read (no fault)."""
    c = _Clock(sup)
    c.tick(noise=0.0)
    stuck = list(Q0)
    alt_off = np.array([0.0, 0.002, 0.0])  # the motor side 2 mrad away from the reading
    th = [a + b / kk for a, b, kk in zip(Q0 + alt_off, TAU, K, strict=True)]
    for _ in range(2):  # identical to the first tick's reading, the motor moving
        qv, _ = sup.check_l(c.t, stuck, [0.0] * 3, list(TAU), th, [0.0, 0.5, 0.0])
        c.t += DT
        assert qv[1] == pytest.approx(Q0[1] + 0.002, abs=1e-12)
    moved = [Q0[0], Q0[1] + 1e-4, Q0[2]]
    qv, _ = sup.check_l(c.t, moved, [0.0] * 3, list(TAU), th, [0.0, 0.5, 0.0])
    assert qv == moved and not any(sup.faulty) and not sup.holding


def test_margin_that_leaves_no_range_says_to_lower_it(lim):
    import dataclasses

    with pytest.raises(ParameterError, match=r"^safety margin 1.0 rad leaves no joint range; "
                                             r"lower it$"):
        dataclasses.replace(lim, margin=1.0)
    assert dataclasses.replace(lim, margin=0.9).margin == 0.9
