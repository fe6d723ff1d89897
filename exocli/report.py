"""``exo report``: the paper's result figures and a summary of an ``exo iterate`` run.

:func:`make_report` reads a run directory (``run.json`` and the MCAP files next to it,
see :mod:`exocli.runs`) and writes, as PNG and PDF:

* ``rmse_vs_iteration``: RMSE per joint (plan vs actual motion) after every session, with
  the convergence tolerance (paper Sec. V-C: below 2 deg after 43 demonstrations), and
  the model's duration after each update (``update-promp --timing``);
* ``fig6_promp``: the original ProMP, mean ± std per joint (paper Fig. 6);
* ``fig9_trajectories``: original vs individualized ProMP mean with the patient's actual
  motion of the last session (paper Fig. 9);
* ``fig7_session``: grader score ``s``, impedance weight ``w(s)`` and the impedance error
  per joint of the first and the last session (paper Fig. 7);
* ``closed_loop_goals``: the closed-loop goals of issue #23 over the run's sessions
  (:mod:`exocli.closed_loop_metrics`; also a table in ``report.md``);
* ``fig10_comparison``: original vs individualized model on the same patient and seed:
  RMSE, mean |interaction torque|, mean ``w`` (paper Fig. 10);
* ``score_forecast``: the MPC's predicted change of its score over the horizon against the
  actual one (issue #23 goal 4), per profile: the run's sessions and, with the comparison,
  every impaired profile's trials with the MPC on (:func:`mpc_on_off_sessions`), whose
  MPC-on/off table of samples outside the safe region is in ``report.md``;
* with a friction file: Table II (identified vs true friction parameters) and the
  disturbance-learning figures of :func:`exocli.figures.plot_friction`;

and ``report.md``, which lists every measured number next to the paper's.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from exocli import closed_loop_metrics, pipeline
from exocli.errors import InputFileError, ParameterError
from exocli.figures import attached_friction, new_figure, plant_friction, save_figure
from exocli.mcapio import read_mcap, sha256_file
from exocli.report_settings import (
    learning_settings,
    plot_settings_rmse,
    read_beside,
    settings_markdown,
)
from exocli.runs import first_trial, read_run, run_converged, run_paths, session_seed, tau_summary

#: The paper's numbers (Sec. V).
PAPER: dict[str, Any] = {
    "tracking_error_with_rad": 0.034,
    "tracking_error_without_rad": 0.068,
    "demonstrations_to_converge": 43,
    "tolerance_deg": 2.0,
    # Table II (converged friction parameters a, b, c); also the simulated plant's truth.
    "friction": {"J1": (4.014, -1.012, 0.311), "J2": (2.251, 0.848, -1.118),
                 "J4": (6.136, -18.632, 16.428)},
}

COMPARE_ORIGINAL = "compare_original.mcap"
COMPARE_INDIVIDUALIZED = "compare_individualized.mcap"


# --------------------------------------------------------------------------- reading


def _final_index(run: Mapping[str, Any], run_dir: Path) -> int:
    k = len(run["history"])
    if k < 1:
        raise InputFileError("records no complete iteration yet; run 'exo iterate' with this "
                             "directory first", run_dir / "run.json")
    for i in range(k + 1):
        p = run_dir / f"promp_{i}.mcap"
        if not p.is_file():
            raise InputFileError("is missing from the run directory; run 'exo iterate' with "
                                 "this directory again to redo it", p)
    for i in range(1, k + 1):
        p = run_dir / f"session_{i}.mcap"
        if not p.is_file():
            raise InputFileError("is missing from the run directory; run 'exo iterate' with "
                                 "this directory again to redo it", p)
    return k


def session_summary(path: str | Path) -> dict[str, Any]:
    """The ``exo.session.summary`` record of a session file (``run-session``).

    Parameters
    ----------
    path : path

    Returns
    -------
    dict
        The summary (``rmse_deg``, ``mean_abs_tau_e_nm``, ``mean_w``, ...).
    """
    f = read_mcap(path, topics=())
    rec = f.metadata.get("exo.session.summary")
    if rec is None or "json" not in rec:
        raise InputFileError("has no exo.session.summary record; give a session from "
                             "'exo run-session'", path)
    try:
        return json.loads(rec["json"])
    except json.JSONDecodeError:
        raise InputFileError("its exo.session.summary record is not valid JSON", path) from None


def _band(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Names, t (s), mean, std and the safe band (rad; (T, n), (T, n), (2, T, n)) of a
    ProMP file's ``/promp/band``."""
    f = read_mcap(path, topics=("/promp/band",), require=("/promp/band",),
                  hint="give a ProMP from 'exo fit-promp' or 'exo update-promp'")
    band = [m for _, m in f.messages["/promp/band"]]
    return (list(band[0]["name"]), np.array([m["t"] for m in band]),
            np.array([m["mean_position"] for m in band]),
            np.array([m["std_position"] for m in band]),
            np.array([[m["lower_position"] for m in band], [m["upper_position"] for m in band]]))


def _series(f: Any, topic: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Time (repetitions placed one after the other, s) and ``key`` values of a topic."""
    rows = [m for _, m in f.messages.get(topic, [])]
    if not rows:
        return np.zeros(0), np.zeros((0,))
    t, vals, offset, last_demo, last_t = [], [], 0.0, rows[0]["demo"], 0.0
    for m in rows:
        if m["demo"] != last_demo:
            offset += last_t + 0.01
            last_demo = m["demo"]
        t.append(offset + float(m["t"]))
        last_t = float(m["t"])
        vals.append(m[key])
    return np.array(t), np.array(vals, dtype=float)


def _grader_threshold(run: Mapping[str, Any]) -> float:
    info = run["inputs"].get("grader") or {}
    try:
        f = read_mcap(info.get("path", ""), topics=())
        return float(json.loads(f.metadata["exo.model.grader"]["meta"])["threshold"])
    except Exception:  # noqa: BLE001 - the line is decoration; the default is the paper's
        return 3.0


def _true_friction(f: Any, names: Sequence[str], plant_path: str | Path | None = None
                   ) -> np.ndarray | None:
    """True (a, b, c) per joint: a plant file given, else the one attached to ``f``."""
    if plant_path is not None:
        p = Path(plant_path)
        if not p.is_file():
            raise InputFileError("no such plant file", p)
        try:
            data = tomllib.loads(p.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise InputFileError(f"is not a readable plant TOML file ({e})", p) from None
        return plant_friction(data, names)
    return attached_friction(f, names)


# --------------------------------------------------------------------------- comparison


def _reusable(path: Path, inputs: Sequence[str | Path], parameters: Mapping[str, Any],
              seed: int) -> bool:
    """Whether a comparison session made earlier can be kept: its provenance records the
    same inputs (every file of ``inputs`` by hash: ProMP, grader, friction model, plant
    and patient files), the same run-session ``parameters`` (patient, trials, subject,
    first trial, MPC solver) and the same seed. Anything else (an older file without
    these records, another patient or trial set after ``iterate`` continued the run) is
    made again."""
    if not path.is_file():
        return False
    try:
        prov = read_mcap(path, topics=()).provenance
    except Exception:  # noqa: BLE001 - an unreadable old file is simply redone
        return False
    par = prov.get("parameters") or {}
    if any(str(par.get(k)) != str(v) for k, v in parameters.items()):
        return False
    if str((prov.get("seeds") or {}).get("seed")) != str(seed):
        return False
    recorded = set((prov.get("inputs_sha256") or {}).values())
    return all(sha256_file(f) in recorded for f in inputs)


def _check_trials(trials: int) -> None:
    if not (isinstance(trials, int) and trials >= 1):
        raise ParameterError(f"--compare-trials must be a whole number >= 1, not {trials}")


def compare_models(run_dir: str | Path, report_dir: str | Path, *, trials: int = 5,
                   progress: bool = False, reuse: bool = True) -> tuple[Path, Path]:
    """Run the original and the final ProMP on the same patient with the same seed.

    Both sessions use the run's grader, friction model, plant, patient, subject, MPC solver
    and seed (the seed of the run's first session, :func:`exocli.runs.session_seed`), taken
    from ``run.json``, and the same ``trials`` new trials of the patient (the ones after the
    run's last session). One trial's RMSE varies by several degrees from trial to trial
    (J4 2-6 deg within one run of ``make reproduce``), so the comparison pools several.

    Parameters
    ----------
    run_dir : path
        A run directory of ``exo iterate``.
    report_dir : path
        Where ``compare_original.mcap`` and ``compare_individualized.mcap`` are written.
    trials : int
        Trials (repetitions) in each comparison session, >= 1.
    progress : bool
        Progress bars of the sessions on stderr.
    reuse : bool
        Keep a comparison file that already exists and was made from the same ProMP and
        number of trials.

    Returns
    -------
    (Path, Path)
        The original and the individualized session.
    """
    _check_trials(trials)
    d = Path(run_dir)
    run = read_run(d)
    k = _final_index(run, d)
    par, inp = run["parameters"], run["inputs"]
    patient = inp["patient"]["path"] if inp.get("patient") else par["patient"]
    plant = inp["plant"]["path"] if inp.get("plant") else None
    out_dir = Path(report_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    grader = (inp.get("grader") or {}).get("path")
    seed = session_seed(int(par["seed"]), 1)
    first = first_trial(k + 1, int(par["repetitions"]))
    expected = {"repetitions": trials, "subject": int(par["subject"]),
                "first_repetition": first, "mpc_solver": par["mpc_solver"],
                "grader": "none" if grader is None else "file"}
    if not inp.get("patient"):  # a shipped profile: by name (a file: by hash below)
        expected["patient"] = par["patient"]
    files = [p for p in (grader, inp["friction"]["path"], plant,
                         (inp.get("patient") or {}).get("path")) if p is not None]
    outs = []
    for promp, name in ((d / "promp_0.mcap", COMPARE_ORIGINAL),
                        (d / f"promp_{k}.mcap", COMPARE_INDIVIDUALIZED)):
        out = out_dir / name
        if not (reuse and _reusable(out, [promp, *files], expected, seed)):
            pipeline.run_session_stage(
                promp, grader, inp["friction"]["path"], patient, out,
                repetitions=trials, seed=seed, plant_path=plant,
                subject=int(par["subject"]), first_repetition=first,
                mpc_solver=par["mpc_solver"], progress=progress)
        outs.append(out)
    return outs[0], outs[1]


def mpc_on_off_sessions(run_dir: str | Path, report_dir: str | Path, *, trials: int = 2,
                        progress: bool = False, reuse: bool = True
                        ) -> dict[str, tuple[Path, Path]]:
    """The final model on every impaired profile, the same trials with the MPC on and off.

    Every shipped impaired profile (:data:`exocli.closed_loop_metrics.IMPAIRED_PROFILES`)
    and the run's own patient run the run's final ProMP with its grader, friction model,
    plant, subject, MPC solver and seed, on ``trials`` new trials (the ones after the
    run's last session, as :func:`compare_models`), once with the MPC (eqs. 9-13) and
    once without it (the ProMP mean as the reference; ``run-session --no-mpc``).

    Returns
    -------
    dict profile -> (Path, Path)
        ``mpc_on_<profile>.mcap`` and ``mpc_off_<profile>.mcap`` in ``report_dir``.
    """
    _check_trials(trials)
    d = Path(run_dir)
    run = read_run(d)
    k = _final_index(run, d)
    par, inp = run["parameters"], run["inputs"]
    own = inp["patient"]["path"] if inp.get("patient") else par["patient"]
    profiles: dict[str, str] = {p: p for p in closed_loop_metrics.IMPAIRED_PROFILES}
    if inp.get("patient"):  # a profile file: by its name, run from the file
        profiles.setdefault(Path(own).stem, own)
    plant = inp["plant"]["path"] if inp.get("plant") else None
    grader = (inp.get("grader") or {}).get("path")
    seed = session_seed(int(par["seed"]), 1)
    first = first_trial(k + 1, int(par["repetitions"]))
    final = d / f"promp_{k}.mcap"
    files = [p for p in (final, grader, inp["friction"]["path"], plant) if p is not None]
    out_dir = Path(report_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    outs: dict[str, tuple[Path, Path]] = {}
    for name, patient in profiles.items():
        pair = []
        for adjust in (True, False):
            out = out_dir / f"mpc_{'on' if adjust else 'off'}_{name}.mcap"
            expected = {"repetitions": trials, "subject": int(par["subject"]),
                        "first_repetition": first, "mpc_solver": par["mpc_solver"],
                        "mpc": adjust, "grader": "none" if grader is None else "file"}
            extra = [patient] if patient != name else []  # a file: by hash
            if not extra:
                expected["patient"] = name
            if not (reuse and _reusable(out, [*files, *extra], expected, seed)):
                pipeline.run_session_stage(
                    final, grader, inp["friction"]["path"], patient, out,
                    repetitions=trials, seed=seed, plant_path=plant,
                    subject=int(par["subject"]), first_repetition=first, adjust=adjust,
                    mpc_solver=par["mpc_solver"], progress=progress)
            pair.append(out)
        outs[name] = (pair[0], pair[1])
    return outs


def _run_patient(run: Mapping[str, Any]) -> str:
    """The run's patient: a shipped profile's name, or a profile file's stem."""
    patient = str(run["parameters"]["patient"])
    if patient == "file":
        patient = Path((run["inputs"].get("patient") or {}).get("path", "file")).stem
    return patient


# --------------------------------------------------------------------------- figures


def rmse_history_figure(run: Mapping[str, Any]) -> Figure:
    """``rmse_vs_iteration``: RMSE per joint after every session, with the tolerance."""
    hist = run["history"]
    tol = float(run["parameters"]["tolerance_deg"])
    names = list(hist[0]["rmse_deg"])
    it = np.array([h["iteration"] for h in hist])
    fig, ax = new_figure(figsize=(8, 4.4), layout="constrained")
    for j, name in enumerate(names):
        ax.plot(it, [h["rmse_deg"][name] for h in hist], marker="o", ms=4, color=f"C{j}",
                label=name)
    ax.axhline(tol, color="k", ls="--", lw=1, label=f"tolerance {tol:g} deg")
    ax.set_xlabel("iteration (session k, planned with promp_{k-1})")
    ax.set_ylabel("RMSE planned vs actual [deg]")
    ax.set_xticks(it if len(it) <= 20 else np.linspace(it[0], it[-1], 10).round())
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    durations = [h.get("model_duration_s") for h in hist]
    if all(isinstance(d, (int, float)) for d in durations):  # runs of this version
        ax2 = ax.twinx()
        (line,) = ax2.plot(it, durations, color="0.45", ls=":", marker=".", ms=4)
        ax2.set_ylabel("planned duration after the update [s]", color="0.35")
        handles.append(line)
        labels.append("planned duration (right)")
    ax.legend(handles, labels, fontsize=9, loc="upper center", bbox_to_anchor=(0.5, -0.16),
              ncol=len(handles))
    ax.set_title("Individualization: RMSE per joint vs iteration")
    return fig


def plot_rmse_history(run: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """:func:`rmse_history_figure` written into ``out_dir`` (PNG and PDF)."""
    return save_figure(rmse_history_figure(run), out_dir, "rmse_vs_iteration")


def plot_fig6(promp0: Path, out_dir: Path, demos_path: str | Path | None) -> list[Path]:
    """``fig6_promp``: :func:`exocli.figures.plot_promp` of the original ProMP, renamed."""
    from exocli.figures import plot_promp

    paths = []
    for p in plot_promp(promp0, out_dir, demos_path=demos_path):
        target = p.with_name("fig6_promp" + p.suffix)
        os.replace(p, target)
        paths.append(target)
    return paths


def fig9_figure(promp0: Path, final: Path, last_session: Path, k: int) -> Figure:
    """``fig9_trajectories``: original vs individualized mean with the actual motion."""
    from exocli.demos import demos_from_file

    names, t0, m0, _, _ = _band(promp0)
    _, t1, m1, s1, b1 = _band(final)
    demos = demos_from_file(read_mcap(last_session, topics=("/demos", "/robot/joint_state")))
    fig, axes = new_figure(len(names), 1, figsize=(8, 2.5 * len(names)), sharex=True,
                             squeeze=False, layout="constrained")
    for j, name in enumerate(names):
        ax = axes[j, 0]
        for r, dm in enumerate(demos):
            ax.plot(dm.t, np.rad2deg(dm.q[:, j]), color="C3", lw=1.0, alpha=0.8,
                    label=f"actual motion, session {k}" if r == 0 else None)
        ax.fill_between(t1, np.rad2deg(m1[:, j] - s1[:, j]), np.rad2deg(m1[:, j] + s1[:, j]),
                        color="C0", alpha=0.15, label="individualized ± 1 std")
        for e, edge in enumerate(b1):
            ax.plot(t1, np.rad2deg(edge[:, j]), color="C0", ls=":", lw=0.9,
                    label="its safe band (the MPC's bounds)" if e == 0 else None)
        ax.plot(t0, np.rad2deg(m0[:, j]), color="0.3", ls="--", lw=1.4,
                label="original mean (promp_0)")
        ax.plot(t1, np.rad2deg(m1[:, j]), color="C0", lw=1.8,
                label=f"individualized mean (promp_{k})")
        ax.set_title(name)
        ax.set_ylabel("angle [deg]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="best")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Original vs individualized planned trajectory (paper Fig. 9)")
    return fig


def plot_fig9(promp0: Path, final: Path, last_session: Path, out_dir: Path,
              k: int) -> list[Path]:
    """:func:`fig9_figure` written into ``out_dir`` (PNG and PDF)."""
    return save_figure(fig9_figure(promp0, final, last_session, k), out_dir,
                       "fig9_trajectories")


def fig7_figure(sessions: Sequence[tuple[str, Path]], threshold: float) -> Figure:
    """``fig7_session``: score, w(s) and impedance error per joint of some sessions."""
    files = [(label, read_mcap(p, topics=("/grader/score", "/control/impedance_error",
                                          "/robot/interaction_torque")))
             for label, p in sessions]
    names = list(files[0][1].joint_names())
    rows = 2 + len(names)
    fig, axes = new_figure(rows, len(files), figsize=(5.5 * len(files), 1.9 * rows),
                             sharex="col", squeeze=False, layout="constrained")
    for c, (label, f) in enumerate(files):
        t, s = _series(f, "/grader/score", "s")
        _, w = _series(f, "/grader/score", "w")
        ax = axes[0, c]
        ax.plot(t, s, color="C0", lw=1, label="score s")
        ax.axhline(threshold, color="C3", ls="--", lw=1, label=f"threshold {threshold:g}")
        if s.size and float(np.max(s)) > 20 * threshold:  # keep the threshold visible
            ax.set_yscale("symlog", linthresh=threshold)
        ax.set_title(f"{label}: grader score")
        ax.set_ylabel("s [-]")
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[1, c]
        ax.plot(t, w, color="C1", lw=1)
        ax.set_title(f"{label}: impedance weight w(s)")
        ax.set_ylabel("w [-]")
        te, err = _series(f, "/control/impedance_error", "torque")
        tt, tau = _series(f, "/robot/interaction_torque", "torque")
        # what the error is measured against: tau_e / w(s), the right side of eq. 16
        ref = tau / np.interp(tt, t, w)[:, None] if tau.size and w.size else None
        for j, name in enumerate(names):
            ax = axes[2 + j, c]
            title = f"{name}: impedance error"
            if ref is not None:
                ax.plot(tt, ref[:, j], color="0.55", lw=0.8, label="tau_e / w(s)")
            if err.size:
                ax.plot(te, err[:, j], color=f"C{2 + j}", lw=0.8, label="impedance error")
                if ref is not None and ref.shape[0] == err.shape[0]:
                    ratio = float(np.sqrt(np.mean(err[:, j] ** 2))
                                  / max(np.sqrt(np.mean(ref[:, j] ** 2)), 1e-12))
                    title += f" (RMS {ratio:.2f} x RMS of tau_e / w)"
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(title, fontsize=10)
            ax.set_ylabel("torque [Nm]")
            if j == 0:
                ax.legend(fontsize=7, loc="upper right")
        axes[-1, c].set_xlabel("time [s]")
        for r in range(rows):
            axes[r, c].grid(alpha=0.3)
    fig.suptitle("Safety grading and variable impedance during a session (paper Fig. 7)")
    return fig


def plot_fig7(sessions: Sequence[tuple[str, Path]], threshold: float,
              out_dir: Path) -> list[Path]:
    """:func:`fig7_figure` written into ``out_dir`` (PNG and PDF)."""
    return save_figure(fig7_figure(sessions, threshold), out_dir, "fig7_session")


def fig10_figure(original: Mapping[str, Any], individualized: Mapping[str, Any],
                 labels: tuple[str, str]) -> Figure:
    """``fig10_comparison``: RMSE, mean |tau_e| per joint and mean w, two models."""
    names = list(original["rmse_deg"])
    fig, axes = new_figure(1, 3, figsize=(13, 4), layout="constrained",
                             gridspec_kw={"width_ratios": [3, 3, 1.4]})
    x = np.arange(len(names))
    bw = 0.38

    def bars(ax: Any, key: str, ylabel: str, title: str) -> None:
        for i, (sm, lab, col) in enumerate(((original, labels[0], "0.6"),
                                            (individualized, labels[1], "C0"))):
            vals = [float(sm[key][n]) for n in names]
            b = ax.bar(x + (i - 0.5) * bw, vals, bw, color=col, label=lab)
            ax.bar_label(b, fmt="%.2f", fontsize=7, padding=1)
        ax.set_xticks(x, names)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.margins(y=0.15)
        ax.grid(axis="y", alpha=0.3)

    bars(axes[0], "rmse_deg", "RMSE planned vs actual [deg]", "Tracking RMSE per joint")
    bars(axes[1], "mean_abs_tau_e_per_joint_nm", "mean |interaction torque| [Nm]",
         "Interaction torque per joint")
    axes[0].legend(fontsize=8, loc="upper left")
    ax = axes[2]
    vals = [float(original["mean_w"]), float(individualized["mean_w"])]
    b = ax.bar([0, 1], vals, 0.6, color=["0.6", "C0"])
    ax.bar_label(b, fmt="%.2f", fontsize=8, padding=1)
    ax.set_xticks([0, 1], ["original", "individ."])
    ax.set_ylabel("mean w [-]")
    ax.set_title("Impedance weight")
    ax.margins(y=0.15)
    ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Original vs individualized assistance (paper Fig. 10)")
    return fig


def plot_fig10(original: Mapping[str, Any], individualized: Mapping[str, Any],
               labels: tuple[str, str], out_dir: Path) -> list[Path]:
    """:func:`fig10_figure` written into ``out_dir`` (PNG and PDF)."""
    return save_figure(fig10_figure(original, individualized, labels), out_dir,
                       "fig10_comparison")


# --------------------------------------------------------------------------- friction


def friction_table(friction_path: str | Path, plant_path: str | Path | None = None
                   ) -> dict[str, Any]:
    """Table II: identified vs true ``(a, b, c)`` per joint and the tracking errors.

    Parameters
    ----------
    friction_path : path
        An ``identify-friction`` file.
    plant_path : path, optional
        Plant TOML with the true values; default: the plant attached to the friction file.

    Returns
    -------
    dict
        ``{"params": {joint: {"identified": [a, b, c], "true": [a, b, c] or None}},
        "tracking_error_rad": {"with": x, "without": x}, "tracking_error_per_joint_rad":
        {joint: {"with": x, "without": x}}, "converged": bool, "converged_at_s": x,
        "sim_time_s": x, "law": str}``
    """
    model = pipeline.load_friction(friction_path)
    f = read_mcap(friction_path, topics=())
    names = list(model.names)
    meta = json.loads(f.metadata["exo.model.friction"]["meta"])
    truth = _true_friction(f, names, plant_path)
    mw = [float(v) for v in meta.get("mae_with_rad", [math.nan] * len(names))]
    mo = [float(v) for v in meta.get("mae_without_rad", [math.nan] * len(names))]
    return {
        "params": {n: {"identified": [float(v) for v in model.params[j]],
                       "true": None if truth is None else [float(v) for v in truth[j]]}
                   for j, n in enumerate(names)},
        "tracking_error_rad": {"with": float(np.mean(mw)), "without": float(np.mean(mo))},
        "tracking_error_per_joint_rad": {n: {"with": a, "without": b}
                                         for n, a, b in zip(names, mw, mo, strict=True)},
        "converged": bool(meta.get("converged", False)),
        "converged_at_s": meta.get("converged_at_s"), "sim_time_s": meta.get("sim_time_s"),
        "law": meta.get("law")}


# --------------------------------------------------------------------------- report


def _fmt(x: Any, nd: int = 3) -> str:
    return "n/a" if x is None else f"{float(x):.{nd}f}"


def per_trial_lower(original: Mapping[str, Any], individualized: Mapping[str, Any]
                    ) -> dict[str, Any] | None:
    """Trial by trial, is the individualized session lower (paired, same trial and seed)?

    Parameters
    ----------
    original, individualized : mapping
        Session summaries with ``per_repetition`` (the same number of trials).

    Returns
    -------
    dict or None
        ``trials`` and, for ``max_rmse_deg`` (the largest joint's), ``mean_abs_tau_e_nm``
        and ``mean_w``, the number of trials in which the individualized value is lower;
        None if a summary has no ``per_repetition`` (files of older versions) or the
        counts differ.
    """
    a, b = original.get("per_repetition"), individualized.get("per_repetition")
    if not a or not b or len(a) != len(b):
        return None

    def vals(r: Mapping[str, Any]) -> tuple[float, float, float]:
        return (max(r["rmse_deg"].values()), float(r["mean_abs_tau_e_nm"]),
                float(r["mean_w"]))

    pairs = [(vals(x), vals(y)) for x, y in zip(a, b, strict=True)]
    return {"trials": len(pairs), **{key: sum(y[i] < x[i] for x, y in pairs) for i, key in
                                     enumerate(("max_rmse_deg", "mean_abs_tau_e_nm",
                                                "mean_w"))}}


def _lower(a: float, b: float) -> str:
    return "yes" if b < a else "no"


def _markdown(res: Mapping[str, Any], run: Mapping[str, Any], figures: Sequence[str],
              beside: Mapping[str, Any] | None = None) -> str:
    par = run["parameters"]
    tol = float(par["tolerance_deg"])
    window = int(par.get("stop_window", 1))
    hist = res["rmse_deg_history"]
    names = list(hist[0])
    rule = ("the first session" if window == 1 else f"{window} sessions in a row")
    lines = [
        "# exo report", "",
        f"Run directory: `{res['run_dir']}`; patient `{par['patient']}`, subject "
        f"{par['subject']}, seed {par['seed']}, {par['repetitions']} repetition(s) per "
        f"session, update weight {par['weight']:g}, forgetting {par['forgetting']:g}, "
        f"stop window {window}, band width {par.get('band_width', 'updated')}.", "",
        "## Individualization (paper Sec. V-C)", "",
        f"- Iterations: **{res['iterations']}**; converged (every joint's RMSE < {tol:g} deg "
        f"in {rule}): **{'yes' if res['converged'] else 'no'}**.",
        f"- Sessions' trajectories added to the ProMP: {res['updates']} (the final model "
        f"holds {res['n_trajectories']:g} weighted trajectories). Paper: below 2 deg after "
        f"{PAPER['demonstrations_to_converge']} demonstrations.",
        "- Final RMSE per joint (deg): "
        + ", ".join(f"{n} {hist[-1][n]:.3f}" for n in names)
        + f" (max {max(hist[-1].values()):.3f}; tolerance {tol:g}).", "",
        "| iteration | " + " | ".join(f"{n} RMSE [deg]" for n in names)
        + f" | mean \\|tau_e\\| [Nm] | mean w | below {tol:g} deg |",
        "|---" * (len(names) + 4) + "|"]
    for h in run["history"]:
        tau, tau_j = tau_summary(h)
        tau_s = f"{tau:.2f}" + (" (" + ", ".join(f"{j} {v:.2f}" for j, v in tau_j.items())
                                + ")" if tau_j else "")
        lines.append(f"| {h['iteration']} | " + " | ".join(f"{h['rmse_deg'][n]:.3f}"
                                                          for n in names)
                     + f" | {tau_s} | {h['mean_w']:.3f} | {'yes' if h['converged'] else 'no'} |")
    cmp_ = res["comparison"]
    o, i = cmp_["original"], cmp_["individualized"]
    lines += ["", "## Original vs individualized (paper Fig. 10)", "", cmp_["note"], "",
              "| measure | original | individualized | lower with individualized? | paper |",
              "|---|---|---|---|---|"]
    for n in names:
        lines.append(f"| RMSE {n} [deg] ([rad]) | {o['rmse_deg'][n]:.3f} "
                     f"({math.radians(o['rmse_deg'][n]):.4f}) | {i['rmse_deg'][n]:.3f} "
                     f"({math.radians(i['rmse_deg'][n]):.4f}) | "
                     f"{_lower(o['rmse_deg'][n], i['rmse_deg'][n])} | lower |")
    for n in names:
        a, b = o["mean_abs_tau_e_per_joint_nm"][n], i["mean_abs_tau_e_per_joint_nm"][n]
        lines.append(f"| mean \\|tau_e\\| {n} [Nm] | {a:.3f} | {b:.3f} | {_lower(a, b)} "
                     "| lower |")
    a, b = o["mean_abs_tau_e_nm"], i["mean_abs_tau_e_nm"]
    lines.append(f"| mean \\|tau_e\\| all joints [Nm] | {a:.3f} | {b:.3f} | {_lower(a, b)} "
                 "| lower |")
    lines.append(f"| mean w [-] | {o['mean_w']:.3f} | {i['mean_w']:.3f} | "
                 f"{_lower(o['mean_w'], i['mean_w'])} | lower |")
    pt = cmp_.get("per_trial")
    if pt:
        lines += ["", f"Trial by trial (the same {pt['trials']} trials, paired), the "
                  f"individualized model is lower in: largest joint RMSE "
                  f"{pt['max_rmse_deg']} of {pt['trials']}, mean \\|tau_e\\| "
                  f"{pt['mean_abs_tau_e_nm']} of {pt['trials']}, mean w {pt['mean_w']} of "
                  f"{pt['trials']}."]
    fr = res.get("friction")
    if fr is not None:
        te = fr["tracking_error_rad"]
        lines += ["", "## Disturbance learning (paper Figs. 5-6, Table II)", "",
                  f"Law `{fr['law']}`, {_fmt(fr['sim_time_s'], 1)} s simulated, converged: "
                  f"{'yes' if fr['converged'] else 'no'}.", "",
                  "| measure | measured | paper |", "|---|---|---|",
                  f"| mean tracking error with compensation [rad] | {te['with']:.4f} | "
                  f"{PAPER['tracking_error_with_rad']} |",
                  f"| mean tracking error without compensation [rad] | {te['without']:.4f} | "
                  f"{PAPER['tracking_error_without_rad']} |", "",
                  "Table II (a [Nm], b [Nm s/rad], c [Nm s²/rad²]); the simulated plant's "
                  "true values are the paper's converged values unless the plant file "
                  "changes them.", "",
                  "| joint | identified a, b, c | true a, b, c | paper a, b, c |",
                  "|---|---|---|---|"]
        for n, p in fr["params"].items():
            paper = PAPER["friction"].get(n)
            lines.append(
                f"| {n} | {', '.join(f'{v:.3f}' for v in p['identified'])} | "
                f"{'n/a' if p['true'] is None else ', '.join(f'{v:.3f}' for v in p['true'])}"
                f" | {'n/a' if paper is None else ', '.join(f'{v:.3f}' for v in paper)} |")
    lines += settings_markdown(res, beside)
    lines += ["", "## Figures", ""]
    for name in figures:
        lines += [f"![{name}]({name}.png)", "",
                  f"[{name}.png]({name}.png) · [{name}.pdf]({name}.pdf)", ""]
    return "\n".join(lines) + "\n"


def make_report(run_dir: str | Path, report_dir: str | Path, *,
                friction_path: str | Path | None = None, demos_path: str | Path | None = None,
                plant_path: str | Path | None = None, compare: bool = True,
                compare_trials: int = 5, progress: bool = False,
                beside: str | Path | None = None, mpc_trials: int = 2) -> dict[str, Any]:
    """Figures and ``report.md`` of an ``exo iterate`` run directory.

    Parameters
    ----------
    run_dir : path
        A run directory of ``exo iterate`` (``run.json`` and its MCAP files).
    report_dir : path
        Output folder (created); figures as ``<name>.png`` and ``<name>.pdf``.
    friction_path : path, optional
        An ``identify-friction`` file: adds Table II and the friction figures.
    demos_path : path, optional
        The demonstrations of the original ProMP, drawn behind it in Fig. 6.
    plant_path : path, optional
        Plant TOML whose friction values are the truth of Table II (default: the plant
        attached to the friction file). The comparison sessions use the plant recorded in
        ``run.json``.
    compare : bool
        Run the original and the final model on the same patient with the same seed
        (:func:`compare_models`, two closed-loop sessions). Without it, Fig. 10 compares
        the first session (original model) with the last one (the model before the final
        update), and ``report.md`` says so.
    compare_trials : int
        Trials of the patient in each comparison session (:func:`compare_models`).
    progress : bool
        Progress bars of the comparison sessions on stderr.
    beside : path, optional
        Another run's report folder, shown beside this run in the learning-settings
        section (:mod:`exocli.report_settings`).
    mpc_trials : int
        Trials of every impaired profile with the MPC on and off
        (:func:`mpc_on_off_sessions`, run with the comparison; 0: none).

    Returns
    -------
    dict
        ``iterations``, ``converged``, ``tolerance_deg``, ``rmse_deg_history``,
        ``final_max_rmse_deg``, ``updates``, ``n_trajectories``, ``comparison``
        (``original``/``individualized`` with ``rmse_deg``, ``mean_abs_tau_e_nm`` (over
        joints), ``mean_abs_tau_e_per_joint_nm``,
        ``mean_w``; ``sessions``; ``note``), ``friction`` (or None), ``score_forecast``
        {profile: ``correlation``, ``sessions``, ``ticks``}, ``mpc_on_off`` {profile:
        ``trials``, ``unsafe_on``, ``unsafe_off`` (share of score samples above 3)} and
        ``files``.

    Raises
    ------
    InputFileError
        The run directory, its ``run.json`` or one of its files is missing.
    """
    _check_trials(compare_trials)  # before any figure is written
    if not (isinstance(mpc_trials, int) and mpc_trials >= 0):
        raise ParameterError(f"mpc_trials must be a whole number >= 0, not {mpc_trials}")
    d = Path(run_dir)
    run = read_run(d)
    k = _final_index(run, d)
    window = run["parameters"].get("stop_window", 1)  # runs before --stop-window: 1
    try:
        converged = run_converged(run["history"], window)
    except ParameterError:
        raise InputFileError(f"records stop_window {window!r}, not an integer of at least "
                             "1; run 'exo iterate' again into a new directory",
                             d / "run.json") from None
    out = Path(report_dir)
    promp0, final = d / "promp_0.mcap", d / f"promp_{k}.mcap"
    first_session, last_session = run_paths(d, 1)[1], run_paths(d, k)[1]
    # every file the report reads is validated before the report folder is made
    inputs = [promp0, final, first_session, last_session, friction_path, demos_path]
    if compare:
        inputs += [(run["inputs"].get(r) or {}).get("path") for r in ("grader", "friction")]
    for p in dict.fromkeys(x for x in inputs if x is not None):
        read_mcap(p, topics=())
    other = None if beside is None else read_beside(beside)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    figures: list[str] = []

    def add(paths: list[Path]) -> None:
        files.extend(paths)
        names = [p.stem for p in paths if p.suffix == ".png"]
        figures.extend(n for n in names if n not in figures)

    add(plot_rmse_history(run, out))
    add(plot_fig6(promp0, out, demos_path))
    add(plot_fig9(promp0, final, last_session, out, k))
    labels = [("session 1 (original model)", first_session)]
    if k > 1:
        labels.append((f"session {k} (last)", last_session))
    add(plot_fig7(labels, _grader_threshold(run), out))

    if compare:
        orig, indiv = compare_models(d, out, trials=compare_trials, progress=progress)
        files += [orig, indiv]
        note = (f"Both models ran on the same patient, subject and seed, on the same "
                f"{compare_trials} new trial(s) (measures pooled over them): `{orig.name}` "
                f"(promp_0) and `{indiv.name}` (promp_{k}, the final model).")
        sessions = {"original": str(orig), "individualized": str(indiv)}
    else:
        orig, indiv = first_session, last_session
        note = (f"No comparison run (compare=False): the original is session 1 (planned with "
                f"promp_0) and the individualized one is session {k} (planned with "
                f"promp_{k - 1}, the model before the final update), not the final promp_{k}.")
        sessions = {"original": str(orig), "individualized": str(indiv)}
    def measures(summary: Mapping[str, Any]) -> dict[str, Any]:
        tau, tau_j = tau_summary(summary)
        return {"rmse_deg": dict(summary["rmse_deg"]), "mean_abs_tau_e_nm": tau,
                "mean_abs_tau_e_per_joint_nm": tau_j, "mean_w": float(summary["mean_w"])}

    so, si = session_summary(orig), session_summary(indiv)
    comparison = {"original": measures(so), "individualized": measures(si),
                  "per_trial": per_trial_lower(so, si), "sessions": sessions, "note": note}
    add(plot_fig10(comparison["original"], comparison["individualized"],
                   ("original (promp_0)", f"individualized (promp_{k if compare else k - 1})"),
                   out))

    # issue #23's closed-loop goals over the run's sessions (exocli.closed_loop_metrics)
    goals = closed_loop_metrics.run_goals(
        [run_paths(d, i)[1] for i in range(1, k + 1)],
        (run["inputs"].get("plant") or {}).get("path"))
    if goals:
        add(save_figure(closed_loop_metrics.goals_figure(goals), out, "closed_loop_goals"))

    # goal 4: the MPC's forecast over the run's sessions (its patient) and the on/off
    # sessions (every impaired profile), and the on/off table
    own = _run_patient(run)
    by_profile: dict[str, list[Path]] = {own: [run_paths(d, i)[1] for i in range(1, k + 1)]}
    onoff: list[closed_loop_metrics.MPCOnOff] = []
    if compare and mpc_trials > 0:
        pairs = mpc_on_off_sessions(d, out, trials=mpc_trials, progress=progress)
        for name, (on, off) in pairs.items():
            files += [on, off]
            by_profile.setdefault(name, []).append(on)
            onoff.append(closed_loop_metrics.MPCOnOff(
                name, mpc_trials, closed_loop_metrics.unsafe_fraction(on),
                closed_loop_metrics.unsafe_fraction(off)))
        origin = (f"Forecast: the run's {k} session(s) ({own}) and, for every impaired "
                  f"profile, {mpc_trials} new trial(s) of the final model (promp_{k}) with "
                  "the MPC on (`mpc_on_<profile>.mcap`); the same trials with the MPC off "
                  "are `mpc_off_<profile>.mcap` (same patient seed, subject and sensor "
                  "noise).")
    else:
        origin = (f"Forecast: the run's {k} session(s) ({own}); no MPC on/off sessions "
                  "were run (no comparison sessions).")
    quality = [q for q in (closed_loop_metrics.forecast_quality(p, v)
                           for p, v in by_profile.items()) if q is not None]
    if quality:
        add(save_figure(closed_loop_metrics.forecast_figure(quality), out, "score_forecast"))
    forecast_md = closed_loop_metrics.forecast_markdown(quality, onoff, origin)

    friction = None
    if friction_path is not None:
        from exocli.figures import plot_friction

        friction = friction_table(friction_path, plant_path)
        add(plot_friction(friction_path, out))

    loaded = pipeline.load_promp(final)
    hist = [dict(h["rmse_deg"]) for h in run["history"]]
    res: dict[str, Any] = {
        "run_dir": str(d), "iterations": k, "converged": converged,
        "tolerance_deg": float(run["parameters"]["tolerance_deg"]), "rmse_deg_history": hist,
        "final_max_rmse_deg": float(max(hist[-1].values())), "updates": loaded.updates,
        "n_trajectories": float(loaded.model.n_trajectories), "comparison": comparison,
        "friction": friction, "settings": learning_settings(run)}
    if other is not None:
        add(plot_settings_rmse(res, other, out))
    md = out / "report.md"
    tmp = md.with_name(md.name + ".partial")
    tmp.write_text(_markdown(res, run, figures, other)
                   + "\n".join(["", *closed_loop_metrics.goals_markdown(goals),
                                *forecast_md]))
    os.replace(tmp, md)
    files.append(md)
    res["patient"] = own
    res["score_forecast"] = {q.profile: {"correlation": q.correlation, "sessions": q.sessions,
                                         "ticks": int(q.predicted.size)} for q in quality}
    res["mpc_on_off"] = {o.profile: {"trials": o.trials, "unsafe_on": o.on, "unsafe_off": o.off}
                         for o in onoff}
    res["seed"] = int(run["parameters"]["seed"])
    res["subject"] = int(run["parameters"]["subject"])
    js = out / "report.json"
    res["files"] = [str(p) for p in (*files, js)]
    tmp = js.with_name(js.name + ".partial")
    tmp.write_text(json.dumps(res, indent=1, default=float) + "\n")
    os.replace(tmp, js)
    return res


def _trials_cell(pt: Mapping[str, Any] | None) -> str:
    if not pt:
        return "n/a"
    n = pt["trials"]
    return ", ".join(f"{pt[k]}/{n}" for k in ("max_rmse_deg", "mean_abs_tau_e_nm", "mean_w"))


def profiles_summary(report_dirs: Sequence[str | Path]) -> str:
    """A markdown table over several reports (patient profiles, and seeds of each).

    Parameters
    ----------
    report_dirs : sequence of path
        Output folders of :func:`make_report` (each holds ``report.json``).

    Returns
    -------
    str
        One row per report: patient, seed, iterations, converged, final max RMSE, and the
        Fig. 10 measures original -> individualized (largest joint RMSE, mean |tau_e|,
        mean w) with whether the individualized model is lower on each, and in how many of
        the paired trials it is. When a patient has reports of several seeds (``make
        robustness``), a second table counts per patient the seeds in which the
        individualized model is lower on each measure and on all three.

    Raises
    ------
    InputFileError
        A folder has no readable ``report.json``.
    """
    rows = ["| patient | seed | iterations | converged | final max RMSE [deg] | Fig. 10 max "
            "RMSE [deg] | Fig. 10 mean \\|tau_e\\| [Nm] | Fig. 10 mean w | lower on all three | "
            "trials lower (RMSE, tau_e, w) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    tally: dict[str, list[list[bool]]] = {}
    for d in report_dirs:
        path = Path(d) / "report.json"
        try:
            res = json.loads(path.read_text())
            orig, ind = res["comparison"]["original"], res["comparison"]["individualized"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputFileError(f"not a report of exo report ({e}); run exo report on the "
                                 "run directory first", path) from None
        pairs = [(max(orig["rmse_deg"].values()), max(ind["rmse_deg"].values())),
                 (orig["mean_abs_tau_e_nm"], ind["mean_abs_tau_e_nm"]),
                 (orig["mean_w"], ind["mean_w"])]
        lower = [b < a for a, b in pairs]
        cells = [f"{a:.2f} -> {b:.2f} ({'lower' if low else 'not lower'})"
                 for (a, b), low in zip(pairs, lower, strict=True)]
        patient = str(res.get("patient", Path(d).name))
        tally.setdefault(patient, []).append(lower)
        seed = res.get("seed")  # reports of earlier versions: not recorded
        rows.append(f"| {patient} | {'n/a' if seed is None else seed} | {res['iterations']} | "
                    f"{'yes' if res['converged'] else 'no'} | {res['final_max_rmse_deg']:.2f} | "
                    + " | ".join(cells)
                    + f" | {'yes' if all(lower) else 'no'} | "
                    + _trials_cell(res["comparison"].get("per_trial")) + " |")
    text = "\n".join(rows) + "\n"
    if any(len(v) > 1 for v in tally.values()):
        rows = ["| patient | seeds | max RMSE lower | mean \\|tau_e\\| lower | mean w lower | "
                "lower on all three |", "|---|---|---|---|---|---|"]
        for patient, runs in tally.items():
            k = len(runs)
            counts = [sum(r[i] for r in runs) for i in range(3)] + [sum(all(r) for r in runs)]
            rows.append(f"| {patient} | {k} | " + " | ".join(f"{c}/{k}" for c in counts) + " |")
        text += "\n" + "\n".join(rows) + "\n"
    return text


if __name__ == "__main__":  # python -m exocli.report SUMMARY.md REPORT_DIR...
    import sys

    if len(sys.argv) < 3:
        sys.exit("usage: python -m exocli.report SUMMARY.md REPORT_DIR...")
    try:
        text = profiles_summary(sys.argv[2:])
    except InputFileError as err:
        sys.exit(f"exo: error: {err}")
    target = Path(sys.argv[1])
    part = target.with_name(target.name + ".partial")
    part.write_text(text)
    os.replace(part, target)
    sys.stdout.write(text)
