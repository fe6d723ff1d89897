"""Usage errors of the console script: one line on stderr, exit code 2, no traceback."""

from __future__ import annotations

import sys

import pytest

from exocli import cli


def _main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
          *argv: str) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["exo", *argv])
    with pytest.raises(SystemExit) as ex:
        cli.main()
    out, err = capsys.readouterr()
    return int(ex.value.code or 0), out, err


@pytest.mark.parametrize(("argv", "needle"), [
    (("run-session",), "Missing option '--promp'"),
    (("iterate", "--promp", "p.mcap"), "Missing option"),
    (("record", "--subjects", "abc", "-o", "x.mcap"), "'--subjects'"),
    (("record", "--bogus"), "No such option: --bogus"),
    (("nosuch",), "No such command 'nosuch'"),
])
def test_usage_errors_are_one_line(monkeypatch, capsys, tmp_path, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, out, err = _main(monkeypatch, capsys, *argv)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("exo: error: ") and needle in lines[0]
    assert "Traceback" not in err and "--help" in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_bad_file_is_one_line_through_main(monkeypatch, capsys, tmp_path):
    code, out, err = _main(monkeypatch, capsys, "inspect", str(tmp_path / "none.mcap"))
    assert code == 2 and out == "" and err.count("\n") == 1 and "none.mcap" in err


def test_help_and_version_exit_zero(monkeypatch, capsys):
    code, out, err = _main(monkeypatch, capsys, "--version")
    assert code == 0 and out.startswith("exo ") and err == ""
    code, out, _ = _main(monkeypatch, capsys, "record", "--help")
    assert code == 0 and "record [OPTIONS]" in out
