"""Patient profiles and the Patient wearer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.sim.patients import Patient, available_profiles, load_profile
from exocli.sim.wearers import HealthySubject, Wearer

SHIPPED = {"healthy", "damped-elbow", "weak-shoulder", "spastic-elbow", "spasm",
           "sensor-dropout"}


def test_shipped_profiles_load():
    assert SHIPPED <= set(available_profiles())
    for name in SHIPPED:
        p = load_profile(name)
        assert p.name == name and p.description
    assert load_profile("sensor-dropout").has_sensor_faults
    assert not load_profile("damped-elbow").has_sensor_faults


def _torques(w, q, qd, ts):
    w.attach(None)
    return np.array([w.torque_l(t, list(q), list(qd)) for t in ts])


def test_healthy_profile_is_the_healthy_subject():
    h = HealthySubject(1, "drink", seed=3, repetition=2)
    p = Patient(1, "drink", seed=3, repetition=2, profile=load_profile("healthy"))
    assert isinstance(p, Wearer)
    assert p.duration == h.duration
    ts = np.arange(0, 4, 0.001)[::97]
    np.testing.assert_allclose([p.intent(t)[0] for t in ts], [h.intent(t)[0] for t in ts])
    q, qd = [0.2, 0.3, 0.5], [0.1, -0.2, 0.4]
    np.testing.assert_allclose(_torques(p, q, qd, ts), _torques(h, q, qd, ts), atol=1e-12)


def test_damping_spasticity_and_spasm_add_the_documented_torques(tmp_path: Path):
    prof = tmp_path / "p.toml"
    prof.write_text("""
[joints.J4]
extra_damping = 5.0
spasticity = 8.0
spasticity_threshold = 0.4
[[events]]
kind = "spasm"
t = 1.0
duration = 0.2
joint = "J4"
torque = -7.0
""")
    p = Patient(0, "drink", seed=0, profile=load_profile(prof))
    h = HealthySubject(0, "drink", seed=0)
    q, qd = [0.2, 0.3, 0.5], [0.0, 0.0, 1.0]
    ts = [0.5, 1.1, 1.5]
    diff = _torques(p, q, qd, ts) - _torques(h, q, qd, ts)
    expected_j4 = -5.0 * 1.0 - 8.0 * (1.0 - 0.4)
    np.testing.assert_allclose(diff[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(diff[:, 2], [expected_j4, expected_j4 - 7.0, expected_j4],
                               atol=1e-9)


def test_intent_changes_range_offset_and_tempo():
    prof = load_profile("damped-elbow")
    h = HealthySubject(2, "drink", seed=1)
    p = Patient(2, "drink", seed=1, profile=prof)
    assert p.duration == pytest.approx(h.duration * prof.slowness)
    j4 = prof.joint("J4")
    rest = h.intent(0.0)[0][2]
    assert p.intent(0.0)[0][2] == pytest.approx(rest + j4.offset)
    ph = np.array([h.intent(t)[0][2] for t in np.linspace(0, h.duration, 200)])
    pp = np.array([p.intent(t)[0][2] for t in np.linspace(0, p.duration, 200)])
    np.testing.assert_allclose(pp - (rest + j4.offset), j4.range_scale * (ph - rest), atol=1e-9)


def test_sensor_faults_are_reported_in_their_window():
    p = Patient(0, "drink", seed=0, profile=load_profile("sensor-dropout"))
    assert p.sensor_faults(2.4) == []
    assert p.sensor_faults(2.6) == [(1, "nan")]
    assert p.sensor_faults(2.71) == []


@pytest.mark.parametrize("text,needle", [
    ("colour = 3\n", "unknown key 'colour'"),
    ("[joints.J3]\nstrength = 0.5\n", "not an active joint"),
    ("[joints.J4]\nstrength = 2.0\n", "outside"),
    ("[joints.J4]\nstiffness = 2.0\n", "unknown key 'stiffness'"),
    ("slowness = 'slow'\n", "must be a number"),
    ("[[events]]\nkind = 'faint'\nt = 1\nduration = 1\njoint = 'J4'\n", "kind"),
    ("[[events]]\nkind = 'spasm'\nt = 1\nduration = 1\njoint = 'J9'\n", "joint"),
    ("[[events]]\nkind = 'sensor_dropout'\nt = 1\nduration = 1\njoint = 'J4'\nmode = 'x'\n",
     "mode"),
    ("this is = = not toml", "TOML"),
])
def test_bad_profiles(tmp_path: Path, text: str, needle: str):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=needle) as info:
        load_profile(f)
    assert "bad.toml" in str(info.value)


def test_unknown_profile_name_lists_the_shipped_ones():
    with pytest.raises(ParameterError, match="damped-elbow"):
        load_profile("sleepy")
