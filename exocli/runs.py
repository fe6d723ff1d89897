"""``exo iterate``: repeated sessions and ProMP updates until the plan fits the patient.

The paper individualizes the planned trajectory by alternating closed-loop sessions with
the patient and ProMP updates with the patient's actual motion, until the RMSE of every
joint between plan and actual motion is below two degrees (Sec. V-C, 43 demonstrations in
the paper's experiment). :func:`iterate` runs that loop in a *run directory*::

    RUN_DIR/
        promp_0.mcap      byte-identical copy of the input ProMP
        session_1.mcap    run-session with promp_0.mcap
        promp_1.mcap      update-promp(promp_0.mcap, session_1.mcap)
        session_2.mcap    run-session with promp_1.mcap
        promp_2.mcap      update-promp(promp_1.mcap, session_2.mcap)
        ...
        run.json          parameters, inputs (path + SHA-256), per-iteration history

Iteration ``k`` (1-based) runs ``session_k.mcap`` with ``promp_{k-1}.mcap`` and writes
``promp_k.mcap``; the RMSE recorded for iteration ``k`` is the one ``update-promp``
measures on ``session_k`` (the plan of ``promp_{k-1}`` against the actual motion), so
iteration ``k`` is "converged" when ``promp_{k-1}`` already fitted the patient. The
run stops when the last ``stop_window`` iterations (default 3) are all converged
(:func:`run_converged`): a single trial's RMSE varies by several degrees from trial to
trial, so one session below the tolerance is often a lucky trial of a model that has
not yet individualized (``stop_window=1`` is the paper's literal rule). ``promp_k`` of
the last iteration then holds that session too and is the final, individualized model.

``run.json`` is rewritten atomically (temporary file, :func:`os.replace`) after every
complete iteration. A second call with the same directory resumes after the last
iteration that ``run.json`` records and whose two files exist; anything newer
(``*.partial`` files of a killed stage, a session without its ProMP, files that
``run.json`` does not record) is deleted and redone. Because every stage is
deterministic given its inputs and seed (:func:`session_seed`), an interrupted and
resumed run produces the same models as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from exocli import __version__, pipeline
from exocli._progress import bar_disable
from exocli.errors import DataError, InputFileError, OutputFileError, ParameterError
from exocli.mcapio import sha256_file
from exocli.promp import check_band_width

#: Format tag of ``run.json``.
RUN_FORMAT = "exo.iterate/1"
#: Name of the run record in a run directory.
RUN_JSON = "run.json"
#: How the session seed follows from the run's seed (written into run.json).
SEED_RULE = ("every session uses the run's seed unchanged: run-session seeds the patient's "
             "traits from (seed, subject), so another seed would be another person")



@dataclass(frozen=True)
class LearningSettings:
    """How :func:`iterate` learns: the update and the stop rule (one preset).

    Attributes
    ----------
    weight : float
        Each session counts as this many demonstrations (``update-promp --weight``).
    forgetting : float
        lambda in (0, 1] on everything seen before each update (1: the paper's refit on
        all k + 1 trajectories).
    stop_window : int
        Consecutive sessions below the tolerance that end the run (1: the paper's rule).
    timing : str
        ``update-promp --timing``.
    band_width : str
        ``update-promp --band-width`` (``updated``: the band of the updated model, the
        paper's).
    """

    weight: float
    forgetting: float
    stop_window: int
    timing: str
    band_width: str


#: ``exo iterate --preset``: ``default`` is what ``make reproduce`` runs (each value's
#: deciding measurement: README "Departures from the paper"); ``paper`` is Sec. V-C read
#: literally: every session one more demonstration with nothing forgotten (its duration
#: too: ``timing="average"``), the band of the updated model, stop at the first session
#: below the tolerance.
PRESETS: dict[str, LearningSettings] = {
    "default": LearningSettings(weight=1.0, forgetting=0.8, stop_window=3, timing="patient",
                                band_width="fitted"),
    "paper": LearningSettings(weight=1.0, forgetting=1.0, stop_window=1, timing="average",
                              band_width="updated"),
}


def preset_settings(preset: str, **overrides: Any) -> LearningSettings:
    """The settings of ``preset`` with every non-None override in place.

    Raises
    ------
    ParameterError
        ``preset`` is not a name of :data:`PRESETS`.
    """
    if preset not in PRESETS:
        raise ParameterError(f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    return replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})


_LAYOUT = re.compile(r"^(promp|session)_(\d+)\.mcap(\.partial)?$|^run\.json(\.partial)?$")


def first_trial(iteration: int, repetitions: int) -> int:
    """The patient's trial index of the first repetition of iteration ``iteration`` (from 1).

    Sessions go on through the patient's trials: iteration ``k`` performs trials
    ``(k - 1) * repetitions`` ... ``k * repetitions - 1`` (the same person, new
    trial-to-trial variation and sensor noise each session;
    :func:`exocli.pipeline.run_session_stage`'s ``first_repetition``).
    """
    return (int(iteration) - 1) * int(repetitions)


def session_seed(seed: int, iteration: int) -> int:
    """Seed of the session of iteration ``iteration`` (1-based) of a run seeded ``seed``.

    It is ``seed`` for every iteration. :func:`exocli.pipeline.run_session_stage` draws
    the simulated patient's traits (body, habits, impairment variation) from
    ``(seed, subject)`` as well as the sensor noise, so a seed that changed with the
    iteration would make every session meet a different person and the ProMP could not
    converge to one patient. The comparison of the original and the individualized
    model (``exo report``) uses the same seed, hence the same patient.

    Parameters
    ----------
    seed : int
        The run's seed.
    iteration : int
        Iteration number, from 1.

    Returns
    -------
    int
    """
    del iteration  # documented: the same patient and noise in every session
    return int(seed)


def run_paths(run_dir: str | Path, iteration: int) -> tuple[Path, Path, Path]:
    """(ProMP planned with, session, updated ProMP) of iteration ``iteration`` (from 1)."""
    d = Path(run_dir)
    return (d / f"promp_{iteration - 1}.mcap", d / f"session_{iteration}.mcap",
            d / f"promp_{iteration}.mcap")


def read_run(run_dir: str | Path) -> dict[str, Any]:
    """Read and check ``run.json`` of a run directory.

    Parameters
    ----------
    run_dir : path

    Returns
    -------
    dict
        The decoded record (see :func:`iterate`).

    Raises
    ------
    InputFileError
        The directory or its ``run.json`` is missing or is not an ``exo iterate`` record.
    """
    d = Path(run_dir)
    hint = "run 'exo iterate' with this directory first"
    if not d.is_dir():
        raise InputFileError(f"no such run directory; {hint}", d)
    path = d / RUN_JSON
    if not path.is_file():
        raise InputFileError(f"no {RUN_JSON} in the run directory; {hint}", path)
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputFileError(f"cannot be read as JSON ({e}); {hint}", path) from None
    if not isinstance(rec, dict) or rec.get("format") != RUN_FORMAT \
            or not isinstance(rec.get("history"), list) \
            or not isinstance(rec.get("parameters"), dict) \
            or not isinstance(rec.get("inputs"), dict):
        raise InputFileError(f"is not an exo iterate record (format {RUN_FORMAT}); {hint}",
                             path)
    return rec


def _write_json_atomic(path: Path, obj: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _copy_atomic(src: Path, dst: Path) -> None:
    tmp = dst.with_name(dst.name + ".partial")
    data = src.read_bytes()
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, dst)


def _input(role: str, path: str | Path, hint: str) -> dict[str, str]:
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"no such {role} file; {hint}", p)
    return {"path": str(p.resolve()), "sha256": sha256_file(p)}


def _check_stop_window(stop_window: int) -> None:
    if isinstance(stop_window, bool) or not isinstance(stop_window, int) or stop_window < 1:
        raise ParameterError(f"--stop-window must be an integer of at least 1, "
                             f"not {stop_window!r}")


def run_converged(history: Sequence[Mapping[str, Any]], stop_window: int) -> bool:
    """Whether a run's stop rule holds: its last ``stop_window`` iterations all converged.

    Parameters
    ----------
    history : sequence of dict
        ``run.json``'s per-iteration entries; each has ``"converged"`` (that session's
        RMSE below the tolerance on every joint).
    stop_window : int
        Consecutive converged iterations needed (>= 1; 1 = the paper's rule).

    Returns
    -------
    bool
        False while fewer than ``stop_window`` iterations exist.

    Raises
    ------
    ParameterError
        ``stop_window`` is not an integer of at least 1.
    """
    _check_stop_window(stop_window)
    return len(history) >= stop_window and all(
        bool(h["converged"]) for h in history[len(history) - stop_window:])


def _check_parameters(max_iterations: int, tolerance_deg: float, repetitions: int,
                      weight: float, forgetting: float, subject: int,
                      stop_window: int = 1) -> None:
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) \
            or max_iterations < 1:
        raise ParameterError(f"--max-iterations must be an integer of at least 1, "
                             f"not {max_iterations!r}")
    if not (isinstance(tolerance_deg, (int, float)) and math.isfinite(tolerance_deg)
            and tolerance_deg > 0):
        raise ParameterError(f"--tolerance-deg must be a positive number, not {tolerance_deg!r}")
    if repetitions < 1:
        raise ParameterError(f"--repetitions must be at least 1, not {repetitions}")
    if not (math.isfinite(weight) and weight > 0):
        raise ParameterError(f"--weight must be positive, not {weight}")
    if not (math.isfinite(forgetting) and 0 < forgetting <= 1):
        raise ParameterError(f"--forgetting must be in (0, 1], not {forgetting}")
    if subject < 0:
        raise ParameterError(f"--subject must be at least 0, not {subject}")
    _check_stop_window(stop_window)


def _complete_iterations(run_dir: Path, history: list[dict[str, Any]]) -> int:
    """Number of leading history entries whose session and ProMP exist with their hashes."""
    done = 0
    for k, entry in enumerate(history, start=1):
        _, session, promp = run_paths(run_dir, k)
        if entry.get("iteration") != k or not session.is_file() or not promp.is_file():
            break
        if entry.get("session_sha256") != sha256_file(session) \
                or entry.get("promp_sha256") != sha256_file(promp):
            break
        done = k
    return done


def _clean_run_dir(run_dir: Path, keep_iterations: int) -> None:
    """Delete partial files and every session/ProMP newer than ``keep_iterations``."""
    for p in run_dir.iterdir():
        m = _LAYOUT.match(p.name)
        if m is None or not p.is_file():
            continue
        if p.name.endswith(".partial"):
            p.unlink()
        elif m.group(1) is not None:
            index = int(m.group(2))
            if index > keep_iterations or (m.group(1) == "session" and index == 0):
                p.unlink()


def tau_summary(summary: Mapping[str, Any]) -> tuple[float, dict[str, float]]:
    """Mean |interaction torque| of a session summary: over joints and time, and per joint.

    Reads ``mean_abs_tau_e_nm`` (a number, or per joint in older summaries) and
    ``mean_abs_tau_e_per_joint_nm``.

    Parameters
    ----------
    summary : mapping
        What :func:`exocli.pipeline.run_session_stage` returns (or stores).

    Returns
    -------
    (float, dict of str to float)
        Nm; NaN and an empty dict when the summary has neither.
    """
    value = summary.get("mean_abs_tau_e_nm")
    per = summary.get("mean_abs_tau_e_per_joint_nm")
    if isinstance(value, Mapping):
        per = per if isinstance(per, Mapping) else value
        overall = float(np.mean([float(v) for v in value.values()])) if value else math.nan
    else:
        overall = math.nan if value is None else float(value)
    per_joint = {str(j): float(v) for j, v in dict(per or {}).items()}
    return overall, per_joint


def _history_entry(k: int, seed_k: int, session_res: Mapping[str, Any],
                   update_res: Mapping[str, Any], session: Path, promp: Path
                   ) -> dict[str, Any]:
    rmse = {str(j): float(v) for j, v in update_res["rmse_deg"].items()}
    tau, tau_joint = tau_summary(session_res)
    return {
        "iteration": k, "promp_in": f"promp_{k - 1}.mcap", "session": session.name,
        "promp_out": promp.name, "session_seed": seed_k, "rmse_deg": rmse,
        "max_rmse_deg": float(max(rmse.values())), "converged": bool(update_res["converged"]),
        "mean_abs_tau_e_nm": tau, "mean_abs_tau_e_per_joint_nm": tau_joint,
        "mean_w": float(session_res.get("mean_w", float("nan"))),
        "updates": int(update_res["updates"]),
        "model_duration_s": float(update_res["model_duration_s"]),
        "session_sha256": sha256_file(session), "promp_sha256": sha256_file(promp)}


def _result(run_dir: Path, rec: Mapping[str, Any]) -> dict[str, Any]:
    hist = rec["history"]
    k = len(hist)
    return {"iterations": k, "converged": rec["converged"], "preset": rec.get("preset"),
            "initial_demos": rec.get("initial_demos"),
            "rmse_deg_history": [dict(h["rmse_deg"]) for h in hist],
            "run_dir": str(run_dir), "final_promp": str(run_dir / f"promp_{k}.mcap")}


def _postfix(history: Sequence[Mapping[str, Any]], stop_window: int) -> dict[str, str]:
    """Progress-bar fields: the last RMSE per joint and the run of converged sessions."""
    streak = 0
    for h in reversed(history):
        if not h["converged"]:
            break
        streak += 1
    return {**{str(j): f"{v:.2f}°" for j, v in history[-1]["rmse_deg"].items()},
            "below": f"{min(streak, stop_window)}/{stop_window}"}


def _check_task(task: str) -> None:
    """``iterate --task``: ``plan`` or a built-in task; not ``mean``, which follows the plan."""
    from exocli.sim.tasks import TASKS

    if task != "plan" and task not in TASKS:
        raise ParameterError(f"--task must be plan or a built-in task ({', '.join(TASKS)}), "
                             f"not '{task}' (the plan's mean changes with every update; the "
                             "patient's task must not)")


def iterate(promp_path: str | Path, grader_path: str | Path | None, friction_path: str | Path,
            patient: str | Path, run_dir: str | Path, *, max_iterations: int = 100,
            tolerance_deg: float = 2.0, seed: int = 0, plant_path: str | Path | None = None,
            subject: int = 0, repetitions: int = 1, weight: float = 1.0,
            forgetting: float = PRESETS["default"].forgetting, mpc_solver: str = "daqp",
            timing: str = "patient", stop_window: int = PRESETS["default"].stop_window,
            band_width: str = "fitted", progress: bool = True, preset: str | None = None,
            task: str = "plan") -> dict[str, Any]:
    """``exo iterate``: run-session and update-promp until every joint's RMSE < tolerance.

    Iteration ``k`` (from 1) runs :func:`exocli.pipeline.run_session_stage` with
    ``promp_{k-1}.mcap`` (seed :func:`session_seed`) into ``session_k.mcap``, then
    :func:`exocli.pipeline.update_promp_stage` into ``promp_k.mcap``. The loop stops
    once the RMSE (plan vs actual motion of the session, every joint) has been below
    ``tolerance_deg`` in ``stop_window`` consecutive iterations, or after
    ``max_iterations`` iterations. Layout of the run directory and resuming: module
    docstring.

    Parameters
    ----------
    promp_path, grader_path, friction_path : path
        Initial ProMP (fit-promp), grader (train-grader), friction model
        (identify-friction). ``grader_path`` None: no grader (score 0, ``w = w(0)``
        throughout, as for ``exo run-session`` without ``--grader``).
    patient : str or path
        Patient profile name or TOML file (as for ``exo run-session``).
    run_dir : path
        The run directory; created if missing. A directory holding a run with other
        parameters or other inputs is refused.
    max_iterations : int
        At most this many iterations in total (counting resumed ones); a later call with a
        larger value continues a run that did not converge.
    tolerance_deg : float
        Convergence tolerance on every joint's RMSE, deg (the paper: 2).
    stop_window : int
        Consecutive iterations below the tolerance that end the run (>= 1; 1 = the
        paper's rule, stop at the first session below it). A run shorter than it
        (``max_iterations`` smaller) cannot converge; a later call with a larger
        ``max_iterations`` continues it.
    seed : int
        Seed of the patient and the noise (:func:`session_seed`).
    plant_path : path, optional
        Plant TOML (default: the packaged one).
    subject, repetitions, mpc_solver
        As for ``exo run-session``.
    weight, forgetting, timing, band_width
        As for ``exo update-promp`` (``band_width``: :func:`exocli.promp.update_promp`).
    progress : bool
        Show a progress bar on stderr with the current RMSE per joint.
    preset : str, optional
        Name of the :data:`PRESETS` entry the settings come from, recorded in ``run.json``
        (the settings themselves are the arguments above).
    task : str
        What the patient intends in every session (``run-session --task``): ``plan``, the
        task stored with the initial ProMP (kept by every update,
        :mod:`exocli.taskfile`), or a built-in task name.

    Returns
    -------
    dict
        ``{"iterations": k, "converged": bool, "rmse_deg_history": [{joint: deg}, ...],
        "run_dir": str, "final_promp": str}``; ``converged``: the stop rule held (the
        last ``stop_window`` sessions below the tolerance, :func:`run_converged`).

    Raises
    ------
    ParameterError
        A parameter is out of range, or ``run_dir`` holds a run with other parameters or
        inputs.
    InputFileError
        An input file is missing (or the stages find it unreadable).
    OutputFileError
        ``run_dir`` is a file, or a folder with files that are not a run's.
    """
    from tqdm import tqdm

    _check_parameters(max_iterations, tolerance_deg, repetitions, weight, forgetting, subject,
                      stop_window)
    pipeline.check_timing(timing)
    check_band_width(band_width)
    _check_task(task)
    inputs: dict[str, dict[str, str] | None] = {
        "promp": _input("ProMP", promp_path, pipeline.PROMP_HINT),
        "grader": None if grader_path is None else _input("grader", grader_path,
                                                          pipeline.GRADER_HINT),
        "friction": _input("friction", friction_path, pipeline.FRICTION_HINT),
        "plant": None if plant_path is None else _input("plant", plant_path,
                                                        "give a plant TOML file"),
        "patient": None}
    patient_str = str(patient)
    if Path(patient).is_file():
        inputs["patient"] = _input("patient profile", patient, "give a profile TOML file")
        patient_str = "file"  # the profile is identified by its hash, not its path
    parameters = {"patient": patient_str, "tolerance_deg": float(tolerance_deg),
                  "seed": int(seed), "subject": int(subject), "repetitions": int(repetitions),
                  "weight": float(weight), "forgetting": float(forgetting),
                  "mpc_solver": str(mpc_solver), "timing": str(timing),
                  "stop_window": int(stop_window), "band_width": str(band_width),
                  "task": str(task)}

    d = Path(run_dir)
    if d.exists() and not d.is_dir():
        raise OutputFileError("is a file; give a directory for the run", d)
    # every input file validated before the run directory is made or anything written
    loaded = pipeline.load_promp(promp_path)
    if grader_path is not None:
        pipeline.load_grader(grader_path)
    friction = pipeline.load_friction(friction_path)
    from exocli.sim.params import load_plant

    params = load_plant(plant_path)
    if loaded.model.joint_names == params.active_names \
            and tuple(friction.names) == params.active_names:
        pipeline.check_plan(params, loaded, friction)  # a plan too fast: before the run dir
    d.mkdir(parents=True, exist_ok=True)
    for role in ("promp", "grader", "friction", "plant", "patient"):
        info = inputs[role]
        if info is not None and Path(info["path"]).parent == d.resolve() \
                and _LAYOUT.match(Path(info["path"]).name):
            raise OutputFileError(f"the input {info['path']} lies in the run directory under "
                                  "a name the run writes; choose another directory", d)

    run_json = d / RUN_JSON
    if run_json.exists():
        rec = read_run(d)
        rec["parameters"].setdefault("timing", "plan")  # runs before --timing existed
        rec["parameters"].setdefault("stop_window", 1)  # runs before --stop-window
        rec["parameters"].setdefault("band_width", "updated")  # runs before --band-width
        rec["parameters"].setdefault("task", "plan")  # runs before --task
        old_hashes = {r: (v or {}).get("sha256") for r, v in rec["inputs"].items()}
        new_hashes = {r: (v or {}).get("sha256") for r, v in inputs.items()}
        if rec["parameters"] != parameters or old_hashes != new_hashes:
            diff = sorted({k for k in {*parameters, *rec["parameters"]}
                           if rec["parameters"].get(k) != parameters.get(k)}
                          | {f"input {k}" for k in {*old_hashes, *new_hashes}
                             if old_hashes.get(k) != new_hashes.get(k)})
            raise ParameterError(f"holds a run with other parameters or inputs "
                                 f"({', '.join(diff)}); choose another run directory or "
                                 "call with the same parameters and inputs", run_json)
        done = _complete_iterations(d, rec["history"])
        rec["history"] = rec["history"][:done]
    else:
        stray = [p.name for p in d.iterdir() if not _LAYOUT.match(p.name)]
        if stray:
            raise OutputFileError(f"is not empty and has no {RUN_JSON} (found "
                                  f"{', '.join(sorted(stray)[:3])}); give a new or empty "
                                  "directory for the run", d)
        done = 0
        rec = {"format": RUN_FORMAT, "exo_version": __version__, "parameters": parameters,
               "seed_rule": SEED_RULE, "inputs": inputs, "history": []}
    rec["preset"] = preset
    rec["initial_demos"] = loaded.initial_demos
    _clean_run_dir(d, done)
    promp0 = d / "promp_0.mcap"
    if not promp0.is_file() or sha256_file(promp0) != inputs["promp"]["sha256"]:
        _copy_atomic(Path(promp_path), promp0)
    rec["max_iterations"] = int(max_iterations)
    rec["inputs"] = inputs  # current paths (the hashes are equal)
    history: list[dict[str, Any]] = rec["history"]

    def save() -> None:
        rec["iterations"] = len(history)
        rec["converged"] = run_converged(history, stop_window)
        rec["final_promp"] = f"promp_{len(history)}.mcap"
        _write_json_atomic(run_json, rec)

    save()
    if rec["converged"] or done >= max_iterations:
        return _result(d, rec)

    with tqdm(total=max_iterations, initial=done, desc="iterate", unit="it",
              disable=bar_disable(progress), file=sys.stderr, leave=False) as bar:
        if history:
            bar.set_postfix(_postfix(history, stop_window))
        for k in range(done + 1, max_iterations + 1):
            promp_in, session, promp_out = run_paths(d, k)
            seed_k = session_seed(seed, k)
            sres = pipeline.run_session_stage(
                promp_in, grader_path, friction_path, patient, session,
                repetitions=repetitions, seed=seed_k, plant_path=plant_path, subject=subject,
                first_repetition=first_trial(k, repetitions), mpc_solver=mpc_solver,
                progress=False, task=task)
            ures = pipeline.update_promp_stage(promp_in, session, promp_out, weight=weight,
                                               forgetting=forgetting,
                                               tolerance_deg=tolerance_deg, timing=timing,
                                               band_width=band_width)
            entry = _history_entry(k, seed_k, sres, ures, session, promp_out)
            if not all(math.isfinite(v) for v in entry["rmse_deg"].values()):
                raise DataError(f"iteration {k}: the RMSE is not finite", session)
            history.append(entry)
            save()
            bar.update(1)
            bar.set_postfix(_postfix(history, stop_window))
            if rec["converged"]:
                break
    return _result(d, rec)
