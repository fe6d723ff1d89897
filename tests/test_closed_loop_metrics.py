"""Issue #23's closed-loop goals: the measures on known signals, then each goal on short
sessions with the committed sample models (``sample_sessions/``, seed 7, one repetition).

Goals met here are plain tests; goals not met are strict xfails that carry the measured
value (they fail the suite as soon as the goal is met, so the marker goes with it).
Numbers are printed (``pytest -s``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exocli import closed_loop_metrics as clm
from exocli.impedance import ImpedanceParams, WeightingFunction, impedance_error
from exocli.pipeline import load_friction, load_grader, load_promp
from exocli.sim.params import load_plant
from exocli.sim.patients import Patient, load_profile
from exocli.sim.session import run_session

SAMPLE = Path(__file__).resolve().parent.parent / "sample_sessions"
IMPAIRED = ("damped-elbow", "weak-shoulder", "spastic-elbow", "spasm")
FAULTS = (("J1", "nan"), ("J2", "frozen"), ("J4", "nan"), ("J4", "frozen"))


# ------------------------------------------------------------------ the measures


def test_band_fraction_of_known_sines():
    fs = 100.0
    t = np.arange(0, 10, 1 / fs)
    x = np.c_[np.sin(2 * np.pi * 1.0 * t) + np.sin(2 * np.pi * 5.0 * t),  # half in band
              3 * np.sin(2 * np.pi * 0.5 * t), np.full(t.size, 2.0)]
    f = clm.band_fraction(x, fs)
    np.testing.assert_allclose(f, [0.5, 0.0, 0.0], atol=1e-9)
    assert float(clm.band_fraction(np.sin(2 * np.pi * 7.0 * t), fs)) == pytest.approx(1.0)


def test_lowpass_keeps_slow_and_removes_fast_content():
    fs = 100.0
    t = np.arange(0, 10, 1 / fs)
    slow, fast = np.sin(2 * np.pi * 0.5 * t), np.sin(2 * np.pi * 5.0 * t)
    np.testing.assert_allclose(clm.lowpass(slow + fast, fs, 2.0), slow, atol=1e-9)


def test_mid_crossings_per_second():
    t = np.arange(0, 2.0, 0.01)
    w = 10.5 + 4.5 * np.sign(np.sin(2 * np.pi * 2.0 * t + 0.1))  # 7 crossings in 1.99 s
    assert clm.mid_crossings_per_s(w, t, 10.5) == pytest.approx(7 / 1.99)
    assert clm.mid_crossings_per_s(np.full(t.size, 6.0), t, 10.5) == 0.0


def test_impedance_vector_is_the_impedance_error_over_c_d():
    rng = np.random.default_rng(0)
    a = [rng.normal(size=(5, 3)) for _ in range(5)]
    w = rng.uniform(6, 15, 5)
    z = clm.impedance_vector(*a, w, 30.0, 50.0)
    np.testing.assert_allclose(30.0 * z, impedance_error(*a, w, ImpedanceParams()), atol=1e-12)


def _trace(n=400, fs=100.0, **kw):
    t = np.arange(n) / fs
    zero = np.zeros((n, 3))
    base = dict(t=t, q=zero, qd=zero, q_true=zero, qd_true=zero, q_d=zero, qd_d=zero,
                tau_e_hat=zero, tau_e_true=zero, w=np.full(n, 6.0),
                hold=np.zeros(n, dtype=bool), events=[], joint_names=("J1", "J2", "J4"))
    base.update(kw)
    return clm.Trace(**base)


def test_hold_quality_counts_saturation_in_holds_except_braking_towards_a_limit():
    n = 400
    hold = np.zeros(n, dtype=bool)
    hold[100:200] = True
    q_true = np.tile([0.5, 0.5, 1.0], (n, 1))
    q_true[150:, 2] = 2.25  # J4 near its upper limit 2.3 from t = 1.5 s, moving up
    qd_true = np.zeros((n, 3))
    qd_true[150:, 2] = 0.3
    tau = np.zeros((n, 3))
    tau[120, 1] = -11.0
    tau[300, 0] = 50.0  # outside the hold: not counted
    ev = [{"t": 1.0, "kind": "hold_start", "joint": None},
          {"t": 1.1, "kind": "torque_limit", "joint": "J2"},  # in the hold
          {"t": 1.6, "kind": "torque_limit", "joint": "J4"},  # in the hold, towards a limit
          {"t": 2.0, "kind": "hold_end", "joint": None},
          {"t": 2.5, "kind": "torque_limit", "joint": "J1"}]  # after it
    tr = _trace(n, q_true=q_true, qd_true=qd_true, tau_e_true=tau, hold=hold, events=ev)
    hq = clm.hold_quality([tr], lower=[-0.3, -0.6, 0.0], upper=[1.6, 2.0, 2.3])
    assert (hq.saturation_events, hq.towards_limit_events) == (1, 1)
    assert hq.hold_s == pytest.approx(1.0)
    assert hq.max_abs_tau_e_nm == {"J1": 0.0, "J2": 11.0, "J4": 0.0}
    assert not hq.met()  # the saturation, and 11 Nm above the 10 Nm limit
    assert clm.hold_quality([_trace(n)], [-1] * 3, [3] * 3).met()


def test_observer_accuracy_against_a_fixed_denominator():
    n = 400
    true = np.tile([1.0, 2.0, 4.0], (n, 1))
    err = np.tile([0.3, 0.1, 0.2], (n, 1))
    qd = np.zeros((n, 3))
    qd[:200] = 0.1  # the first half moves
    err[:200] *= 0.5
    tr = _trace(n, tau_e_true=true, tau_e_hat=true + err, qd_true=qd)
    ref = clm.true_torque_rms([tr])
    ob = clm.observer_accuracy([tr], (2 * ref[0], 2 * ref[1]))  # a larger first session
    assert ref[0] == pytest.approx(np.sqrt(7.0))
    assert ob.per_joint["J2"] == pytest.approx(np.sqrt((0.05 ** 2 + 0.1 ** 2) / 2) / 4.0)
    assert ob.per_joint_moving["J4"] == pytest.approx(0.1 / 8.0)
    assert ob.j1_abs_nm == pytest.approx(np.sqrt((0.15 ** 2 + 0.3 ** 2) / 2))


def test_forecast_pairs_match_the_reference_clock_across_a_hold():
    # ticks every 10 ms of the reference clock, lead 20 ms; the clock holds 30 ms at 0.05 s
    t = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.08, 0.09, 0.10])
    t_ref = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.05, 0.06, 0.07])
    s_hat = np.array([0.0, 1.0, 3.0, 2.0, 5.0, 4.0, 4.5, 7.0, 6.0])
    pred = s_hat + np.array([2.0, 1.0, -1.0, 3.0, 1.0, 3.0, 1.5, 0.0, 0.0])
    fc = np.c_[t, t_ref, np.full(t.size, 0.02), s_hat, pred]
    p, a = clm.forecast_pairs(fc)
    # t_ref 0.05 appears twice: the later tick (after the hold) is the one matched
    np.testing.assert_allclose(p, [2.0, 1.0, -1.0, 3.0, 1.0, 3.0, 1.5])
    np.testing.assert_allclose(a, [3.0, 1.0, 2.0, 2.5, 2.0, 2.0, 1.5])
    assert clm.score_forecast_correlation(fc) == pytest.approx(np.corrcoef(p, a)[0, 1])
    assert clm.score_forecast_correlation([fc, fc]) == pytest.approx(np.corrcoef(p, a)[0, 1])
    assert np.isnan(clm.score_forecast_correlation(fc[:3]))  # one pair only


# ------------------------------------------------------------------ the goals on sessions


@pytest.fixture(scope="module")
def models():
    params = load_plant()
    names = params.active_names
    pr = load_promp(SAMPLE / "promp.mcap", names)
    return (params, pr, load_grader(SAMPLE / "grader.mcap", names),
            load_friction(SAMPLE / "friction.mcap", names))


def _log(models, profile, **settings):
    params, pr, gr, fr = models
    wearer = Patient(0, "drink", seed=0, repetition=7, joint_names=params.active_names,
                     profile=load_profile(profile, params.active_names))
    return run_session(params, pr.model, gr, fr, wearer, seed=7, band_k=pr.band_k,
                       **settings)


def _session(models, profile):
    return [clm.Trace.from_repetition(r) for r in _log(models, profile).repetitions]


@pytest.fixture(scope="module")
def impaired_logs(models):
    return {p: _log(models, p) for p in IMPAIRED}


@pytest.fixture(scope="module")
def impaired(impaired_logs):
    return {p: [clm.Trace.from_repetition(r) for r in log.repetitions]
            for p, log in impaired_logs.items()}


_FAULT = """description = "{mode} {joint} encoder for 0.3 s at 2 s"
[[events]]
kind = "sensor_dropout"
t = 2.0
duration = 0.3
joint = "{joint}"
mode = "{mode}"
"""


@pytest.mark.parametrize(("joint", "mode"), FAULTS)
def test_goal5_gentle_hold_on_a_sensor_fault(models, tmp_path, joint, mode):
    """A NaN or frozen encoder on any joint (the elbow too) during the movement: the hold
    sends no saturated command unless braking towards a range limit, and the true
    interaction torque during it stays below the wearer limit (10 Nm). Main's hold gave
    103 saturation events (frozen J4) and 105 (NaN J4) in 0.4 s, J4 peaking at 10.2 Nm
    (NaN J2)."""
    path = tmp_path / "fault.toml"
    path.write_text(_FAULT.format(joint=joint, mode=mode), encoding="utf-8")
    trs = _session(models, path)
    params = models[0]
    hq = clm.hold_quality(trs, params.lower, params.upper)
    print(f"\n[{joint} {mode}] {hq}")
    assert hq.hold_s > 0.2  # the fault did hold the robot
    assert hq.saturation_events == 0
    assert max(hq.max_abs_tau_e_nm.values()) < clm.WEARER_TORQUE_LIMIT_NM


@pytest.mark.parametrize("profile", IMPAIRED)
def test_goal3_no_ripple_of_the_error_and_no_chatter_of_w(impaired, profile):
    """3-10 Hz at most 10 % of the variance of q - q_d per joint; w crosses the middle of
    its range (10.5) at most twice per second. Main: damped-elbow 3.56 and weak-shoulder
    11.2 crossings per second."""
    rp = clm.ripple(impaired[profile], WeightingFunction().l2)
    print(f"\n[{profile}] {rp}")
    assert max(rp.error_fraction.values()) <= clm.RIPPLE_MAX_FRACTION
    assert rp.w_crossings_per_s <= clm.W_CROSSINGS_MAX_PER_S


@pytest.mark.parametrize("profile", [
    pytest.param("damped-elbow", marks=pytest.mark.xfail(
        strict=True, raises=AssertionError,
        reason="goal 3 not met on damped-elbow: 13.5 % of w's variance in "
        "3-10 Hz (main 11.1 %, goal 10 %)")),
    "weak-shoulder", "spastic-elbow", "spasm"])
def test_goal3_w_variance_outside_3_to_10_hz(impaired, profile):
    """At most 10 % of the variance of w in 3-10 Hz."""
    rp = clm.ripple(impaired[profile], WeightingFunction().l2)
    assert rp.w_fraction <= clm.RIPPLE_MAX_FRACTION


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="goal 1 not met: RMS(z)/RMS(q_d') from the truth "
                   "0.15-0.21 broadband (goal 0.10), 0.07-0.09 in 0-2 Hz (goal 0.05)")
@pytest.mark.parametrize("profile", ("damped-elbow", "spasm"))
def test_goal1_impedance_tracking(impaired, profile):
    tk = clm.impedance_tracking(impaired[profile], 30.0, 50.0)
    print(f"\n[{profile}] {tk}")
    assert tk.truth <= clm.TRACKING_MAX_BROADBAND
    assert tk.truth_low <= clm.TRACKING_MAX_LOW


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="goal 2 not met: on moving samples 0.09 "
                   "(damped-elbow) and 0.25 (spasm) of the true-torque RMS (goal 0.05)")
@pytest.mark.parametrize("profile", ("damped-elbow", "spasm"))
def test_goal2_observer_accuracy(impaired, profile):
    """One session per patient here: its own true-torque RMS is the first session's."""
    trs = impaired[profile]
    ob = clm.observer_accuracy(trs, clm.true_torque_rms(trs))
    print(f"\n[{profile}] {ob}")
    assert ob.met()


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="goal 4 not met: the MPC's predicted change of its "
                   "score over the horizon correlates 0.26 (damped-elbow) and 0.45 (spasm) "
                   "with the actual change (goal 0.6); docs/decisions.md, \"MPC score "
                   "model: prediction against shaping\"")
@pytest.mark.parametrize("profile", ("damped-elbow", "spasm"))
def test_goal4_mpc_score_model_predicts(impaired_logs, profile):
    r = impaired_logs[profile].repetitions[0]
    assert r.score_forecast.shape[1] == 5 and r.score_forecast.shape[0] > 500
    np.testing.assert_allclose(r.score_forecast[:, 2], 0.2)  # 20 MPC steps of 10 ms
    corr = clm.score_forecast_correlation(r.score_forecast)
    print(f"\n[{profile}] forecast correlation {corr:.3f}")
    assert corr >= clm.FORECAST_MIN_CORRELATION


@pytest.mark.parametrize("profile", IMPAIRED)
def test_goal4_mpc_on_keeps_fewer_samples_outside_the_safe_region(models, impaired_logs,
                                                                   profile):
    """The same trial with the MPC on and off: the fraction of MPC ticks with s > 3 is lower
    with it on. Measured on / off: damped-elbow 0.687 / 0.706, spasm 0.056 / 0.064,
    weak-shoulder 0.420 / 0.672, spastic-elbow 0.142 / 0.288."""
    on = impaired_logs[profile].repetitions[0]
    off = _log(models, profile, adjust=False).repetitions[0]
    f_on, f_off = float(np.mean(on.mpc_s > 3.0)), float(np.mean(off.mpc_s > 3.0))
    print(f"\n[{profile}] s > 3: MPC on {f_on:.3f}, off {f_off:.3f}")
    assert f_on < f_off


def test_the_session_file_carries_the_forecast_and_a_remote_planners_does_not(
        impaired_logs, tmp_path):
    """``/mpc/score_forecast`` holds the planner's forecast rows as they are in memory; a
    repetition without them (a remote planner's) writes no such channel."""
    import dataclasses

    from exocli.mcapio import McapWriter
    from exocli.pipeline import _write_session

    log = impaired_logs["spasm"]
    path = tmp_path / "s.mcap"
    with McapWriter(path, parameters={"stage": "test"}) as w:
        _write_session(w, log, "spasm", "drink", float(log.info["duration_mean_s"]))
    back = clm.forecast_from_session(path)
    assert back is not None and len(back) == 1
    np.testing.assert_array_equal(back[0], log.repetitions[0].score_forecast)
    q = clm.forecast_quality("spasm", [path, path])
    assert q is not None and q.sessions == 2
    assert q.correlation == pytest.approx(clm.score_forecast_correlation(back[0]))
    assert clm.unsafe_fraction(path) == pytest.approx(
        float(np.mean(log.repetitions[0].s > clm.SAFE_SCORE)))
    remote = dataclasses.replace(log, repetitions=[dataclasses.replace(
        log.repetitions[0], score_forecast=None)])
    path2 = tmp_path / "remote.mcap"
    with McapWriter(path2, parameters={"stage": "test"}) as w:
        _write_session(w, remote, "spasm", "drink", float(log.info["duration_mean_s"]))
    assert clm.forecast_from_session(path2) is None
    assert clm.forecast_quality("spasm", [path2]) is None
    md = clm.forecast_markdown([], [], "note")
    assert any("not measured" in line for line in md)
