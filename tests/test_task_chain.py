"""Your own task and your own logs, end to end (docs/your-data.md).

The runnable blocks of docs/your-data.md run as printed (``sh runnable`` blocks, one
``bash -e`` script per section, in a temporary directory). On the put-on-a-shelf
demonstrations the "Your own task" walk-through draws from its keyframes and imports:

* the plan at the demonstrations' speed is refused with the one-line error the page
  prints (joint, time, value, limit, fix; exit code 2, no output);
* slowed with ``fit-promp --time-scale 3``, the whole chain runs on small settings
  (record the task -> identify-friction -> healthy sessions on the plan and on each
  subject's own plan -> train-grader -> iterate on damped-elbow): healthy sessions within
  2x the RMSE of ``drink``'s under the same settings (the committed sample's models),
  no saturation or safety event, and ``iterate`` converges within ``make reproduce``'s
  budget (43 sessions) with its learning settings.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exocli.cli import app
from exocli.mcapio import read_mcap
from exocli.pipeline import load_promp

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "your-data.md"
SAMPLE = ROOT / "sample_sessions"
#: make reproduce's iterate budget and learning settings (Makefile MAX_IT, LEARN)
MAX_IT = 43
LEARN = ["--forgetting", "0.8", "--timing", "patient", "--stop-window", "3",
         "--band-width", "fitted"]


def section(title: str) -> str:
    """The text of the ``## title`` section of docs/your-data.md."""
    text = DOC.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else None]


def runnable(title: str) -> str:
    """The section's ``sh runnable`` blocks, in order, as one script."""
    return "\n".join(re.findall(r"^```sh runnable\n(.*?)^```", section(title),
                                flags=re.M | re.S))


def run_blocks(title: str, cwd: Path) -> None:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    script = runnable(title)
    assert script.strip(), f"no runnable block in '{title}'"
    r = subprocess.run(["bash", "-e", "-c", script], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, f"{title}: a block failed:\n{r.stderr[-3000:]}"


@pytest.fixture(scope="module")
def shelf(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("shelf")
    run_blocks("Your own task", d)
    return d


def _ok(args: list[str]) -> str:
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.stderr
    return r.stdout


def test_own_logs_blocks_run(tmp_path: Path):
    run_blocks("Your own logs", tmp_path)
    demos = tmp_path / "logs.mcap"
    assert demos.is_file()
    f = read_mcap(demos)
    assert f.channels["/demos"].count == 6 and "/robot/interaction_torque" in f.channels


def test_too_fast_plan_refused_as_the_page_prints(shelf: Path):
    out = shelf / "friction_fast.mcap"
    r = subprocess.run([str(Path(sys.executable).parent / "exo"), "identify-friction",
                        "shelf_fast.mcap", "-o", out.name], cwd=shelf, capture_output=True,
                       text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    m = re.search(r"joint (J\d) at t = ([\d.]+) s needs speed ([\d.]+) rad/s, above the "
                  r"limit ([\d.]+) rad/s .*--time-scale ([\d.]+)$", lines[0])
    assert m, lines[0]
    assert float(m.group(3)) > float(m.group(4)) == pytest.approx(2.7)
    assert 1.0 < float(m.group(5)) <= 3.0
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()
    # the page prints that very line
    assert lines[0] in section("Your own task")
    fast, slow = load_promp(shelf / "shelf_fast.mcap"), load_promp(shelf / "shelf_promp.mcap")
    assert slow.model.duration_mean == pytest.approx(3 * fast.model.duration_mean)
    assert slow.movement.duration == pytest.approx(slow.model.duration_mean)


def _session(promp: Path, friction: Path, subject: int, out: Path) -> dict:
    res = json.loads(_ok(["run-session", "--promp", str(promp), "--friction", str(friction),
                          "--patient", "healthy", "--subject", str(subject), "--repetitions",
                          "2", "--seed", "0", "--no-mpc", "-o", str(out), "--quiet",
                          "--json"]))
    sat = [m["saturated"] for _, m in read_mcap(out, topics=("/robot/motor_command",))
           .messages["/robot/motor_command"]]
    res["saturated_samples"] = int(np.sum(sat))
    return res


def _healthy(demos: Path, promp: Path, friction: Path, d: Path, tag: str) -> list[Path]:
    """make reproduce's healthy sessions on small settings: subjects 0, 1, 2 repetitions
    each, along the plan and along their own plans; checks each session."""
    files, rmse = [], []
    for s in (0, 1):
        own = d / f"{tag}_promp_own_{s}.mcap"
        _ok(["fit-promp", str(demos), "--subject", f"S{s + 1}", "-o", str(own)])
        for kind, p in (("plan", promp), ("own", own)):
            out = d / f"{tag}_healthy_{kind}_{s}.mcap"
            res = _session(p, friction, s, out)
            assert res["safety_events"] == [] and not res["limits_violated"], (tag, res)
            assert res["saturated_samples"] == 0, (tag, kind, s)
            rmse.append(list(res["rmse_deg"].values()))
            files.append(out)
    pooled = np.sqrt(np.mean(np.square(rmse), axis=0))
    (d / f"{tag}_rmse.json").write_text(json.dumps(pooled.tolist()))
    return files


def test_own_task_chain_converges(shelf: Path, tmp_path: Path):
    d = tmp_path
    promp = shelf / "shelf_promp.mcap"
    assert load_promp(promp).movement.name == "shelf"
    # the simulated subjects' own demonstrations of the plan's task
    own = d / "own.mcap"
    _ok(["record", "--task", str(promp), "-o", str(own), "--subjects", "2", "--repetitions",
         "2", "--seed", "0", "--quiet"])
    friction = d / "friction.mcap"
    fr = json.loads(_ok(["identify-friction", str(promp), "-o", str(friction), "--seed", "0",
                         "--quiet", "--json"]))
    assert fr["converged"], fr
    shelf_files = _healthy(own, promp, friction, d, "shelf")
    _healthy(SAMPLE / "demos.mcap", SAMPLE / "promp.mcap", SAMPLE / "friction.mcap", d,
             "drink")
    shelf_rmse = np.array(json.loads((d / "shelf_rmse.json").read_text()))
    drink_rmse = np.array(json.loads((d / "drink_rmse.json").read_text()))
    assert shelf_rmse.max() <= 2.0 * drink_rmse.max(), (shelf_rmse, drink_rmse)

    grader = d / "grader.mcap"
    _ok(["train-grader", *map(str, shelf_files), "-o", str(grader), "--seed", "0",
         "--epochs", "60", "--quiet"])
    res = json.loads(_ok(["iterate", "--promp", str(promp), "--grader", str(grader),
                          "--friction", str(friction), "--patient", "damped-elbow", "-d",
                          str(d / "run"), "--max-iterations", str(MAX_IT), *LEARN,
                          "--seed", "0", "--quiet", "--json"]))
    assert res["converged"] and res["iterations"] <= MAX_IT, res["rmse_deg_history"][-3:]
    # every session's patient performed the task of the plan's demonstrations
    run = json.loads((d / "run" / "run.json").read_text())
    assert run["parameters"]["task"] == "plan"
    last = read_mcap(d / "run" / f"session_{res['iterations']}.mcap", topics=("/demos",))
    assert {m["task"] for _, m in last.messages["/demos"]} == {"shelf"}
