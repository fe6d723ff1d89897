"""`exo identify-friction` from the command line: outputs, figures, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.mcapio import read_mcap
from exocli.pipeline import load_friction
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

runner = CliRunner()


@pytest.fixture(scope="module")
def promp_file(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fr")
    demos = write_demo_file(d / "demos.mcap", synthetic_demos(3))
    out = d / "promp.mcap"
    assert runner.invoke(app, ["fit-promp", str(demos), "-o", str(out)]).exit_code == 0
    return out


def test_identify_friction_short_run(tmp_path: Path, promp_file: Path):
    out = tmp_path / "friction.mcap"
    figs = tmp_path / "figs"
    r = runner.invoke(app, ["identify-friction", str(promp_file), "-o", str(out),
                            "--duration", "12", "--json", "--quiet", "--plot", str(figs)])
    assert r.exit_code == 0, r.stderr
    res = json.loads(r.stdout)
    assert set(res["params"]) == {"J1", "J2", "J4"}
    assert set(res["params"]["J1"]) == {"a", "b", "c"}
    assert isinstance(res["converged"], bool)
    te = res["tracking_error_rad"]
    assert te["with"] < te["without"]
    model = load_friction(out)
    assert model.params.shape == (3, 3)
    np.testing.assert_allclose(model.params[:, 0], [res["params"][j]["a"] for j in
                                                    ("J1", "J2", "J4")])
    f = read_mcap(out)
    runs = {m["run"] for _, m in f.messages["/friction/tracking"]}
    assert runs == {"with", "without"}
    assert len(f.messages["/friction/estimate"]) > 10
    for name in ("friction_convergence", "friction_curves", "friction_tracking"):
        assert (figs / f"{name}.png").stat().st_size > 10_000
        assert (figs / f"{name}.pdf").exists()


def test_identify_friction_bad_inputs(tmp_path: Path, promp_file: Path):
    out = tmp_path / "f.mcap"
    cases = [
        ([str(tmp_path / "none.mcap")], "no such file"),
        ([str(promp_file), "--law", "magic"], "--law"),
        ([str(promp_file), "--duration", "0"], "--duration"),
        ([str(promp_file), "--gain-scale", "3"], "--gain-scale"),
        ([str(promp_file), "--law", "gradient", "--gain-scale", "-1"], "--gain-scale"),
    ]
    for args, needle in cases:
        r = runner.invoke(app, ["identify-friction", *args, "-o", str(out), "-q"])
        _assert_clean_failure(r, out, needle)
    two = write_demo_file(tmp_path / "two.mcap", synthetic_demos(3, joints=("J1", "J2")))
    p2 = tmp_path / "p2.mcap"
    assert runner.invoke(app, ["fit-promp", str(two), "-o", str(p2)]).exit_code == 0
    r = runner.invoke(app, ["identify-friction", str(p2), "-o", str(out), "-q"])
    _assert_clean_failure(r, out, "joints")
