"""The impedance loop's own link-velocity estimate (exocli.observer.VelocityFilter)."""

from __future__ import annotations

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.observer import VelocityFilter, butterworth2
from exocli.sim.plant import butter2_lowpass


def test_velocity_filter_is_the_butterworth_of_the_encoder_difference():
    for fc in (30.0, 60.0, 100.0):
        b, a = butter2_lowpass(fc, 1000.0)
        np.testing.assert_allclose(butterworth2(fc, 1e-3), [*b, *a[1:]], atol=1e-15)
    vf = VelocityFilter((30.0, 60.0, 100.0))
    dt, v = 1e-3, np.array([0.5, -1.0, 2.0])
    out = [vf.update_l((v * k * dt).tolist(), dt) for k in range(400)]
    assert out[0] == [0.0, 0.0, 0.0]  # starts at rest
    np.testing.assert_allclose(out[-1], v, atol=1e-9)  # unit DC gain on a ramp
    # the faster cutoff is closer after 10 ms
    assert abs(out[10][2] - v[2]) / abs(v[2]) < abs(out[10][0] - v[0]) / abs(v[0])
    vf.reset()
    assert vf.update_l([1.0, 2.0, 3.0], dt) == [0.0, 0.0, 0.0]
    with pytest.raises(ParameterError):
        VelocityFilter((30.0, 60.0)).update_l([0.0, 0.0, 0.0], dt)
