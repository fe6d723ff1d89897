"""Interaction observer and velocity filter: steady-state start, friction paths and edits,
state, parameters and their messages (complements ``test_observer_core.py``, which checks
the C core's arithmetic against a pure-Python reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.observer import (
    InteractionObserver,
    VelocityFilter,
    butterworth2,
    observer_filter,
)

DT = 0.001
BIAS = np.array([1.0, -2.0, 0.5])


class _Model:
    """Constant bias C q' + g and a q-dependent mass matrix (numpy API only)."""

    def bias(self, q, qd):
        return BIAS[:len(q)] + 0.1 * np.asarray(qd)

    def mass_matrix(self, q):
        return np.diag([0.5, 0.4, 0.1][:len(q)]) * (1.0 + 0.1 * np.asarray(q)[0])


class _TorqueOnly:
    def __init__(self, fm):
        self.fm = fm

    def torque(self, qd):
        return self.fm.torque(qd)


FM = FrictionModel(("J1", "J2", "J4"), [[1.0, 0.2, 0.1], [0.5, 0.3, 0.0], [2.0, -1.0, 1.0]],
                   0.05)
Q = [0.2, 0.5, 1.0]
QD = [0.3, -0.2, 0.4]
TAU_O = [0.7, 1.5, -0.2]


def _rest(qd, fm=None):
    f = np.zeros(3) if fm is None else fm.curve(np.asarray(qd))
    return BIAS + 0.1 * np.asarray(qd) - np.asarray(TAU_O) + f


@pytest.mark.parametrize("kind", ["none", "model", "torque-only"])
def test_first_update_is_the_steady_state_residual(kind):
    fm = {"none": None, "model": FM, "torque-only": _TorqueOnly(FM)}[kind]
    obs = InteractionObserver(_Model(), fm)
    assert obs.tau_e_hat is None
    out = obs.update(np.array(Q), np.array(QD), np.array(TAU_O), DT)
    np.testing.assert_allclose(out, _rest(QD, None if kind == "none" else FM), rtol=1e-12)
    np.testing.assert_array_equal(obs.tau_e_hat, out)
    # at rest (q' = 0, the same reading): the estimate stays at the statics every tick
    rest = InteractionObserver(_Model(), fm)
    first = rest.update_l(Q, [0.0] * 3, TAU_O, DT)
    np.testing.assert_allclose(first, _rest([0.0] * 3), rtol=1e-12)
    for _ in range(20):
        np.testing.assert_allclose(rest.update_l(Q, [0.0] * 3, TAU_O, DT), first, rtol=1e-9,
                                   atol=1e-12)


def test_observer_follows_edits_and_swaps_of_the_friction_model():
    fm = FrictionModel(FM.names, FM.params.copy(), FM.eps)
    obs = InteractionObserver(_Model(), fm)
    first = obs.update_l(Q, QD, TAU_O, DT)
    np.testing.assert_allclose(first, _rest(QD, fm), rtol=1e-12)
    fm.params[1, 0] += 2.0  # edited in place: the next start uses the new curve
    obs.reset()
    np.testing.assert_allclose(obs.update_l(Q, QD, TAU_O, DT), _rest(QD, fm), rtol=1e-12)
    fm.eps = 0.2  # its sign width too
    obs.reset()
    np.testing.assert_allclose(obs.update_l(Q, QD, TAU_O, DT), _rest(QD, fm), rtol=1e-12)
    obs.friction_model = None  # swapped: no friction
    obs.reset()
    np.testing.assert_allclose(obs.update_l(Q, QD, TAU_O, DT), _rest(QD), rtol=1e-12)
    obs.friction_model = _TorqueOnly(FM)  # the generic (numpy torque) path
    obs.reset()
    np.testing.assert_allclose(obs.update_l(Q, QD, TAU_O, DT), _rest(QD, FM), rtol=1e-12)
    obs.friction_model = fm  # back to a FrictionModel
    obs.reset()
    np.testing.assert_allclose(obs.update_l(Q, QD, TAU_O, DT), _rest(QD, fm), rtol=1e-12)


def test_a_new_sample_period_or_joint_count_rebuilds_the_filter():
    obs = InteractionObserver(_Model(), None)
    obs.update_l(Q, QD, TAU_O, DT)
    obs.update_l([0.21, 0.5, 1.0], QD, TAU_O, DT)
    out = obs.update_l(Q, QD, TAU_O, 0.002)  # new dt: coefficients for 2 ms
    assert len(out) == 3 and all(math.isfinite(x) for x in out)
    sec = obs.filter_sections(3, 0.002)
    assert sec[0] == observer_filter(15.0, 0.002, 0.25, "bessel")
    two = InteractionObserver(_Model(), None, cutoff_hz=[10.0, 12.0])
    with pytest.raises(ParameterError, match=r"^observer cutoff_hz has 2 values for 3 joints"):
        two.update_l(Q, QD, TAU_O, DT)


def test_observer_attributes_and_per_joint_cutoffs():
    obs = InteractionObserver(_Model(), None, cutoff_hz=12.0, mass_matrix_every=0, lead=0.5,
                              prototype="butterworth", damping=0.5)
    assert obs.cutoff_hz == 12.0 and obs.mass_matrix_every == 1 and obs.lead == 0.5
    assert obs.prototype == "butterworth" and obs.damping == 0.5
    per = InteractionObserver(_Model(), None, cutoff_hz=[8.0, 10.0, 14.0])
    assert per.cutoff_hz == [8.0, 10.0, 14.0]
    sec = per.filter_sections(3, DT)
    assert [s for s in sec] == [observer_filter(c, DT) for c in (8.0, 10.0, 14.0)]
    assert InteractionObserver(_Model(), None).filter_sections(2, DT) == [
        observer_filter(15.0, DT)] * 2


@pytest.mark.parametrize(("kw", "match"), [
    ({"cutoff_hz": 0.0}, r"^observer cutoff_hz and damping must be > 0"),
    ({"cutoff_hz": [10.0, -1.0, 10.0]}, r"^observer cutoff_hz and damping must be > 0"),
    ({"damping": 0.0}, r"^observer cutoff_hz and damping must be > 0"),
    ({"lead": -0.1}, r"^observer lead -0.1 must be a finite number >= 0 \(default 0.25\)"),
    ({"lead": math.inf}, r"^observer lead inf must be a finite number >= 0"),
    ({"prototype": "cheby"}, r"^observer prototype 'cheby' must be one of bessel, butterworth"),
])
def test_bad_observer_parameters_raise(kw, match):
    with pytest.raises(ParameterError, match=match):
        InteractionObserver(_Model(), None, **kw)


def test_cutoff_at_the_nyquist_frequency_raises():
    obs = InteractionObserver(_Model(), None, cutoff_hz=500.0)
    with pytest.raises(ParameterError, match=r"^observer cutoff_hz 500.0 must be below the "
                                             r"Nyquist frequency"):
        obs.filter_sections(3, DT)
    obs.filter_sections(3, 0.0009)  # 555 Hz Nyquist: fine


def test_lead_zero_filter_is_the_plain_low_pass():
    a, b = observer_filter(15.0, DT, lead=0.0)
    w = 2 * math.pi * 15.0
    # bilinear transform of c0 / (s^2 + c1 s + c0) for each Bessel pair
    from exocli.observer import BESSEL4_PAIRS

    for sec, (c1, c0) in zip((a, b), BESSEL4_PAIRS, strict=True):
        num, den = signal.bilinear([c0 * w * w], [1.0, c1 * w, c0 * w * w], fs=1 / DT)
        np.testing.assert_allclose(sec[:3], num, rtol=1e-10)
        np.testing.assert_allclose(sec[3:], den[1:], rtol=1e-10)


@pytest.mark.parametrize("fc", [5.0, 30.0, 120.0])
def test_butterworth2_equals_scipy(fc):
    b, a = signal.butter(2, fc, fs=1.0 / DT)
    got = butterworth2(fc, DT)
    np.testing.assert_allclose(got[:3], b, rtol=1e-10)
    np.testing.assert_allclose(got[3:], a[1:], rtol=1e-10)


@pytest.mark.parametrize("fc", [0.0, 500.0, -3.0])
def test_butterworth2_outside_0_nyquist_raises(fc):
    with pytest.raises(ParameterError, match=r"^filter cutoff .* Hz must be in \(0, 500\) Hz"):
        butterworth2(fc, DT)


def test_velocity_filter_per_joint_cutoffs_reset_and_new_period():
    vf = VelocityFilter([20.0, 40.0])
    assert vf.update_l([0.0, 0.0], DT) == [0.0, 0.0]  # first reading: at rest
    ys = [vf.update_l([1e-3 * k, -2e-3 * k], DT) for k in range(1, 400)]
    np.testing.assert_allclose(ys[-1], [1.0, -2.0], rtol=1e-6)  # a ramp's slope
    b0 = butterworth2(20.0, DT)[0]
    np.testing.assert_allclose(ys[0][0], b0 * 1.0, rtol=1e-12)  # first output: b0 x
    vf.reset()
    assert vf.update_l([5.0, 5.0], DT) == [0.0, 0.0]
    np.testing.assert_allclose(vf.update_l([5.001, 5.0], DT)[0], b0, rtol=1e-12)
    assert vf.update_l([5.0, 5.0], 0.002) == [0.0, 0.0]  # a new dt starts again at rest
    with pytest.raises(ParameterError, match=r"^velocity filter: 2 cutoffs for 3 joints"):
        vf.update_l([0.0, 0.0, 0.0], DT)
    one = VelocityFilter(30.0)
    assert one.cutoff_hz == 30.0 and len(one.update_l([0.0] * 3, DT)) == 3


@pytest.mark.parametrize("fc", [0.0, -1.0, math.nan, [30.0, math.inf]])
def test_velocity_filter_bad_cutoff_raises(fc):
    with pytest.raises(ParameterError, match=r"^velocity filter cutoff .* must be > 0 Hz"):
        VelocityFilter(fc)


def test_observer_defaults_and_low_cutoffs_accepted():
    obs = InteractionObserver(_Model(), None, cutoff_hz=0.5)
    assert obs.damping == 0.7071 and obs.mass_matrix_every == 4
    assert obs.lead == 0.25 and obs.prototype == "bessel"
    assert obs.filter_sections(3, DT)[0] == observer_filter(0.5, DT)
    bw = InteractionObserver(_Model(), None, cutoff_hz=10.0, lead=1.0, prototype="butterworth")
    assert bw.filter_sections(1, DT) == [observer_filter(10.0, DT, 1.0, "butterworth")]
    assert butterworth2(0.5, DT)[0] > 0
    assert len(VelocityFilter(0.5).update_l([0.0], DT)) == 1


class _ListModel(_Model):
    """Also has the list API, with different numbers: the observer must prefer it."""

    def bias_l(self, q, qd):
        return (BIAS + 1.0).tolist()

    def mass_matrix_l(self, q):
        return np.eye(3).tolist()


def test_observer_prefers_the_models_list_api():
    obs = InteractionObserver(_ListModel(), None)
    out = obs.update_l(Q, QD, TAU_O, DT)
    np.testing.assert_allclose(out, BIAS + 1.0 - np.asarray(TAU_O), rtol=1e-12)


def test_one_joint_and_a_changed_joint_count_work():
    from exocli.sim._plantcore import NMAX

    one = InteractionObserver(_Model(), None)
    np.testing.assert_allclose(one.update_l([0.1], [0.0], [0.2], DT),
                               [BIAS[0] - 0.2], rtol=1e-12)

    class _Big(_Model):
        def bias(self, q, qd):
            return np.zeros(len(q))

        def mass_matrix(self, q):
            return np.eye(len(q))

    big = InteractionObserver(_Big(), None)
    assert len(big.update_l([0.0] * NMAX, [0.0] * NMAX, [1.0] * NMAX, DT)) == NMAX
    with pytest.raises(ParameterError, match=rf"^the observer supports 1 to {NMAX} joints, "
                                             rf"not {NMAX + 1}"):
        big.update_l([0.0] * (NMAX + 1), [0.0] * (NMAX + 1), [1.0] * (NMAX + 1), DT)
    # 3 joints, then 1: the core is rebuilt for the new count and starts again
    obs = InteractionObserver(_Model(), None)
    obs.update_l(Q, QD, TAU_O, DT)
    np.testing.assert_allclose(obs.update_l([0.1], [0.0], [0.2], DT), [BIAS[0] - 0.2],
                               rtol=1e-12)


def test_velocity_filter_output_is_scipys_filter_of_the_encoder_difference():
    rng = np.random.default_rng(8)
    q = np.cumsum(rng.normal(0, 1e-3, 60))
    vf = VelocityFilter(40.0)
    out = [vf.update_l([x], DT)[0] for x in q]
    b, a = signal.butter(2, 40.0, fs=1.0 / DT)
    want = signal.lfilter(b, a, np.diff(q) / DT)
    assert out[0] == 0.0
    np.testing.assert_allclose(out[1:], want, rtol=1e-9, atol=1e-12)
