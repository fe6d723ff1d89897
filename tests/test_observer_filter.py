"""The residual filter ``F`` of the interaction-torque observer: shape and defaults.

The former default (4th-order Butterworth at 10 Hz with the whole first-order lag removed
by a lead zero) resonates: ``|F|`` peaks at 2.16 near 8.5 Hz, and in the pipeline's
damped-elbow sessions (interaction torque with 3-7 Hz content) that resonance was the
largest part of the observer's error (``exocli/observer.py``). These tests keep the
default free of it; ``tests/test_session.py`` checks the effect in closed loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import bessel, freqs, freqz

from exocli.errors import ParameterError
from exocli.observer import (
    BESSEL4_PAIRS,
    DEFAULT_CUTOFF_HZ,
    DEFAULT_LEAD,
    InteractionObserver,
    _biquad,
    observer_filter,
)

DT = 0.001


def _response(sections, f_hz: np.ndarray, dt: float = DT) -> np.ndarray:
    """Frequency response of the cascade of biquads ``(b0, b1, b2, a1, a2)``."""
    h = np.ones(len(f_hz), dtype=complex)
    for s in sections:
        _, hs = freqz(s[:3], [1.0, *s[3:]], worN=f_hz, fs=1.0 / dt)
        h *= hs
    return h


def test_default_filter_unit_gain_no_resonance():
    secs = observer_filter(DEFAULT_CUTOFF_HZ, DT)
    assert (DEFAULT_CUTOFF_HZ, DEFAULT_LEAD) == (15.0, 0.25)
    f = np.linspace(0.01, 499.0, 20000)
    h = _response(secs, f)
    dc = math.prod(sum(x[:3]) / (1.0 + x[3] + x[4]) for x in secs)
    assert abs(dc - 1.0) < 1e-12  # unit DC gain
    assert np.abs(h).max() <= 1.0 + 1e-6  # never amplifies (measured max 1.0000)
    # tracking error |F - 1| at 1 / 2 / 5 Hz: measured 0.106 / 0.211 / 0.519
    err = np.abs(_response(secs, np.array([1.0, 2.0, 5.0])) - 1.0)
    np.testing.assert_allclose(err, [0.106, 0.211, 0.519], atol=0.005)
    assert abs(_response(secs, np.array([50.0]))[0]) < 0.1  # noise rejection


def test_former_default_is_the_resonant_butterworth_to_the_bit():
    secs = observer_filter(10.0, DT, lead=1.0, prototype="butterworth")
    w = 2.0 * math.pi * 10.0
    c1, c2 = 2.0 * math.sin(math.pi / 8.0), 2.0 * math.sin(3.0 * math.pi / 8.0)
    tau_g = (c1 + c2) / w  # the code as it was
    assert secs == (_biquad(0.0, w * w, c1 * w, w * w, DT),
                    _biquad(w * w * tau_g, w * w, c2 * w, w * w, DT))
    h = _response(secs, np.linspace(0.01, 100.0, 20000))
    assert 2.1 < np.abs(h).max() < 2.2  # the resonance the default avoids


def test_bessel_pairs_are_scipys():
    _, poles, _ = bessel(4, 1.0, analog=True, output="zpk", norm="mag")
    up = sorted((p for p in poles if p.imag > 0), key=lambda p: -p.imag)
    want = [(-2.0 * p.real, abs(p) ** 2) for p in up]
    np.testing.assert_allclose(np.array(BESSEL4_PAIRS), np.array(want), rtol=1e-13)


def test_bessel_prototype_and_lead():
    # the all-pole part is scipy's 4th-order Bessel (-3 dB at the cutoff); the zero removes
    # the fraction ``lead`` of its DC group delay
    fc = 12.0
    w = 2.0 * math.pi * fc
    b, a = bessel(4, w, analog=True, norm="mag")
    f = np.array([0.5, 3.0, 12.0, 40.0])
    _, h_ref = freqs(b, a, worN=2 * math.pi * f)
    tg = a[3] / a[4]  # DC group delay of the all-pole part (coefficient ratio)
    for lead in (0.0, 0.25, 1.0):
        secs = observer_filter(fc, 1e-6, lead)  # tiny dt: the bilinear map ~ the analog
        want = h_ref * (1.0 + lead * tg * 2j * math.pi * f)
        np.testing.assert_allclose(_response(secs, f, 1e-6), want, rtol=1e-4, atol=1e-6)
    h_fc = _response(observer_filter(fc, 1e-6, 0.0), np.array([fc]), 1e-6)[0]
    assert abs(abs(h_fc) - 1.0 / math.sqrt(2.0)) < 1e-4


def test_shape_parameters_validated():
    with pytest.raises(ParameterError, match="prototype"):
        observer_filter(10.0, DT, prototype="chebyshev")
    with pytest.raises(ParameterError, match="lead"):
        observer_filter(10.0, DT, lead=-0.1)
    with pytest.raises(ParameterError, match="prototype"):
        InteractionObserver(None, None, prototype="elliptic")
    with pytest.raises(ParameterError, match="lead"):
        InteractionObserver(None, None, lead=math.nan)
    obs = InteractionObserver(None, None, [10.0, 12.0, 15.0], lead=0.5)
    assert obs.filter_sections(3, DT) == [observer_filter(c, DT, 0.5) for c in (10.0, 12.0,
                                                                                 15.0)]
