"""`exo fit-promp` and `exo update-promp`: MCAP round trip, RMSE, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.errors import ModelError
from exocli.mcapio import McapWriter, read_mcap
from exocli.mcapio.models import write_model
from exocli.pipeline import load_promp
from exocli.promp import fit_promp
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

runner = CliRunner()


@pytest.fixture
def promp_file(tmp_path: Path, demo_file: Path) -> Path:
    out = tmp_path / "promp.mcap"
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(out), "--bases", "12",
                            "--band-k", "2.5", "--json", "--plot", str(tmp_path / "figs")])
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "figs" / "promp_fig6.png").stat().st_size > 10_000
    info = json.loads(r.stdout)
    assert info["demos"] == 3 and info["joints"] == ["J1", "J2", "J4"]
    return out


def test_fit_promp_round_trip_is_bit_exact(promp_file: Path):
    demos = synthetic_demos()
    direct = fit_promp([(d.t, d.q, d.qd) for d in demos], demos[0].joint_names, n_bases=12)
    loaded = load_promp(promp_file)
    assert loaded.band_k == 2.5 and loaded.updates == 0
    a, b = direct.to_arrays(), loaded.model.to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_band_channel_matches_the_model(promp_file: Path):
    f = read_mcap(promp_file)
    band = f.messages["/promp/band"]
    model = load_promp(promp_file).model
    assert band[0][1]["t"] == 0.0
    assert band[-1][1]["t"] == pytest.approx(model.duration_mean)
    t = np.array([m["t"] for _, m in band])
    mean, std = model.mean_and_std(t)
    lower = np.array([m["lower_position"] for _, m in band])
    np.testing.assert_allclose(lower, mean[:, 0::2] - 2.5 * std[:, 0::2], atol=1e-12)
    assert np.all(np.array([m["std_position"] for _, m in band]) > 0)


def test_update_promp_band_width(tmp_path: Path, promp_file: Path):
    """--band-width fitted (default): the band channel keeps the fitted model's width."""
    patient = synthetic_demos(1, seed=9)[0]
    session = write_demo_file(tmp_path / "session.mcap", [patient])
    fitted = load_promp(promp_file).model
    for width in ("fitted", "updated"):
        out = tmp_path / f"promp_{width}.mcap"
        args = ["update-promp", str(promp_file), str(session), "-o", str(out), "--weight", "4"]
        r = runner.invoke(app, args + ([] if width == "fitted" else ["--band-width", width]))
        assert r.exit_code == 0, r.stderr
        f = read_mcap(out)
        assert f.provenance["parameters"]["band_width"] == width
        model = load_promp(out).model
        band = f.messages["/promp/band"]
        t = np.array([m["t"] for _, m in band])
        lower = np.array([m["lower_position"] for _, m in band])
        upper = np.array([m["upper_position"] for _, m in band])
        mean, std = model.mean_and_std(t)
        # centred on the updated mean; std_position is the updated distribution's
        np.testing.assert_allclose(0.5 * (lower + upper), mean[:, 0::2], atol=1e-12)
        np.testing.assert_allclose([m["std_position"] for _, m in band], std[:, 0::2])
        ref = fitted if width == "fitted" else model
        z = np.minimum(t / model.duration_mean, 1.0)
        np.testing.assert_allclose(0.5 * (upper - lower),
                                   2.5 * ref.mean_and_std(z=z)[1][:, 0::2], rtol=1e-9)


def test_update_promp_rmse_falls_and_converges(tmp_path: Path, promp_file: Path):
    # the "patient" moves with a larger elbow amplitude than the healthy demos
    patient = synthetic_demos(1, seed=9)[0]
    q = patient.q.copy()
    q[:, 2] *= 1.15
    from exocli.demos import Demonstration
    moved = Demonstration(**{**patient.__dict__, "q": q, "qd": np.gradient(q, patient.t, axis=0)})
    session = write_demo_file(tmp_path / "session.mcap", [moved])
    prev = promp_file
    history = []
    for k in range(6):
        out = tmp_path / f"promp_{k + 1}.mcap"
        r = runner.invoke(app, ["update-promp", str(prev), str(session), "-o", str(out),
                                "--json", "--weight", "3"])
        assert r.exit_code == 0, r.stderr
        res = json.loads(r.stdout)
        assert set(res) == {"rmse_deg", "max_rmse_deg", "converged", "tolerance_deg",
                            "model_duration_s", "time_scale"}
        assert res["time_scale"] is None  # a plain recording: its own duration
        assert res["tolerance_deg"] == 2.0
        history.append(res["max_rmse_deg"])
        prev = out
    assert history[0] > 2.0
    assert all(b < a for a, b in zip(history, history[1:], strict=False)), history
    assert res["converged"] and history[-1] < 2.0
    loaded = load_promp(prev)
    assert loaded.updates == 6
    upd = read_mcap(prev).messages["/promp/update"]
    assert upd[0][1]["planned_from"] == "model_mean" and upd[0][1]["update"] == 6


def test_update_promp_bad_inputs(tmp_path: Path, promp_file: Path, demo_file: Path):
    out = tmp_path / "next.mcap"
    r = runner.invoke(app, ["update-promp", str(demo_file), str(demo_file), "-o", str(out)])
    _assert_clean_failure(r, out, "holds no promp model")
    r = runner.invoke(app, ["update-promp", str(promp_file), str(promp_file), "-o", str(out)])
    _assert_clean_failure(r, out, "/demos")
    two = write_demo_file(tmp_path / "two.mcap", synthetic_demos(2, joints=("J1", "J2")))
    r = runner.invoke(app, ["update-promp", str(promp_file), str(two), "-o", str(out)])
    _assert_clean_failure(r, out, "wrong joint count")
    for opt, val in (("--weight", "0"), ("--forgetting", "1.5"), ("--tolerance-deg", "-1"),
                     ("--timing", "wallclock"), ("--band-width", "wide")):
        r = runner.invoke(app, ["update-promp", str(promp_file), str(demo_file), "-o", str(out),
                                opt, val])
        _assert_clean_failure(r, out, opt)
    r = runner.invoke(app, ["update-promp", str(promp_file), str(demo_file), "-o",
                            str(promp_file)])
    _assert_clean_failure(r, None, "replace the input")


def test_fit_promp_bad_inputs(tmp_path: Path, demo_file: Path):
    out = tmp_path / "p.mcap"
    one = write_demo_file(tmp_path / "one.mcap", synthetic_demos(1))
    r = runner.invoke(app, ["fit-promp", str(one), "-o", str(out)])
    _assert_clean_failure(r, out, "one.mcap")
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(out), "--bases", "1"])
    _assert_clean_failure(r, out, "--bases")
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(out), "--band-k", "0"])
    _assert_clean_failure(r, out, "--band-k")
    r = runner.invoke(app, ["fit-promp", str(tmp_path / "none.mcap"), "-o", str(out)])
    _assert_clean_failure(r, out, "no such file")


def test_corrupt_or_foreign_models_are_refused(tmp_path: Path, promp_file: Path):
    model = load_promp(promp_file).model
    arrays = model.to_arrays()
    cases = {
        "version": dict(version=99, joint_names=model.joint_names, arrays=arrays),
        "joints": dict(version=1, joint_names=("J1", "J2"), arrays=arrays),
        "nan": dict(version=1, joint_names=model.joint_names,
                    arrays={**arrays, "mu_w": np.full_like(arrays["mu_w"], np.nan)}),
        "missing": dict(version=1, joint_names=model.joint_names,
                        arrays={k: v for k, v in arrays.items() if k != "Sigma_w"}),
    }
    for name, kw in cases.items():
        p = tmp_path / f"{name}.mcap"
        with McapWriter(p) as w:
            write_model(w, "promp", **kw)
        with pytest.raises(ModelError) as info:
            load_promp(p)
        assert str(p) in str(info.value), name
    # corrupt attachment bytes inside a valid MCAP
    p = tmp_path / "zip.mcap"
    with McapWriter(p) as w:
        w.add_attachment("promp.npz", "application/x-npz", b"PK\x03\x04garbage")
        w.add_metadata("exo.model.promp", {"kind": "promp", "version": "1",
                                           "joint_names": '["J1","J2","J4"]', "meta": "{}"})
    with pytest.raises(ModelError, match="corrupt"):
        load_promp(p)


SAMPLES = Path(__file__).resolve().parent.parent / "sample_sessions"


def test_update_promp_timing_of_a_session(tmp_path: Path):
    """--timing plan keeps the planned duration; average moves it towards the estimated one
    as one more trajectory's; patient (default) re-times the model to the estimate."""
    promp, session = SAMPLES / "promp.mcap", SAMPLES / "session_damped-elbow.mcap"
    before = load_promp(promp).model
    out = {}
    for timing in ("plan", "average", "patient"):
        out[timing] = tmp_path / f"promp_{timing}.mcap"
        r = runner.invoke(app, ["update-promp", str(promp), str(session), "-o",
                                str(out[timing]), "--timing", timing, "--forgetting", "0.85"])
        assert r.exit_code == 0, r.stderr
    upd = {t: read_mcap(p).messages["/promp/update"][0][1] for t, p in out.items()}
    plan, avg, pat = upd["plan"], upd["average"], upd["patient"]
    # the planned-vs-actual RMSE does not depend on how the update is timed
    assert plan["rmse_deg"] == pat["rmse_deg"] == avg["rmse_deg"]
    assert "time_scale" not in plan
    # the sample's patient (damped-elbow, 20 % slower) lags the plan: alpha > 1
    alpha = pat["time_scale"]
    assert 1.0 < alpha < 1.2 and pat["time_scale_used"] is True
    assert avg["time_scale"] == alpha and avg["duration_s"] == pat["duration_s"]
    assert pat["duration_s"] == pytest.approx(alpha * before.duration_mean, rel=1e-9)
    # plan, average: the duration statistics of one update of weight 1 after forgetting 0.85
    k_new = 0.85 * before.stat_count + 1.0
    for timing, dur in (("plan", plan["duration_s"]), ("average", avg["duration_s"])):
        after = load_promp(out[timing]).model
        assert after.duration_mean == pytest.approx(
            before.duration_mean + (dur - before.duration_mean) / k_new, rel=1e-12)
    assert plan["duration_s"] == pytest.approx(before.duration_mean, rel=1e-9)
    # patient: the averaged model re-timed to the estimate (ProMP.time_scaled): the same
    # shape in phase, the patient's duration, velocity noise scaled with it
    averaged, retimed = load_promp(out["average"]).model, load_promp(out["patient"]).model
    assert retimed.duration_mean == pytest.approx(pat["duration_s"], rel=1e-12)
    f = pat["duration_s"] / averaged.duration_mean
    assert f > 1.0
    np.testing.assert_array_equal(retimed.mu_w, averaged.mu_w)
    np.testing.assert_array_equal(retimed.Sigma_w, averaged.Sigma_w)
    np.testing.assert_allclose(retimed.noise_var, averaged.time_scaled(f).noise_var,
                               rtol=1e-12)
    assert retimed.noise_var[1] == pytest.approx(averaged.noise_var[1] / f**2, rel=1e-12)
    assert retimed.duration_std == pytest.approx(averaged.duration_std * f, rel=1e-12)


def _session_variant(tmp_path: Path, name: str, *, still: bool = False,
                     phase_digits: int | None = None) -> Path:
    """The sample session rewritten: a patient who never moves, or /plan/phase rounded."""
    src = read_mcap(SAMPLES / "session_damped-elbow.mcap")
    out = tmp_path / name
    with McapWriter(out) as w:
        for topic in ("/demos", "/robot/joint_state", "/plan/reference", "/plan/phase"):
            msgs = src.messages[topic]
            first = {} if topic != "/robot/joint_state" else None
            for ts, m in msgs:
                m = dict(m)
                if still and topic == "/robot/joint_state":
                    first = first or {"position": m["position"]}
                    m["position"] = first["position"]
                    m["velocity"] = [0.0] * len(m["velocity"])
                if phase_digits is not None and topic == "/plan/phase":
                    m["phase"] = round(m["phase"], phase_digits)
                w.write(topic, ts, m)
    return out


def test_update_promp_keeps_the_planned_duration_without_an_informative_time_scale(
        tmp_path: Path):
    promp = SAMPLES / "promp.mcap"
    before = load_promp(promp).model
    still = _session_variant(tmp_path, "still.mcap", still=True)
    out = tmp_path / "after_still.mcap"
    r = runner.invoke(app, ["update-promp", str(promp), str(still), "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    upd = read_mcap(out).messages["/promp/update"][0][1]
    assert upd["time_scale_used"] is False  # nothing to align: on a bound or flat
    assert upd["duration_s"] == pytest.approx(before.duration_mean, rel=1e-9)


def test_update_promp_retimes_to_the_informative_trials_of_a_session(tmp_path: Path):
    """Two trials, the sample's and one of a patient held still: --timing patient re-times
    the model to the first trial's estimate alone (the still one is not informative)."""
    src = read_mcap(SAMPLES / "session_damped-elbow.mcap")
    two = tmp_path / "two.mcap"
    with McapWriter(two) as w:
        for demo in (0, 1):
            for topic in ("/demos", "/robot/joint_state", "/plan/reference", "/plan/phase"):
                first = None
                for ts, m in src.messages[topic]:
                    m = {**m, "demo": demo}
                    if demo == 1 and topic == "/robot/joint_state":
                        first = first or m["position"]
                        m["position"], m["velocity"] = first, [0.0] * len(m["velocity"])
                    w.write(topic, ts + demo * 10**10, m)
    promp = SAMPLES / "promp.mcap"
    out = tmp_path / "after.mcap"
    r = runner.invoke(app, ["update-promp", str(promp), str(two), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.stderr
    upd = [m for _, m in read_mcap(out).messages["/promp/update"]]
    assert [u["time_scale_used"] for u in upd] == [True, False]
    assert json.loads(r.stdout)["time_scale"][0] == upd[0]["time_scale"] > 1.0
    after = load_promp(out).model
    assert after.duration_mean == pytest.approx(upd[0]["duration_s"], rel=1e-12)
    assert upd[1]["duration_s"] == pytest.approx(load_promp(promp).model.duration_mean,
                                                 rel=1e-9)


def test_update_promp_plan_timing_with_a_coarsely_logged_phase(tmp_path: Path):
    # phase rounded to 2 digits: samples up to 5.43 s read phase 1.00 while t_ref / phase
    # gives 5.4057 s (the former code refused this: duration shorter than the span)
    promp = SAMPLES / "promp.mcap"
    rounded = _session_variant(tmp_path, "rounded.mcap", phase_digits=2)
    for timing in ("plan", "average", "patient"):
        out = tmp_path / f"after_{timing}.mcap"
        r = runner.invoke(app, ["update-promp", str(promp), str(rounded), "-o", str(out),
                                "--timing", timing])
        assert r.exit_code == 0, r.stderr


def test_fit_promp_one_subject(tmp_path: Path, demo_file: Path):
    """--subject fits that person's demonstrations only (the same model as a direct fit)."""
    out = tmp_path / "s0.mcap"
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(out), "--bases", "12",
                            "--subject", "S0", "--json", "--plot", str(tmp_path / "figs")])
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["demos"] == 2
    assert (tmp_path / "figs" / "promp_fig6.png").stat().st_size > 10_000
    demos = [d for d in synthetic_demos() if d.subject == "S0"]
    direct = fit_promp([(d.t, d.q, d.qd) for d in demos], demos[0].joint_names, n_bases=12)
    np.testing.assert_array_equal(direct.to_arrays()["mu_w"],
                                  load_promp(out).model.to_arrays()["mu_w"])
    assert read_mcap(out).provenance["parameters"]["subject"] == "S0"
    bad = tmp_path / "s9.mcap"
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(bad), "--subject", "S9"])
    _assert_clean_failure(r, bad, "its subjects: S0, S1")
    r = runner.invoke(app, ["fit-promp", str(demo_file), "-o", str(bad), "--subject", "S1"])
    _assert_clean_failure(r, bad, "only one demonstration")
