"""The one second-order Butterworth design (exocli.filters): its two forms agree to the bit,
the plant and the velocity filter use it, and it imports neither scipy nor the simulator."""

import subprocess
import sys

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.filters import butter2_lowpass, butterworth2


@pytest.mark.parametrize("fc", [0.5, 10.0, 30.0, 45.0, 60.0, 80.0, 499.0])
def test_biquad_form_is_the_b_a_form_to_the_bit(fc):
    b, a = butter2_lowpass(fc, 1000.0)
    assert a[0] == 1.0
    assert butterworth2(fc, 1e-3) == (*b.tolist(), *a[1:].tolist())


def test_unit_dc_gain_and_half_power_at_the_cutoff():
    b, a = butter2_lowpass(30.0, 1000.0)
    assert b.sum() / a.sum() == pytest.approx(1.0, abs=1e-12)
    z = np.exp(1j * 2 * np.pi * 30.0 / 1000.0)
    h = np.polyval(b, z) / np.polyval(a, z)
    assert abs(h) == pytest.approx(2 ** -0.5, abs=1e-12)


@pytest.mark.parametrize("fc", [0.0, -1.0, 500.0, 700.0])
def test_cutoff_outside_0_nyquist_is_a_parameter_error(fc):
    with pytest.raises(ParameterError, match=r"^filter cutoff .* Hz must be in \(0, 500\) Hz"):
        butter2_lowpass(fc, 1000.0)


def test_plant_and_velocity_filter_share_the_design():
    import exocli.filters
    import exocli.observer
    import exocli.sim.plant

    assert exocli.sim.plant.butter2_lowpass is exocli.filters.butter2_lowpass
    assert exocli.observer.butterworth2 is exocli.filters.butterworth2


def test_importing_filters_imports_neither_scipy_nor_the_simulator():
    code = ("import sys, exocli.filters; "
            "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'exocli.sim'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
