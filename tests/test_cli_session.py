"""`exo run-session` input checking (the closed loop itself: tests/test_session.py)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from exocli.cli import app
from tests.conftest import synthetic_demos, write_demo_file
from tests.test_cli_files import _assert_clean_failure

runner = CliRunner()


def test_run_session_bad_inputs(tmp_path: Path):
    demos = write_demo_file(tmp_path / "demos.mcap", synthetic_demos(3))
    promp = tmp_path / "promp.mcap"
    assert runner.invoke(app, ["fit-promp", str(demos), "-o", str(promp)]).exit_code == 0
    out = tmp_path / "session.mcap"

    def run(*extra: str, promp_=promp, grader=demos, friction=demos, patient="healthy"):
        return runner.invoke(app, ["run-session", "--promp", str(promp_), "--grader",
                                   str(grader), "--friction", str(friction), "--patient",
                                   patient, "-o", str(out), "-q", *extra])

    _assert_clean_failure(run(promp_=tmp_path / "none.mcap"), out, "no such file")
    _assert_clean_failure(run(), out, "holds no grader model")
    _assert_clean_failure(run(patient="sleepy"), out, "sleepy")
    _assert_clean_failure(run("--repetitions", "0"), out, "--repetitions")
    r = runner.invoke(app, ["run-session", "--promp", str(promp), "--grader", str(demos),
                            "--friction", str(demos), "--patient", "healthy", "-o",
                            str(promp)])
    _assert_clean_failure(r, None, "replace the input")
