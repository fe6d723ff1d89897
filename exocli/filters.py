"""Second-order Butterworth low-pass design: the one used by the plant's velocity sensor
(:mod:`exocli.sim.plant`) and by the impedance loop's velocity filter
(:class:`exocli.observer.VelocityFilter`).

numpy only, so that the runtime can use it without importing the simulator, and without
``scipy.signal`` (whose import takes seconds: docs/decisions.md, "Compiled hot paths"); the
coefficients are those of
``scipy.signal.butter(2, cutoff_hz, fs=fs_hz)`` to the last bit (``tests/test_sim_physics.py``
checks 400 cutoffs at three rates).
"""

from __future__ import annotations

import numpy as np

from exocli.errors import ParameterError


def butter2_lowpass(cutoff_hz: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Second-order digital Butterworth low-pass ``(b, a)``.

    The computation of ``scipy.signal.butter(2, cutoff_hz, fs=fs_hz)`` step by step (analog
    prototype poles, pre-warped cutoff, bilinear transform, polynomial expansion).

    Parameters
    ----------
    cutoff_hz : float
        Cutoff frequency, Hz, in ``(0, fs_hz / 2)``.
    fs_hz : float
        Sampling rate, Hz.

    Returns
    -------
    b, a : ndarray, shape (3,)
        Numerator and denominator (``a[0] = 1``).

    Raises
    ------
    ParameterError
        The cutoff is not between 0 and the Nyquist frequency.
    """
    if not 0.0 < cutoff_hz < fs_hz / 2:
        raise ParameterError(f"filter cutoff {cutoff_hz} Hz must be in (0, {fs_hz / 2:g}) Hz; "
                             "choose a cutoff below half the sampling rate")
    wn = np.float64(cutoff_hz) / (fs_hz / 2)
    p = -np.exp(1j * np.pi * np.arange(-1.0, 2.0, 2.0) / 4)  # analog prototype poles
    wo = float(4.0 * np.tan(np.pi * wn / 2.0))  # pre-warped cutoff (fs = 2 normalised)
    p = wo * p
    p_z = (4.0 + p) / (4.0 - p)  # bilinear transform; both zeros at z = -1
    k_z = wo**2 * np.real(1.0 / np.prod(4.0 - p))
    b = k_z * np.poly(-np.ones(2))
    a = np.poly(p_z)
    return b, np.real(a)


def butterworth2(cutoff_hz: float, dt: float) -> tuple[float, float, float, float, float]:
    """:func:`butter2_lowpass` at the sampling period ``dt`` as one biquad's coefficients.

    Returns ``(b0, b1, b2, a1, a2)`` of ``y = b0 x + b1 x_1 + b2 x_2 - a1 y_1 - a2 y_2``.

    Parameters
    ----------
    cutoff_hz : float, Hz, in ``(0, 1 / (2 dt))``
    dt : float, s
    """
    b, a = butter2_lowpass(cutoff_hz, 1.0 / dt)
    b0, b1, b2 = b.tolist()
    return (b0, b1, b2, float(a[1]), float(a[2]))
