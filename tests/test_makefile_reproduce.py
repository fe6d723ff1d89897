"""make reproduce's step graph (Makefile): every step once, each waits for what it reads,
and a failing step fails make reproduce.

The steps run in parallel (make -j), so a prerequisite missing from the Makefile would
let a step start before the file it reads exists. Every step target, made alone from
nothing (``make -n``), must therefore run the step writing each of its inputs first.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUT = "/tmp/exo_make_graph_out"  # never written: make -n only prints

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def _dry(target: str, *variables: str) -> list[list[str]]:
    """The exo commands ``make -n TARGET`` would run, in order, as word lists."""
    res = subprocess.run(["make", "-n", "--no-print-directory", "-C", str(ROOT), target,
                          f"OUT={OUT}", *variables], capture_output=True, text=True,
                         check=True)
    return [shlex.split(line) for line in res.stdout.splitlines() if "/exo " in line]


def _outputs(cmd: list[str]) -> set[str]:
    return {cmd[i + 1] for i, w in enumerate(cmd[:-1]) if w in ("-o", "-d")}


def _inputs(cmd: list[str]) -> set[str]:
    outs = _outputs(cmd)
    return {w for i, w in enumerate(cmd) if w.startswith(OUT + "/") and w not in outs
            and cmd[i - 1] != "--plot"}


def _step_targets() -> list[str]:
    text = (ROOT / "Makefile").read_text()
    res = subprocess.run(["make", "-pn", "--no-print-directory", "-C", str(ROOT),
                          "_reproduce-dir", f"OUT={OUT}"], capture_output=True, text=True,
                         check=True)
    names = {line.split(":")[0] for line in res.stdout.splitlines()
             if line.startswith("_reproduce-") and ":" in line}
    assert "_reproduce-iterate" in names and "_reproduce-report" in text
    return sorted(names)


def _producer_of(path: str, cmds: list[list[str]]) -> int | None:
    for i, c in enumerate(cmds):
        if any(path == o or path.startswith(o + "/") for o in _outputs(c)):
            return i
    return None


def test_reproduce_runs_every_step_once():
    cmds = _dry("_reproduce-report")
    outs = [o for c in cmds for o in _outputs(c)]
    assert len(outs) == len(set(outs)), "a step runs twice"
    names = {Path(o).name for o in outs}
    subjects = ("0", "1", "2")
    assert names == {"demos.mcap", "promp.mcap", "friction.mcap", "grader_demos.mcap",
                     "grader.mcap", "run", "promp_paper.mcap", "grader_paper.mcap",
                     "run_paper", "report_paper", "report",
                     *(f"promp_own_{s}.mcap" for s in subjects),
                     *(f"healthy_session_{s}.mcap" for s in subjects),
                     *(f"healthy_own_{s}.mcap" for s in subjects)}


@pytest.mark.parametrize("demos", ["", "DEMOS=/tmp/exo_make_graph_demos.mcap"])
def test_every_step_made_alone_makes_its_inputs_first(demos):
    """Each step target from nothing: every file under OUT it reads is written before."""
    variables = (demos,) if demos else ()
    for target in _step_targets():
        cmds = _dry(target, *variables)
        for i, c in enumerate(cmds):
            for p in _inputs(c):
                j = _producer_of(p, cmds)
                assert j is not None and j < i, f"{target}: {c[1]} reads {p} before it is made"


def test_paper_only_runs_only_the_paper_steps():
    cmds = _dry("_reproduce-report-paper", "PAPER_ONLY=1")
    assert sorted(Path(o).name for c in cmds for o in _outputs(c)) == [
        "grader_paper.mcap", "promp_paper.mcap", "report_paper", "run_paper"]


@pytest.mark.skipif(not (ROOT / ".venv" / ".installed").exists(), reason="needs make setup")
def test_a_failing_step_fails_make_reproduce(tmp_path: Path):
    res = subprocess.run(["make", "--no-print-directory", "-C", str(ROOT), "reproduce",
                          f"OUT={tmp_path / 'out'}", f"DEMOS={tmp_path / 'missing.mcap'}"],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert "missing.mcap: no such file" in res.stderr
    assert "_reproduce-promp] Error 2" in res.stderr
    assert not (tmp_path / "out" / "promp.mcap").exists()


def test_paper_setting_takes_paper_demos_demonstrations():
    def paper_fit(*variables: str) -> list[str]:
        (cmd,) = [c for c in _dry("_reproduce-report", *variables)
                  if "fit-promp" in c and f"{OUT}/promp_paper.mcap" in c]
        return cmd

    default = paper_fit()
    assert default[default.index("--demos") + 1] == "7"  # the paper's seven
    own = paper_fit("DEMOS=mine.mcap", "PAPER_DEMOS=6")
    assert own[own.index("--demos") + 1] == "6" and own[own.index("fit-promp") + 1] == "mine.mcap"
