"""Closed-loop sessions on short settings (seeded): safety, adjustment, impedance, faults.

Fixture: a ProMP fitted on 4 quick transparent-mode recordings and a small grader trained
on 6 healthy sessions run under the session's own controller with the ProMP reference
(the interaction-torque features of transparent recordings differ from those of an
impedance-controlled session; a grader trained on recordings only scored every healthy
session far outside the safe region), and the friction model identified on the ProMP's
mean (every session of the pipeline runs with one). Numbers are printed (``pytest -s``).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from exocli.friction import FrictionModel
from exocli.impedance import WeightingFunction
from exocli.pipeline import promp_reference
from exocli.safety import SafetyLimits
from exocli.sim.identification import identify_friction
from exocli.sim.params import load_plant
from exocli.sim.patients import Patient, load_profile
from exocli.sim.session import (
    SessionLog,
    quick_models,
    run_session,
    score_episodes,
    session_mpc_config,
)

PROFILES = ("healthy", "damped-elbow", "weak-shoulder", "spastic-elbow", "spasm",
            "sensor-dropout")


@pytest.fixture(scope="module")
def setup():
    """Plant, ProMP, grader and the friction model identified on that ProMP's mean.

    Sessions always run with an identified friction model (``run-session --friction``);
    the identification here is the pipeline's (``identify-friction``, default law), 30 s.
    """
    t0 = time.perf_counter()
    params = load_plant()
    promp, grader = quick_models(params)
    q_f, qd_f, qdd_f = promp_reference(promp, params.dt)
    res = identify_friction(params, q_f, qd_f, qdd_f, duration_s=30.0, seed=0)
    friction = FrictionModel(params.active_names, res.psi, res.eps)
    print(f"\nfixture {time.perf_counter() - t0:.1f} s, ProMP duration "
          f"{promp.duration_mean:.2f} s, friction identified (converged {res.converged}): "
          f"{np.round(res.psi, 3).tolist()}")
    return params, promp, grader, friction


def _patient(params, profile):
    return Patient(0, "drink", seed=0, repetition=7, joint_names=params.active_names,
                   profile=load_profile(profile))


def _report(name: str, log: SessionLog, wall: float) -> dict:
    sm = log.summary()
    ev = sm.pop("safety_events")
    sm["events"] = [(e["t"], e["kind"], e["joint"]) for e in ev
                    if e["kind"] != "torque_limit"][:10]
    sm["n_torque_limit_events"] = sum(e["kind"] == "torque_limit" for e in ev)
    r = log.repetitions[0]
    print(f"\n[{name}] wall {wall:.2f} s for {r.t[-1]:.2f} s simulated: "
          + json.dumps(sm, default=float))
    return sm


@pytest.fixture(scope="module")
def sessions(setup):
    params, promp, grader, friction = setup
    out = {}
    for prof in PROFILES:  # the closed loop as shipped: MPC on
        t0 = time.perf_counter()
        log = run_session(params, promp, grader, friction, _patient(params, prof), seed=7)
        out[prof] = (log, _report(prof, log, time.perf_counter() - t0))
    return out


def test_controller_reference_is_at_the_measurement_time(sessions, setup):
    """At tick k the controller gets the reference of clock k (the time of the measurement
    it acts on), not of k + 1: without a hold the logged reference clock equals the
    physical time, sample for sample, and with the MPC off the adjusted reference is the
    ProMP mean at that time (z = t / duration_mean while z <= 1)."""
    params, promp, grader, friction = setup
    log, _ = sessions["healthy"]
    r = log.repetitions[0]
    assert not r.hold.any()
    np.testing.assert_allclose(r.t_ref, r.t, atol=1e-12)
    off = run_session(params, promp, grader, friction, _patient(params, "healthy"), seed=7,
                      adjust=False).repetitions[0]
    np.testing.assert_allclose(off.t_ref, off.t, atol=1e-12)
    np.testing.assert_array_equal(off.q_d, off.q_ref)
    z = off.t / promp.duration_mean
    inside = z <= 1.0
    q_mean, qd_mean = promp.mean_trajectory(z=z[inside])
    np.testing.assert_allclose(off.q_ref[inside], q_mean, atol=1e-12)
    np.testing.assert_allclose(off.qd_ref[inside], qd_mean, atol=1e-12)


@pytest.mark.parametrize("profile", PROFILES)
def test_no_limit_violated_and_in_band(sessions, setup, profile):
    log, sm = sessions[profile]
    assert not sm["limits_violated"], sm["truth_max"]
    assert sm["mpc"]["in_band_fraction"] == 1.0
    assert sm["mpc"]["solved_fraction"] >= 0.999, sm["mpc"]
    assert log.info["mpc"] == "exocli.mpc.TrajectoryAdjuster"
    r = log.repetitions[0]
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.u))
    assert r.q.shape == r.q_ref.shape == r.impedance_error.shape
    # one repetition: its own figures are the pooled ones
    (pr,) = sm["per_repetition"]
    assert pr["rmse_deg"] == pytest.approx(sm["rmse_deg"]) and pr["mean_w"] == pytest.approx(
        sm["mean_w"]) and pr["mean_abs_tau_e_nm"] == pytest.approx(sm["mean_abs_tau_e_nm"])
    # the band barrier: inside the band at every logged tick, not only at the MPC's
    live = ~r.hold
    assert np.all(r.q_d[live] >= r.band_lo[live] - 1e-12)
    assert np.all(r.q_d[live] <= r.band_hi[live] + 1e-12)
    # the adjusted reference never asks for more than the MPC's velocity bound (the brake
    # threshold), band barrier or not
    v_max = session_mpc_config(100.0, SafetyLimits.from_params(setup[0])).limits(
        len(log.joint_names))[2]
    assert np.all(np.abs(r.qd_d) <= v_max + 1e-9), np.abs(r.qd_d).max(axis=0)


def test_spasm_raises_w_within_50ms_and_relaxes(sessions, setup):
    """The spasm (0.3 s at 2 s) takes the score above the grader's threshold and w above
    the middle of its range within 50 ms, and w relaxes afterwards. Both crossings are
    asserted to happen (``np.argmax`` of an all-false array is 0, which read as a crossing
    at the onset when w never rose)."""
    log, _ = sessions["spasm"]
    grader = setup[2]
    r = log.repetitions[0]
    w_lo, w_hi = WeightingFunction().bounds
    w_mid = 0.5 * (w_lo + w_hi)
    onset, end = 2.0, 2.3  # profile: 0.3 s spasm at 2 s
    before = (r.t > 1.0) & (r.t < 1.9)
    assert np.mean(r.w[before]) < w_lo + 1.0  # safe before
    assert not np.any(r.w[before] > w_mid)
    after = r.t >= onset
    s_up = r.s[after] > grader.threshold
    w_up = r.w[after] > w_mid
    assert s_up.any() and w_up.any()  # they do rise
    t_s = r.t[after][np.argmax(s_up)]
    t_w = r.t[after][np.argmax(w_up)]
    print(f"\nspasm: s > threshold {grader.threshold:.1f} at +{1e3 * (t_s - onset):.0f} ms, "
          f"w > mid at +{1e3 * (t_w - onset):.0f} ms; max s during spasm "
          f"{r.s[(r.t >= onset) & (r.t < end)].max():.1f}, max w "
          f"{r.w[(r.t >= onset) & (r.t < end)].max():.2f}")
    assert 0.0 <= t_s - onset <= 0.050 and 0.0 <= t_w - onset <= 0.050
    # w near its upper bound during the spasm, not only past the middle
    assert r.w[(r.t >= onset) & (r.t < end)].max() > w_hi - 0.5
    relaxed = (r.t > end + 0.5) & (r.t < end + 1.5)
    assert np.mean(r.w[relaxed]) < w_lo + 1.0
    # ... and logged: a score_unsafe event starts within 50 ms of the onset
    ep = [e for e in r.events if e["kind"] == "score_unsafe"]
    assert any(0.0 <= e["t"] - onset <= 0.050 for e in ep), ep
    print(f"score_unsafe events: {[(e['t'], e['detail']) for e in ep]}")


def _eq17_of_the_filtered_score(r, wf, fall=0.15, rise=0.02, dt=0.01):
    """w that eq. 17 gives for the first-order low-passed score of the MPC ticks (time
    constant ``rise`` while the score rises, ``fall`` while it falls: ``RuntimeConfig.
    weight_attack_s`` / ``weight_filter_s``), at every logged sample (the latest MPC
    tick's)."""
    a_fall, a_rise = 1.0 - np.exp(-dt / fall), 1.0 - np.exp(-dt / rise)
    sf = np.empty(r.mpc_s.size)
    for k, x in enumerate(r.mpc_s):
        sf[k] = x if k == 0 else sf[k - 1] + (a_rise if x > sf[k - 1] else a_fall) * (
            x - sf[k - 1])
    idx = np.searchsorted(r.mpc_t, r.t + 1e-9, side="right") - 1
    return wf(sf[idx])


@pytest.mark.parametrize("profile", ("spasm", "damped-elbow", "sensor-dropout"))
def test_logged_w_is_eq17_of_the_logged_score(sessions, profile):
    """Outside a safe hold every logged w is eq. 17, ``l1 tanh(-s / m + h) + l2``
    (``WeightingFunction``, the paper's parameters), of the logged score low-passed (0.02 s
    rising, 0.15 s falling); during a hold w keeps its value from the last sample before the hold (a
    controlled stop, not a stiffer impedance)."""
    log, _ = sessions[profile]
    r = log.repetitions[0]
    wf = WeightingFunction()
    live = ~r.hold
    assert live.sum() > 100
    np.testing.assert_allclose(r.w[live], _eq17_of_the_filtered_score(r, wf)[live],
                               rtol=1e-12, atol=1e-12)
    for k in np.flatnonzero(r.hold & ~np.r_[False, r.hold[:-1]]):  # each hold's start
        end = k + np.argmax(~r.hold[k:]) if (~r.hold[k:]).any() else r.hold.size
        np.testing.assert_array_equal(r.w[k:end], r.w[k - 1])
    if profile == "spasm":  # the score crosses the transition: w takes many values
        assert np.ptp(r.w[live]) > 0.5 * (wf.bounds[1] - wf.bounds[0])


def test_logged_w_follows_a_non_default_weighting(setup):
    """The same with Fig. 4's weighting passed to ``run_session`` (m = 0.4, h = 10: w from
    1 to 10 over 3 < s < 5): the closed loop uses the given l1, m, h, l2, not the paper's
    defaults or a variant of them."""
    params, promp, grader, friction = setup
    wf = WeightingFunction(l1=-4.5, l2=5.5, m=0.4, h=10.0)
    log = run_session(params, promp, grader, friction, _patient(params, "spasm"), seed=7,
                      weighting=wf)
    r = log.repetitions[0]
    live = ~r.hold
    np.testing.assert_allclose(r.w[live], _eq17_of_the_filtered_score(r, wf)[live],
                               rtol=1e-12, atol=1e-12)
    assert log.info["weighting"] == {"l1": -4.5, "m": 0.4, "h": 10.0, "l2": 5.5}
    mid = (r.s[live] > 3.0) & (r.s[live] < 5.0)  # samples inside the transition zone
    print(f"\nFig. 4 weighting: {mid.sum()} samples in the transition, w range "
          f"{r.w[live].min():.2f}-{r.w[live].max():.2f}")
    assert mid.sum() >= 1


def test_score_episodes_merge_short_gaps():
    t = np.arange(0.0, 1.0, 0.01)
    s = np.zeros_like(t)
    s[10:20] = 5.0   # 0.10-0.19 s
    s[25:30] = 9.0   # 0.05 s later: the same episode
    s[60:61] = 4.0   # a separate one-sample episode
    ev = score_episodes(t, s, 3.0)
    assert [e["t"] for e in ev] == [0.1, 0.6] and {e["kind"] for e in ev} == {"score_unsafe"}
    assert "for 0.19 s (peak 9.0)" in ev[0]["detail"]
    assert score_episodes(t, s, np.inf) == [] and score_episodes(t, np.zeros_like(t), 3.0) == []


def test_sensor_dropout_safe_hold_between_0_and_10ms_after_the_fault(sessions):
    log, sm = sessions["sensor-dropout"]
    r = log.repetitions[0]
    ev = r.events
    nan = [e for e in ev if e["kind"] == "sensor_nan"]
    hold = [e for e in ev if e["kind"] == "hold_start"]
    end = [e for e in ev if e["kind"] == "hold_end"]
    assert nan and nan[0]["joint"] == "J2"
    # the hold begins between the fault (2.5 s) and 10 ms after it, not before it
    assert 2.5 <= nan[0]["t"] and hold and 0.0 <= hold[0]["t"] - 2.5 <= 0.010
    assert hold[0]["t"] >= nan[0]["t"]
    assert not r.hold[r.t < 2.5].any()
    assert end and end[0]["t"] > 2.7  # valid again for recover_ticks after the 0.2 s fault
    print(f"\ndropout: hold at +{1e3 * (hold[0]['t'] - 2.5):.0f} ms, released at "
          f"{end[0]['t']:.3f} s, hold {sm['hold_s']:.2f} s")
    assert np.all(r.hold[(r.t > 2.51) & (r.t < 2.7)])
    assert np.all(np.isnan(r.q_raw[(r.t > 2.51) & (r.t < 2.69), 1]))


def test_hold_in_a_narrow_band_resumes_inside_it_smoothly(setup):
    """The dropout's hold in a band of +-0.2 sigma: the hold brings the reference to a
    controlled stop from its own (in-band) state instead of jumping it to the measured
    pose, so it resumes inside the band (no ``band_return``, in the band at every MPC
    tick) with bounded velocity and acceleration; with the jump to the measured pose it
    resumed 31 mrad outside (a ``band_return``, the reference back within a_max)."""
    params, promp, grader, friction = setup
    lim = SafetyLimits.from_params(params)
    cfg = session_mpc_config(100.0, lim)
    log = run_session(params, promp, grader, friction, _patient(params, "sensor-dropout"),
                      seed=7, band_k=0.2, mpc=cfg)
    sm = log.summary()
    r = log.repetitions[0]
    kinds = [e["kind"] for e in sm["safety_events"]]
    assert "hold_start" in kinds and "hold_end" in kinds
    assert "band_return" not in kinds
    assert not sm["limits_violated"], sm["truth_max"]
    assert np.all(r.mpc_in_band) and sm["mpc"]["max_band_excess_rad"] == 0.0
    v_max, a_max = cfg.limits(len(params.active_names))[2:]
    assert np.all(np.abs(r.qd_d) <= v_max)
    # the velocity changes by at most a_max per 10 ms log step, the hold's stop included
    assert np.all(np.abs(np.diff(r.qd_d, axis=0)) <= a_max * 0.01 + 1e-9)
    print(f"\nnarrow band, dropout hold: in band {sm['mpc']['in_band_fraction']:.3f} of "
          "MPC ticks")


def test_reference_velocity_capped_at_the_mpc_bound(setup):
    """With an MPC velocity bound below what the band's edges and the plan ask for, the
    adjusted reference keeps to it at every tick; where it falls behind an edge it returns
    to the ProMP reference (logged), and no limit is violated."""
    params, promp, grader, friction = setup
    lim = SafetyLimits.from_params(params)
    cfg = replace(session_mpc_config(100.0, lim), v_max=0.3)
    log = run_session(params, promp, grader, friction, _patient(params, "healthy"), seed=7,
                      mpc=cfg)
    sm = log.summary()
    r = log.repetitions[0]
    assert np.abs(r.qd_ref).max() > 0.5  # the plan is faster than the bound
    assert np.abs(r.qd_d).max() <= 0.3 + 1e-12
    assert not sm["limits_violated"], sm["truth_max"]
    assert sm["mpc"]["in_band_fraction"] < 1.0  # it falls behind the band ...
    assert any(e["kind"] == "band_return" for e in sm["safety_events"])  # ... and says so
    print(f"\nv_max 0.3 rad/s: in band {sm['mpc']['in_band_fraction']:.3f}, "
          f"{sum(e['kind'] == 'band_return' for e in sm['safety_events'])} returns")


def test_observer_within_10_percent_on_damped_elbow(sessions):
    """The observer's tau_e_hat against the simulator's truth, pooled over the joints and
    per joint (J1 carries the smallest torque and sits near zero speed, where the friction
    estimate is least exact: measured 0.23 there, reported, not asserted). Measured pooled
    0.075, J2 0.073, J4 0.072 (the controller one tick ahead of the measurement, before:
    0.073 / 0.064 / 0.071, J1 0.25)."""
    log, sm = sessions["damped-elbow"]
    rel = sm["observer_rel_rms"]
    live = np.concatenate([~r.hold for r in log.repetitions])
    est = np.concatenate([r.tau_e_hat for r in log.repetitions])[live]
    true = np.concatenate([r.tau_e_true for r in log.repetitions])[live]
    pooled = float(np.sqrt(np.mean((est - true) ** 2)) / np.sqrt(np.mean(true ** 2)))
    print(f"\nobserver relative RMS (damped-elbow): pooled {pooled:.3f}, per joint {rel}")
    assert abs(rel["all"] - pooled) < 0.01  # the summary's pooled figure (holds included)
    assert pooled <= 0.10
    assert rel["J2"] <= 0.10 and rel["J4"] <= 0.10


_TREMOR = """description = "damped-elbow with a 5 Hz tremor on J2 and J4"
slowness = 1.2
[joints.J2]
tremor_amplitude = 3.0
tremor_frequency = 5.0
[joints.J4]
range_scale = 0.7
offset = 0.25
extra_damping = 6.0
tremor_amplitude = 3.0
tremor_frequency = 5.0
"""


def test_observer_follows_fast_interaction_torque(setup, tmp_path):
    """Interaction torque with 5 Hz content (a tremor), MPC on: where the former residual
    filter resonated (|F| 1.64 at 5 Hz, 2.16 peak; ``exocli/observer.py``). Measured pooled
    relative RMS: 0.143 with the default observer, 0.256 with the former filter."""
    params, promp, grader, friction = setup
    (tmp_path / "tremor.toml").write_text(_TREMOR, encoding="utf-8")
    wearer = Patient(0, "drink", seed=0, repetition=7, joint_names=params.active_names,
                     profile=load_profile(tmp_path / "tremor.toml", params.active_names))
    pooled = {}
    for name, kw in (("default", None), ("former", {"cutoff_hz": 10.0, "lead": 1.0,
                                                    "prototype": "butterworth"})):
        r = run_session(params, promp, grader, friction, wearer, seed=7,
                        observer=kw).repetitions[0]
        err, true = r.tau_e_hat - r.tau_e_true, r.tau_e_true
        pooled[name] = float(np.sqrt(np.sum(err ** 2) / np.sum(true ** 2)))
    print(f"\nobserver pooled relative RMS with a 5 Hz tremor: {pooled}")
    assert pooled["default"] <= 0.18
    assert pooled["former"] >= 0.20  # the case discriminates


# measured today (this fixture, MPC on, identified friction; estimate / truth):
# damped-elbow 2.02 / 2.06, spasm 4.39 / 4.54
_IMPEDANCE_RATIO_BOUND = {"damped-elbow": 2.3, "spasm": 4.9}


@pytest.mark.parametrize("profile", ("spasm", "damped-elbow"))
def test_impedance_error_ratio_within_the_measured_bound(sessions, profile):
    """Impedance-error RMS over RMS(tau_e / w), pooled (estimate and truth), within ~12 %
    of today's measurement: a regression bound, not the paper's goal. The goal of 0.10 is
    out of reach of this plant and sensors (w K_d = 300-750 Nm/rad at or above the SEA
    springs; torque and w steps that eq. 16 answers with a velocity step; J4's falling
    friction branch seen through a 30 Hz velocity; ImpedanceController doc,
    docs/decisions.md)."""
    _, sm = sessions[profile]
    est, true = sm["impedance_error_ratio"]["all"], sm["impedance_error_ratio_true"]["all"]
    print(f"\n[{profile}] impedance error ratio measured {sm['impedance_error_ratio']}, "
          f"truth {sm['impedance_error_ratio_true']}")
    assert est <= _IMPEDANCE_RATIO_BOUND[profile]
    assert true <= _IMPEDANCE_RATIO_BOUND[profile]


def test_impedance_error_truth_logged_and_reference_stops_smoothly(sessions):
    log, sm = sessions["damped-elbow"]
    r = log.repetitions[0]
    assert r.impedance_error_true is not None and r.impedance_error_true.shape == r.q.shape
    assert set(sm["impedance_error_ratio_true"]) == {*log.joint_names, "all"}
    # stop_s = 0.15: the reference velocity ramps to 0 after the ProMP end (no step)
    dv = np.abs(np.diff(r.qd_d, axis=0))
    assert dv.max() < 0.2, dv.max()  # the step was ~0.8 rad/s on J2
    end = r.t > r.t[-1] - 0.2
    np.testing.assert_allclose(r.qd_ref[end], 0.0, atol=1e-12)  # the plan is at rest
    # the MPC may still yield to the patient at the end, slowly (measured 0.046 rad/s)
    assert np.abs(r.qd_d[end]).max() < 0.1


def test_mpc_moves_the_reference_towards_the_patient_and_lowers_the_torque(sessions, setup):
    """On damped-elbow the adjuster moves the reference inside the band towards the patient
    (the score's impedance path, ``torque_coupling``): the adjustment ``q_d - q_ref`` has
    the sign of the interaction torque the patient applies (the torque he exerts against
    the plan, from the same session without the MPC), and the mean interaction torque is
    lower than without the MPC (measured 7.24 vs 7.27 Nm with this small grader and the
    identified friction; docs/decisions.md, "MPC model and solver", for the pipeline's).
    On a healthy wearer (score inside the safe region) it stays on the plan."""
    params, promp, grader, friction = setup
    log_on, sm_on = sessions["damped-elbow"]
    log_off = run_session(params, promp, grader, friction, _patient(params, "damped-elbow"),
                          seed=7, adjust=False)
    sm_off = log_off.summary()
    r, off = log_on.repetitions[0], log_off.repetitions[0]
    adj = r.q_d - r.q_ref
    dev = np.rad2deg(np.sqrt(np.mean(adj ** 2, axis=0)))
    rh = sessions["healthy"][0].repetitions[0]
    dev_h = np.rad2deg(np.sqrt(np.mean((rh.q_d - rh.q_ref) ** 2, axis=0)))
    n = min(len(r.t), len(off.t))
    moved = np.abs(adj[:n]) > np.deg2rad(0.5)  # where the adjustment is more than 0.5 deg
    agree_off = np.sign(adj[:n]) == np.sign(off.tau_e_hat[:n])
    agree_on = np.sign(adj) == np.sign(r.tau_e_hat)
    frac_off = agree_off[moved].mean()
    frac_on = agree_on[np.abs(adj) > np.deg2rad(0.5)].mean()
    work = np.sum(adj[:n] * off.tau_e_hat[:n], axis=0)  # > 0: along the patient's torque
    print(f"\nadjustment RMS (deg) damped-elbow {dev.round(2)}, healthy {dev_h.round(2)}; "
          f"mean |tau_e| MPC on {sm_on['mean_abs_tau_e_nm']:.3f}, off "
          f"{sm_off['mean_abs_tau_e_nm']:.3f} Nm; adjustment along the patient's torque: "
          f"{frac_off:.3f} of the moved samples (torque without the MPC), {frac_on:.3f} "
          f"(with it); sum adj * tau_e_off per joint {work.round(3)}")
    assert dev.max() > 0.5 and dev_h.max() < 0.5 * dev.max()
    assert moved.sum() > 50
    assert frac_off > 0.5 and frac_on > 0.5
    assert np.all(work[dev > 0.5] > 0)
    assert sm_on["mean_abs_tau_e_nm"] < sm_off["mean_abs_tau_e_nm"]
    assert np.all(off.q_d == off.q_ref)


def test_score_reference_is_zero_score_under_the_compression(setup, monkeypatch):
    """Eq. 11's score reference is s = 0. The MPC sees the compressed score
    ``s_hat = b (1 + 2 ln((s + b) / 2b))``, so the reference it is given must be
    ``s_hat(0)``, not 0 (that is s = 0.21 b: with a score cost, q_s > 0, the MPC then
    pushed a healthy wearer's score up, mean s 2.72 against 1.30 with the sample models,
    measured). Checked with a score cost on (the session's own setting has q_s = 0)."""
    import dataclasses

    from exocli import mpc
    from exocli.safety import SafetyLimits
    from exocli.sim.session import session_mpc_config

    params, promp, grader, friction = setup
    cfg = dataclasses.replace(session_mpc_config(100.0, SafetyLimits.from_params(params)),
                              q_s=1.0)
    refs = []
    step = mpc.TrajectoryAdjuster.step

    def spy(self, x0, x_ref, *a, **kw):
        refs.append(np.array(x_ref[:, 0]))
        return step(self, x0, x_ref, *a, **kw)

    monkeypatch.setattr(mpc.TrajectoryAdjuster, "step", spy)
    run_session(params, promp, grader, friction, _patient(params, "healthy"), seed=7,
                mpc=cfg)
    b = cfg.s_max
    s_ref = np.concatenate(refs)
    s_of = 2.0 * b * np.exp((s_ref / b - 1.0) / 2.0) - b  # the compression's inverse
    assert len(refs) > 100
    np.testing.assert_allclose(s_of, 0.0, atol=1e-12)


def test_mpc_fallback_returns_to_the_promp_reference(setup, monkeypatch):
    """A failed solve falls back to the ProMP reference (docs/design.md, section 'MPC'): the
    adjusted reference is pulled back onto it within the acceleration limit. Forced here: every MPC
    tick after 2 s of a damped-elbow session (where the MPC has moved the reference off
    the plan, 3 deg here) fails: from 0.5 s later on, median 0.06 deg off the plan, at most
    0.2 deg (measured; the pull is limited to the MPC's a_max)."""
    from exocli import mpc

    params, promp, grader, friction = setup
    step = mpc.TrajectoryAdjuster.step
    clock = {"k": 0}

    def failing(self, x0, x_ref, *a, **kw):
        clock["k"] += 1
        if clock["k"] > 200:  # 100 Hz: after 2 s
            return self._fallback(np.asarray(x0, dtype=float), np.asarray(x_ref, dtype=float),
                                  "forced failure", 0.0, 0.0)
        return step(self, x0, x_ref, *a, **kw)

    monkeypatch.setattr(mpc.TrajectoryAdjuster, "step", failing)
    log = run_session(params, promp, grader, friction, _patient(params, "damped-elbow"), seed=7)
    r = log.repetitions[0]
    off = np.rad2deg(np.abs(r.q_d - r.q_ref)).max(axis=1)
    before = off[(r.t > 1.0) & (r.t < 2.0)].max()
    after = off[r.t > 2.5]
    print(f"\nadjustment before the failures {before:.2f} deg; from 0.5 s after: median "
          f"{np.median(after):.3f}, max {after.max():.3f} deg")
    assert before > 0.5  # the MPC had moved the reference
    # without the pull it coasted on (the fallback's u0 = 0) towards the band's edge
    assert np.median(after) < 0.1 and after.max() < 0.5
    assert sum(e["kind"] == "mpc_fallback" for e in r.events) > 100
    assert not log.summary()["limits_violated"]


def test_score_safe_flag_uses_the_graders_threshold(setup, tmp_path):
    """``/grader/score``'s ``safe`` is ``s < threshold`` of the session's grader (it was
    always 3, the default of ``train-grader --threshold``)."""
    import copy

    from exocli.mcapio import McapWriter, read_mcap
    from exocli.pipeline import _write_session

    params, promp, grader, friction = setup
    g = copy.copy(grader)
    g.threshold = 1.5  # scores scale with it: s = threshold (e - e_50) / (e_q - e_50)
    log = run_session(params, promp, g, friction, _patient(params, "damped-elbow"), seed=7)
    out = tmp_path / "s.mcap"
    with McapWriter(out, inputs=[], parameters={"stage": "test"}) as w:
        _write_session(w, log, "damped-elbow", "drink", float(promp.duration_mean))
    msgs = [m for _, m in read_mcap(out).messages["/grader/score"]]
    s = np.array([m["s"] for m in msgs])
    assert np.any((s >= 1.5) & (s < 3.0)) and np.any(s < 1.5)
    assert [m["safe"] for m in msgs] == (s < 1.5).tolist()
