"""Safety supervisor: every limit in both directions, on every joint, at its exact threshold.

The review found the over-speed check surviving ``abs(q')`` replaced by ``q'`` (only
positive velocities were tested); here each limit is checked on both sides of zero, just
above and exactly at its threshold, and with the events it logs. Plant limits
(``load_plant``): velocity 3 rad/s (brake 2.7, release 1.5), torque 48 Nm, range minus
the 0.05 rad margin J1 [-0.25, 1.55], J2 [-0.55, 1.95], J4 [0.05, 2.25].
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.safety import SafetyLimits, SafetySupervisor
from exocli.sim.params import load_plant

K = [500.0, 500.0, 300.0]
TAU = [1.0, 2.0, 3.0]
DT = 0.001
Q0 = np.array([0.2, 0.5, 1.0])
NAMES = ("J1", "J2", "J4")


@pytest.fixture
def lim() -> SafetyLimits:
    return SafetyLimits.from_params(load_plant())


@pytest.fixture
def sup(lim) -> SafetySupervisor:
    return SafetySupervisor(lim, K)


class _Clock:
    """Feeds consistent, slightly noisy (never identical) readings tick by tick."""

    def __init__(self, sup: SafetySupervisor, seed: int = 0) -> None:
        self.sup, self.t = sup, 0.0
        self.rng = np.random.default_rng(seed)

    def tick(self, q=Q0, qd=(0.0, 0.0, 0.0), *, thetad=None, noise=1e-4, theta=None):
        q = np.asarray(q, dtype=float) + noise * self.rng.standard_normal(3)
        th = [qi + ti / k for qi, ti, k in zip(q, TAU, K, strict=True)] if theta is None \
            else list(theta)
        out = self.sup.check_l(self.t, list(q), list(qd), list(TAU), th,
                               list(qd) if thetad is None else list(thetad))
        self.t += DT
        return out


def _kinds(sup) -> list[str]:
    return [e["kind"] for e in sup.events]


# ------------------------------------------------------------------ velocity


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("joint", [0, 1, 2])
def test_overspeed_brakes_above_the_threshold_in_both_directions(sup, joint, sign):
    c = _Clock(sup)
    c.tick()
    qd = [0.0, 0.0, 0.0]
    qd[joint] = sign * 2.7  # exactly at 0.9 * 3 rad/s: not above it
    c.tick(qd=qd)
    assert not sup.holding and sup.events == []
    qd[joint] = sign * 2.701
    c.tick(qd=qd)
    assert sup.holding and sup.hold_pose == pytest.approx(Q0, abs=1e-3)
    assert _kinds(sup) == ["overspeed", "hold_start"]
    ev = sup.events[0]
    assert ev["joint"] == NAMES[joint]
    assert ev["detail"] == "|q'| = 2.701 rad/s above 2.700: braking"
    assert sup.events[1]["joint"] is None and sup.events[1]["detail"].startswith(
        "safe hold at ")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_brake_released_only_after_every_speed_below_the_release_threshold(sup, sign):
    c = _Clock(sup)
    c.tick()  # the hold begins at t > 0 (one that begins at t = 0 logs a 0 s duration)
    c.tick(qd=(0.0, sign * 2.8, 0.0))
    assert sup.holding
    for _ in range(150):  # J4 at exactly 0.5 * 3 rad/s (not below): keeps braking
        c.tick(qd=(0.0, 0.0, sign * 1.5))
    assert sup.holding
    for k in range(100):  # below it on every joint: released on the 100th tick exactly
        c.tick(qd=(sign * 1.49, -sign * 1.49, sign * 1.49))
        assert sup.holding == (k < 99)
    assert _kinds(sup) == ["overspeed", "hold_start", "brake_released", "hold_end"]
    assert sup.events[2]["detail"] == "velocity back under the release threshold"
    assert sup.events[3]["detail"] == "hold released after 0.250 s"
    assert sup.hold_pose is None and sup.hold_t is None


def test_one_fast_tick_restarts_the_release_count(sup):
    c = _Clock(sup)
    c.tick(qd=(2.8, 0.0, 0.0))
    for _ in range(60):
        c.tick()
    c.tick(qd=(0.0, -1.6, 0.0))  # above the release threshold, below the brake one
    for k in range(100):
        c.tick()
        assert sup.holding == (k < 99)


# ------------------------------------------------------------------ joint range (reference)


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_reference_clamped_on_both_sides_only_outward_motion_zeroed(sup, lim, joint):
    lo, hi = lim.inner_lower[joint], lim.inner_upper[joint]
    # below: the outward (negative) velocity and acceleration are zeroed
    q_d, qd_d, qdd_d = list(Q0), [0.1, 0.1, 0.1], [0.2, 0.2, 0.2]
    q_d[joint], qd_d[joint], qdd_d[joint] = lo - 0.01, -0.3, -0.4
    assert sup.clamp_reference_l(0.0, q_d, qd_d, qdd_d)
    assert q_d[joint] == lo and qd_d[joint] == 0.0 and qdd_d[joint] == 0.0
    # ... an inward one is kept
    q_d[joint], qd_d[joint], qdd_d[joint] = lo - 0.01, 0.3, 0.4
    assert sup.clamp_reference_l(0.001, q_d, qd_d, qdd_d)
    assert q_d[joint] == lo and qd_d[joint] == 0.3 and qdd_d[joint] == 0.4
    # above: the outward (positive) velocity and acceleration are zeroed, inward kept
    q_d[joint], qd_d[joint], qdd_d[joint] = hi + 0.01, 0.3, 0.4
    assert sup.clamp_reference_l(0.002, q_d, qd_d, qdd_d)
    assert q_d[joint] == hi and qd_d[joint] == 0.0 and qdd_d[joint] == 0.0
    q_d[joint], qd_d[joint], qdd_d[joint] = hi + 0.01, -0.3, -0.4
    assert sup.clamp_reference_l(0.003, q_d, qd_d, qdd_d)
    assert q_d[joint] == hi and qd_d[joint] == -0.3 and qdd_d[joint] == -0.4
    # the other joints untouched
    others = [i for i in range(3) if i != joint]
    assert [q_d[i] for i in others] == [Q0[i] for i in others]
    assert [qd_d[i] for i in others] == [0.1, 0.1] and [qdd_d[i] for i in others] == [0.2, 0.2]
    # one event for the episode (clamped at every call)
    ev = [e for e in sup.events if e["kind"] == "reference_clamped"]
    assert len(ev) == 1 and ev[0]["joint"] == NAMES[joint]
    assert ev[0]["detail"] == f"adjusted reference clamped to [{lo:.3f}, {hi:.3f}] rad"


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_reference_exactly_at_the_inner_bound_is_not_clamped(sup, lim, side):
    b = list(lim.inner_lower if side == "lower" else lim.inner_upper)
    out = -0.5 if side == "lower" else 0.5  # pointing out of the range
    q_d, qd_d, qdd_d = list(b), [out] * 3, [out] * 3
    assert not sup.clamp_reference_l(0.0, q_d, qd_d, qdd_d)
    assert q_d == b and qd_d == [out] * 3 and qdd_d == [out] * 3
    assert sup.events == []


def test_reference_clamped_event_again_after_the_reference_came_back(sup, lim):
    lo = lim.inner_lower[1]
    for t, q in ((0.0, lo - 0.1), (0.1, lo - 0.2), (0.2, 0.5), (0.3, lo - 0.1)):
        sup.clamp_reference_l(t, [0.2, q, 1.0], [0.0] * 3, [0.0] * 3)
    assert [e["t"] for e in sup.events] == [0.0, 0.3]


# ------------------------------------------------------------------ joint range (measured)


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_measured_angle_outside_the_inner_range_logged_on_both_sides(sup, lim, joint):
    c = _Clock(sup)
    lo, hi = lim.inner_lower[joint], lim.inner_upper[joint]
    q = Q0.copy()
    for val in (lo, hi):  # exactly at a bound: inside
        q[joint] = val
        c.tick(q, noise=0.0)
    assert sup.events == []
    for val in (lo - 0.001, lo - 0.002, 0.5 * (lo + hi), hi + 0.001, hi + 0.002):
        q[joint] = val
        c.tick(q, noise=0.0)
    ev = sup.events
    assert [e["kind"] for e in ev] == ["range", "range"]
    assert all(e["joint"] == NAMES[joint] for e in ev)
    assert ev[0]["detail"] == (f"measured angle {lo - 0.001:.4f} rad outside the range "
                               f"minus margin [{lo:.3f}, {hi:.3f}]")
    assert ev[1]["detail"].startswith(f"measured angle {hi + 0.001:.4f} rad")
    assert not sup.holding  # a measured range excursion is logged, not held


# ------------------------------------------------------------------ torque


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_command_limited_in_both_directions_exactly_at_the_limit_passes(sup, joint):
    u = [1.0, -2.0, 3.0]
    u[joint] = 48.0
    assert sup.limit_command_l(0.0, list(u)) == u and sup.limited == [False] * 3
    u[joint] = -48.0
    assert sup.limit_command_l(0.001, list(u)) == u and sup.events == []
    u[joint] = 48.5
    out = sup.limit_command_l(0.002, list(u))
    assert out[joint] == 48.0 and sup.limited == [i == joint for i in range(3)]
    u[joint] = -60.0
    out = sup.limit_command_l(0.003, list(u))
    assert out[joint] == -48.0 and sup.limited == [i == joint for i in range(3)]
    assert [o for i, o in enumerate(out) if i != joint] == [v for i, v in enumerate(u)
                                                            if i != joint]
    ev = sup.events  # one event per episode (limited on two consecutive calls)
    assert len(ev) == 1 and ev[0]["kind"] == "torque_limit" and ev[0]["joint"] == NAMES[joint]
    assert ev[0]["detail"] == "motor command 48.50 Nm limited to +-48.0"
    sup.limit_command_l(0.004, [0.0, 0.0, 0.0])
    assert sup.limited == [False] * 3
    sup.limit_command_l(0.005, [-49.0] * 3)  # a new episode on every joint
    assert len(sup.events) == 4 and sup.limited == [True] * 3


def test_nan_command_replaced_by_zero_and_the_next_joints_still_limited(sup):
    out = sup.limit_command_l(0.0, [math.nan, 70.0, -70.0])
    assert out == [0.0, 48.0, -48.0] and sup.limited == [True, True, True]
    ev = sup.events
    assert [(e["kind"], e["joint"]) for e in ev] == [("torque_limit", "J1"),
                                                    ("torque_limit", "J2"),
                                                    ("torque_limit", "J4")]
    assert ev[0]["detail"] == "NaN motor command replaced by 0"
    assert ev[2]["detail"] == "motor command -70.00 Nm limited to +-48.0"


def test_torque_limit_scaled_from_the_peak(lim):
    p = load_plant()
    half = SafetyLimits.from_params(p, torque_scale=0.5)
    assert half.torque_limit == (24.0, 24.0, 24.0)
    s = SafetySupervisor(half, K)
    assert s.limit_command_l(0.0, [30.0, -30.0, 20.0]) == [24.0, -24.0, 20.0]


# ------------------------------------------------------------------ sensor faults


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_frozen_encoder_detected_at_exactly_frozen_ticks_in_both_directions(sup, direction):
    c = _Clock(sup)
    c.tick()
    frozen = Q0 + 1e-4  # J2's reading sticks from here on
    v = direction * 0.5
    for k in range(1, 8):
        qt = Q0 + np.array([0.0, v * k * DT, 0.0])
        raw = qt + 1e-4 * c.rng.standard_normal(3)
        raw[1] = frozen[1]
        th = [a + b / kk for a, b, kk in zip(qt, TAU, K, strict=True)]
        sup.check_l(c.t, list(raw), [0.0, 0.0, 0.0], list(TAU), th, [0.0, v, 0.0])
        c.t += DT
        # the first frozen reading is tick 1; the fault on the 5th identical one (tick 5)
        assert sup.faulty == [False, k >= 5, False], k
    ev = [e for e in sup.events if e["kind"] == "sensor_frozen"]
    assert len(ev) == 1 and ev[0]["joint"] == "J2"
    assert ev[0]["detail"] == "link encoder reading unchanged for 5 ticks while the motor moves"
    assert sup.holding


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_frozen_encoder_detected_from_the_motor_side_angle_alone(sup, direction):
    """The motor velocity reads 0 (below motion_velocity) but the motor-side estimate
    drifts by more than motion_angle (1 mrad): that is motion too."""
    c = _Clock(sup)
    c.tick()
    for k in range(1, 7):
        qt = Q0 + np.array([0.0, 0.0, direction * 0.4e-3 * k])  # 1.2 mrad after 3 ticks
        raw = list(Q0 + np.array([1e-4 * k, -1e-4 * k, 0.0]))
        th = [a + b / kk for a, b, kk in zip(qt, TAU, K, strict=True)]
        sup.check_l(c.t, raw, [0.0] * 3, list(TAU), th, [0.0, 0.0, 0.0])
        c.t += DT
    assert sup.faulty == [False, False, True]


def test_identical_readings_while_the_motor_stays_still_are_no_fault(sup):
    c = _Clock(sup)
    for _ in range(50):  # motor velocity exactly at motion_velocity: not moving
        c.tick(noise=0.0, thetad=[0.05, -0.05, 0.05])
    assert not any(sup.faulty) and not sup.holding and sup.events == []


@pytest.mark.parametrize("which", ["q", "qd"])
def test_nan_position_or_velocity_alone_faults_the_joint(sup, which):
    c = _Clock(sup)
    c.tick()
    q = list(Q0)
    qd = [0.0, 0.0, 0.0]
    (q if which == "q" else qd)[2] = math.nan
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    qv, qdv = sup.check_l(c.t, q, qd, list(TAU), th, [0.0, 0.0, -0.2])
    assert sup.faulty == [False, False, True] and sup.holding
    # the velocity is the motor-side estimate's (at rest here), not the motor's -0.2 rad/s
    assert qv[2] == pytest.approx(Q0[2], abs=1e-12) and qdv[2] == pytest.approx(0.0, abs=0.01)
    ev = sup.events
    assert [(e["kind"], e["joint"]) for e in ev] == [("sensor_nan", "J4"), ("hold_start", None)]
    assert ev[0]["detail"] == "link encoder gives no reading (NaN)"


def _nan_fault(sup, c):
    c.tick()
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    sup.check_l(c.t, [math.nan, Q0[1], Q0[2]], [0.0] * 3, list(TAU), th, [0.0] * 3)
    c.t += DT
    assert sup.faulty[0]


def test_recovery_needs_recover_ticks_consistent_readings_in_a_row(sup):
    c = _Clock(sup)
    _nan_fault(sup, c)
    for _ in range(60):
        c.tick()
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    c.tick(Q0 + np.array([0.03, 0.0, 0.0]), noise=0.0, theta=th)  # 30 mrad off the motor side
    for k in range(100):
        c.tick()
        assert sup.faulty[0] == (k < 99) and sup.holding == (k < 99)
    ev = [e for e in sup.events if e["kind"] == "sensor_recovered"]
    assert len(ev) == 1 and ev[0]["joint"] == "J1"
    assert ev[0]["detail"] == "valid reading for 100 ticks"
    assert _kinds(sup)[-1] == "hold_end"


@pytest.mark.parametrize("offset", [0.021, -0.021])
def test_reading_off_the_motor_side_beyond_the_tolerance_never_recovers(sup, offset):
    c = _Clock(sup)
    _nan_fault(sup, c)
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    for k in range(150):
        raw = [Q0[0] + offset + 1e-7 * (k % 2), Q0[1] + 1e-7 * k, Q0[2] - 1e-7 * k]
        sup.check_l(c.t, raw, [0.0] * 3, list(TAU), th, [0.0] * 3)
        c.t += DT
    assert sup.faulty[0] and sup.holding


def test_faulty_joint_uses_the_motor_side_estimate_until_it_recovers(sup):
    c = _Clock(sup)
    _nan_fault(sup, c)
    qv, qdv = c.tick(Q0 + np.array([0.01, 0.0, 0.0]), qd=(0.4, 0.0, 0.0), noise=0.0,
                     theta=[a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)],
                     thetad=[-0.3, 0.0, 0.0])
    assert qv[0] == pytest.approx(Q0[0], abs=1e-12)  # not the reading
    assert qdv[0] == pytest.approx(0.0, abs=0.01)  # nor the reading's or the motor's velocity
    assert qv[1:] == pytest.approx(list(Q0[1:]), abs=1e-12)


def test_faulty_joint_velocity_is_the_motor_side_estimates_not_the_motors(sup):
    """A failed J4 encoder while the link moves at 0.5 rad/s and the motor rings against
    the spring (theta' = 0.5 + 2 sin(2 pi 9 t), the spring/motor mode): the velocity the
    controller gets is the 30 Hz filtered derivative of ``theta - tau_sea / K``, within
    0.02 rad/s of the link's 0.5 rad/s; the motor velocity is off by up to 2 rad/s. With
    the motor velocity the torque loop's damping ``k_d (theta' - q')`` vanished and a hold
    drove the elbow into saturation."""
    c = _Clock(sup)
    _nan_fault(sup, c)
    err = []
    for k in range(300):
        t = k * DT
        q4 = Q0[2] + 0.5 * t
        ring = 2.0 * math.sin(2 * math.pi * 9.0 * t)
        tau4 = TAU[2] - K[2] * (2.0 / (2 * math.pi * 9.0)) * math.cos(2 * math.pi * 9.0 * t)
        th = [Q0[0] + TAU[0] / K[0], Q0[1] + TAU[1] / K[1], q4 + tau4 / K[2]]
        _, qdv = sup.check_l(c.t, [math.nan, Q0[1], math.nan], [math.nan, 0.0, math.nan],
                             [TAU[0], TAU[1], tau4], th, [0.0, 0.0, 0.5 + ring])
        c.t += DT
        if k >= 100:  # the filter settled
            err.append((abs(qdv[2] - 0.5), abs(0.5 + ring - 0.5)))
    e = np.array(err)
    assert sup.faulty[2] and e[:, 0].max() < 0.02 and e[:, 1].max() > 1.5


# ------------------------------------------------------------------ events, reset, limits


def test_event_time_rounded_to_the_microsecond(sup):
    sup.limit_command_l(0.12345678, [50.0, 0.0, 0.0])
    assert sup.events[0]["t"] == 0.123457


def test_reset_forgets_faults_holds_limits_and_events(sup, lim):
    c = _Clock(sup)
    _nan_fault(sup, c)
    c.tick(Q0 - np.array([0.0, 0.0, 1.0]), qd=(2.9, 0.0, 0.0), noise=0.0)  # range, speed
    sup.limit_command_l(c.t, [60.0, 0.0, 0.0])
    sup.clamp_reference_l(c.t, [-1.0, 0.5, 1.0], [0.0] * 3, [0.0] * 3)
    assert sup.holding and sup.events and sup.limited[0]
    sup.reset()
    assert not sup.holding and sup.hold_pose is None and sup.hold_t is None
    assert sup.faulty == [False] * 3 and sup.limited == [False] * 3 and sup.events == []
    # as new: nothing pending, every event logged again when its limit is met again
    c2 = _Clock(sup, seed=3)
    for _ in range(3):
        c2.tick()
    assert sup.events == [] and not sup.holding
    sup.limit_command_l(c2.t, [60.0, 0.0, 0.0])
    sup.clamp_reference_l(c2.t, [-1.0, 0.5, 1.0], [0.0] * 3, [0.0] * 3)
    c2.tick(Q0 - np.array([0.0, 0.0, 1.0]), noise=0.0)
    assert _kinds(sup) == ["torque_limit", "reference_clamped", "range"]
    # a frozen reading needs frozen_ticks identical readings again, not fewer (J1, J2 read
    # the same since the last tick: 4 identical readings with these 3)
    for _ in range(3):
        sup.check_l(c2.t, list(Q0), [0.0] * 3, list(TAU),
                    [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)], [0.5] * 3)
        c2.t += DT
    assert not any(sup.faulty)


def test_limits_inner_range_and_broadcast(lim):
    p = load_plant()
    assert lim.inner_lower == pytest.approx(tuple(p.lower + 0.05))
    assert lim.inner_upper == pytest.approx(tuple(p.upper - 0.05))
    one = SafetyLimits(("a", "b"), -1.0, 1.0, 2.0, 5.0, margin=0.0)
    assert one.lower == (-1.0, -1.0) and one.velocity_limit == (2.0, 2.0)
    assert one.inner_lower == (-1.0, -1.0) and one.inner_upper == (1.0, 1.0)
    s = SafetySupervisor(SafetyLimits(("a",), -1.0, 1.0, 2.0, 5.0, brake_fraction=0.5,
                                      release_fraction=0.25), 100.0)
    s.check_l(0.0, [0.0], [1.01], [0.0], [0.0], [1.01])  # 0.5 * 2 rad/s
    assert s.holding


@pytest.mark.parametrize(("kw", "match"), [
    ({"lower": (0.0, 0.0)}, r"^safety lower must be 3 finite values"),
    ({"upper": (1.0, math.nan, 1.0)}, r"^safety upper must be 3 finite values"),
    ({"velocity_limit": (1.0, 0.0, 1.0)}, r"^safety velocity_limit and torque_limit must be > 0"),
    ({"torque_limit": -1.0}, r"^safety velocity_limit and torque_limit must be > 0"),
    ({"margin": -0.01}, r"^safety margin must be >= 0 rad"),
    ({"margin": math.inf}, r"^safety margin must be >= 0 rad"),
    ({"margin": 0.5}, r"^safety margin 0.5 rad leaves no joint range"),
    ({"release_fraction": 0.9}, r"^safety needs 0 < release_fraction < brake_fraction"),
    ({"release_fraction": 0.0}, r"^safety needs 0 < release_fraction < brake_fraction"),
    ({"frozen_ticks": 0}, r"^safety frozen_ticks must be an integer >= 1"),
    ({"recover_ticks": 2.0}, r"^safety recover_ticks must be an integer >= 1"),
    ({"motion_velocity": 0.0}, r"^safety motion_velocity must be > 0"),
    ({"motion_angle": math.nan}, r"^safety motion_angle must be > 0"),
    ({"consistency_tol": -1.0}, r"^safety consistency_tol must be > 0"),
])
def test_bad_limits_raise_with_the_parameter_named(kw, match):
    base = dict(joint_names=NAMES, lower=(0.0, 0.0, 0.0), upper=(1.0, 1.0, 1.0),
                velocity_limit=1.0, torque_limit=1.0)
    with pytest.raises(ParameterError, match=match):
        SafetyLimits(**{**base, **kw})


def test_smallest_valid_limits_are_accepted():
    SafetyLimits(("a",), 0.0, 1.0, 1e-9, 1e-9, margin=0.4999, frozen_ticks=1, recover_ticks=1,
                 release_fraction=0.1, brake_fraction=0.10001, motion_velocity=1e-9,
                 motion_angle=1e-9, consistency_tol=1e-9)
    SafetyLimits(("a",), 0.0, 1.0, 1.0, 1.0, frozen_ticks=np.int64(3))


@pytest.mark.parametrize("scale", [0.0, 1.01])
def test_torque_scale_outside_0_1_raises(scale):
    with pytest.raises(ParameterError, match=r"^safety torque_scale must be in \(0, 1\]"):
        SafetyLimits.from_params(load_plant(), torque_scale=scale)


@pytest.mark.parametrize(("k", "match"), [
    ([500.0, 0.0, 300.0], r"^safety stiffness must be > 0"),
    ([500.0, 300.0], r"^safety stiffness must be 3 finite values"),
])
def test_bad_stiffness_raises(lim, k, match):
    with pytest.raises(ParameterError, match=match):
        SafetySupervisor(lim, k)


def test_stiffness_below_one_is_valid_and_used_for_the_motor_side_estimate(lim):
    s = SafetySupervisor(lim, [0.5, 0.5, 0.5])
    th = [0.2 + 1.0 / 0.5, 0.5 + 2.0 / 0.5, 1.0 + 3.0 / 0.5]
    qv, _ = s.check_l(0.0, [math.nan, math.nan, math.nan], [0.0] * 3, TAU, th, [0.0] * 3)
    assert qv == pytest.approx(list(Q0), abs=1e-12)


def test_hold_start_logs_the_hold_pose():
    sup = SafetySupervisor(SafetyLimits.from_params(load_plant()), K)
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    sup.check_l(0.01, list(Q0), [0.0, 0.0, -2.8], list(TAU), th, [0.0, 0.0, -2.8])
    assert sup.events[1] == {"t": 0.01, "kind": "hold_start", "joint": None,
                             "detail": "safe hold at 0.2000, 0.5000, 1.0000 rad"}
    assert sup.hold_t == 0.01 and sup.holding is True


def test_motion_angle_counted_from_the_first_repeated_reading(sup):
    """J2's reading sticks at tick 1 (ticks 2-5 repeat it); 0.4 mrad of motor-side drift
    per tick: 1.2 mrad from the first repeat (tick 2) to tick 5 (moving), 0.8 mrad from
    tick 3: the fault is on tick 5, the 5th identical reading."""
    c = _Clock(sup)
    c.tick()
    for k in range(1, 6):
        qt = Q0 + np.array([0.0, 0.4e-3 * (k - 1), 0.0])
        raw = list(Q0 + np.array([1e-4 * k, 0.0, -1e-4 * k]))  # J2's reading stuck
        th = [a + b / kk for a, b, kk in zip(qt, TAU, K, strict=True)]
        sup.check_l(c.t, raw, [0.0] * 3, list(TAU), th, [0.0, 0.0, 0.0])
        c.t += DT
        assert sup.faulty[1] == (k == 5), k


def test_recovery_directly_after_the_fault_takes_exactly_recover_ticks(sup):
    c = _Clock(sup)
    _nan_fault(sup, c)
    for k in range(100):
        c.tick()
        assert sup.faulty[0] == (k < 99), k


def test_first_measurement_out_of_range_after_construction_or_reset_is_logged(sup):
    low = Q0 - np.array([0.0, 0.0, 1.0])  # J4 at 0.0 < 0.05
    c = _Clock(sup)
    c.tick(low, noise=0.0)
    assert [(e["kind"], e["joint"]) for e in sup.events] == [("range", "J4")]
    sup.reset()
    assert sup.holding is False and sup.events == []
    c.tick(low + 1e-4, noise=0.0)
    assert [(e["kind"], e["joint"]) for e in sup.events] == [("range", "J4")]


def test_clamp_reference_returns_a_bool(sup):
    assert sup.clamp_reference_l(0.0, list(Q0), [0.0] * 3, [0.0] * 3) is False
    assert sup.clamp_reference_l(0.0, [5.0, 0.5, 1.0], [0.0] * 3, [0.0] * 3) is True


def test_frozen_encoder_recovers_after_exactly_recover_ticks_valid_readings(sup):
    c = _Clock(sup)
    c.tick()
    th = [a + b / kk for a, b, kk in zip(Q0, TAU, K, strict=True)]
    for k in range(1, 6):  # J1 frozen while the motor moves: fault on the 5th reading
        sup.check_l(c.t, [Q0[0], Q0[1] + 1e-4 * k, Q0[2] - 1e-4 * k], [0.0] * 3, list(TAU),
                    th, [0.5, 0.0, 0.0])
        c.t += DT
    assert sup.faulty[0]
    for k in range(100):
        c.tick()
        assert sup.faulty[0] == (k < 99), k
