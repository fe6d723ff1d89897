"""The observer's state across ticks: the mass matrix it takes from the model after the
first update, and a change of the sample period on a running observer (the filter state
is kept). Closes the mutation gaps docs/testing.md names for ``InteractionObserver``
(``__init__`` 55, 56, 61, 62; ``_coefficients`` 7)."""

from __future__ import annotations

import numpy as np

from exocli.observer import InteractionObserver
from tests.test_observer_core import _ReferenceObserver

DT = 0.001
BIAS = np.array([1.0, -2.0, 0.5])
Q0 = [0.2, 0.5, 1.0]
TAU_O = [0.7, 1.5, -0.2]


class _NumpyOnly:
    """Bias ``BIAS + 1`` and an identity mass matrix, numpy API only."""

    def bias(self, q, qd):
        return BIAS + 1.0

    def mass_matrix(self, q):
        return np.eye(3)


class _ListsPreferred(_NumpyOnly):
    """The same numbers through the list API; the numpy mass matrix differs (it must not
    be used when ``mass_matrix_l`` exists)."""

    def bias_l(self, q, qd):
        return (BIAS + 1.0).tolist()

    def mass_matrix_l(self, q):
        return np.eye(3).tolist()

    def mass_matrix(self, q):
        return np.diag([0.5, 0.4, 0.1])


def _moving(obs, ticks=6):
    """The estimates of ``ticks`` updates along an accelerating motion (M (v_k - v_{k-1})
    / dt enters from the second update on)."""
    out = []
    for k in range(ticks):
        q = [x + 1e-4 * k * k * (i + 1) for i, x in enumerate(Q0)]
        out.append(obs.update_l(q, [0.0] * 3, TAU_O, DT))
    return out


def test_the_mass_matrix_comes_from_the_models_list_api():
    lists = _moving(InteractionObserver(_ListsPreferred(), None, mass_matrix_every=1))
    eye = _moving(InteractionObserver(_NumpyOnly(), None, mass_matrix_every=1))
    np.testing.assert_array_equal(lists, eye)
    # the motion is seen: a non-identity M would give other numbers from the second tick
    other = _ListsPreferred()
    other.mass_matrix_l = lambda q: np.diag([0.5, 0.4, 0.1]).tolist()  # type: ignore
    moved = _moving(InteractionObserver(other, None, mass_matrix_every=1))
    assert moved[0] == lists[0]
    assert all(np.max(np.abs(np.subtract(a, b))) > 1e-3 for a, b in zip(moved[2:], lists[2:],
                                                                         strict=True))


def test_a_new_sample_period_on_a_running_observer_keeps_the_filter_state():
    obs = InteractionObserver(_NumpyOnly(), None)
    ref = _ReferenceObserver(_NumpyOnly(), None)
    step = [x + 2.0 for x in TAU_O]  # a step of the SEA torque: a transient of the filter
    seq = [(TAU_O, DT)] + [(step, DT)] * 5 + [(step, 0.0011)] * 3 + [(step, DT)] * 2
    for k, (tau, dt) in enumerate(seq):
        a = obs.update_l(Q0, [0.0] * 3, tau, dt)
        b = ref.update_l(Q0, [0.0] * 3, tau, dt)
        assert a == b, k
    # the transient goes on through the change of dt: no restart at the new statics
    static = (BIAS + 1.0 - np.asarray(step)).tolist()
    first_new = InteractionObserver(_NumpyOnly(), None)
    for tau, dt in seq[:7]:
        got = first_new.update_l(Q0, [0.0] * 3, tau, dt)
    assert abs(got[0] - static[0]) > 0.1
