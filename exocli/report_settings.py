"""``exo report``'s learning-settings section: what a run learned from, beside another run.

:func:`learning_settings` collects, for one ``exo iterate`` run, the settings that decide
how it individualizes: the preset (``exo iterate --preset``), the update weight, the
forgetting factor, the stop window, the band width, the initial ProMP's demonstration
count, and the grader's training people and calibration split (``exo train-grader
--split``). :func:`settings_markdown` writes them as a table, and, when the report of a
second run is given (``exo report --beside REPORT_DIR``, e.g. the paper's setting of ``make
reproduce-paper`` beside the default), both runs side by side: iterations, the max-RMSE
history and the Fig. 10 measures; :func:`plot_settings_rmse` draws both max-RMSE
histories in one figure.

The paper's update adds each session as one more demonstration to the ``n_0`` initial
ones: the mean moves ``w / (n_0 + k w)`` of the remaining gap at update ``k``
(:func:`gap_closed`), so a run from 7 demonstrations moves 1/8 of the gap at its first
update and a run from 21 moves 1/22.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from exocli.errors import InputFileError
from exocli.figures import new_figure, save_figure
from exocli.mcapio import read_mcap


def gap_closed(n0: float, k: int, weight: float = 1.0, forgetting: float = 1.0) -> float:
    """Fraction of the initial mean-to-patient gap closed after ``k`` updates.

    The recursion of :func:`exocli.promp.updates_needed` with a fixed target: ``n_j =
    lambda n_{j-1} + w``, each update moves ``w / n_j`` of the remaining gap.

    Parameters
    ----------
    n0 : float
        Demonstrations of the initial ProMP (> 0).
    k : int
        Updates (>= 0).
    weight, forgetting : float
        As in :func:`exocli.promp.update_promp`.

    Returns
    -------
    float
        In [0, 1).
    """
    n, rest = float(n0), 1.0
    for _ in range(int(k)):
        n = forgetting * n + weight
        rest *= 1.0 - weight / n
    return 1.0 - rest


def _grader_split(run: Mapping[str, Any]) -> dict[str, Any]:
    info = run["inputs"].get("grader") or {}
    if not info:
        return {"grader": "none"}
    try:
        f = read_mcap(info["path"], topics=())
        meta = json.loads(f.metadata["exo.model.grader"]["meta"])
    except (OSError, KeyError, ValueError, InputFileError):
        return {"grader": info.get("path"), "split": None}
    cfg = meta.get("config", {})
    return {"grader": info.get("path"), "split": meta.get("split"),
            "state_weight": cfg.get("state_weight"), "torque_weight": cfg.get("torque_weight")}


def learning_settings(run: Mapping[str, Any]) -> dict[str, Any]:
    """The learning settings of a run (``run.json`` and its grader file).

    Returns
    -------
    dict
        ``preset`` (None for runs before ``--preset``), ``initial_demos``, ``weight``,
        ``forgetting``, ``stop_window``, ``band_width``, ``timing`` and ``grader``
        (:func:`_grader_split`: path, ``split``, score weights).
    """
    par = run["parameters"]
    return {"preset": run.get("preset"), "initial_demos": run.get("initial_demos"),
            "weight": par.get("weight"), "forgetting": par.get("forgetting"),
            "stop_window": par.get("stop_window", 1), "band_width": par.get("band_width"),
            "timing": par.get("timing"), "grader": _grader_split(run)}


def read_beside(report_dir: str | Path) -> dict[str, Any]:
    """The ``report.json`` of another report folder, to be shown beside this run.

    Raises
    ------
    InputFileError
        The folder has no readable ``report.json`` or it has no settings record.
    """
    path = Path(report_dir) / "report.json"
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError):
        raise InputFileError("is missing or not JSON; give the folder of an 'exo report' "
                             "of this version", path) from None
    if not isinstance(res, dict) or "settings" not in res or "comparison" not in res:
        raise InputFileError("has no learning settings; make that report again with this "
                             "version of exo report", path)
    return res


def _grader_cell(g: Mapping[str, Any]) -> str:
    sp = g.get("split")
    if g.get("grader") == "none":
        return "none"
    if not sp:
        return "split not recorded"
    per = sp.get("calibration_exceedance") or {}
    exc = ("; above the threshold " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in per.items())
           if per else "")
    return (f"{len(sp['train_subjects'])} training subjects, calibrated on "
            f"{'held-out ' if sp.get('by') == 'subjects' else 'the same '}"
            f"{', '.join(sp['calibration_subjects'])}{exc}; score weights state "
            f"{g.get('state_weight')}, torque {g.get('torque_weight')}")


def _rows(s: Mapping[str, Any]) -> list[tuple[str, str]]:
    n0 = s.get("initial_demos")
    return [("preset", str(s.get("preset") or "none recorded")),
            ("initial demonstrations n_0", str(n0) if n0 else "not recorded"),
            ("update weight w / forgetting", f"{s['weight']:g} / {s['forgetting']:g}"),
            ("stop rule", "the first session below the tolerance" if s["stop_window"] == 1
             else f"{s['stop_window']} sessions in a row below the tolerance"),
            ("band width / timing", f"{s['band_width']} / {s['timing']}"),
            ("grader", _grader_cell(s["grader"]))]


def _history_cell(hist: Sequence[Mapping[str, float]]) -> str:
    return ", ".join(f"{max(h.values()):.2f}" for h in hist)


def _gap_cell(r: Mapping[str, Any]) -> str:
    s = r["settings"]
    n0 = s.get("initial_demos")
    if not n0:
        return "n/a"
    gap = gap_closed(n0, int(r["iterations"]), s["weight"], s["forgetting"])
    return f"{100 * gap:.0f} % ({s['weight']:g} / {s['forgetting'] * n0 + s['weight']:g})"


def _fig10(res: Mapping[str, Any]) -> tuple[float, float, float, float, float, float]:
    o, i = res["comparison"]["original"], res["comparison"]["individualized"]
    return (max(o["rmse_deg"].values()), max(i["rmse_deg"].values()),
            o["mean_abs_tau_e_nm"], i["mean_abs_tau_e_nm"], o["mean_w"], i["mean_w"])


def settings_markdown(res: Mapping[str, Any], beside: Mapping[str, Any] | None) -> list[str]:
    """The report's "Learning settings" section (markdown lines).

    Parameters
    ----------
    res : dict
        This run's report result (``settings``, ``iterations``, ``converged``,
        ``rmse_deg_history``, ``comparison``).
    beside : dict, optional
        Another run's ``report.json`` (:func:`read_beside`), shown in a second column.
    """
    runs = [("this run", res)] + ([(f"`{beside.get('run_dir')}`", beside)] if beside else [])
    lines = ["", "## Learning settings", "",
             "| | " + " | ".join(name for name, _ in runs) + " |",
             "|---" * (len(runs) + 1) + "|"]
    cols = [_rows(r["settings"]) for _, r in runs]
    for i, (label, _) in enumerate(cols[0]):
        lines.append(f"| {label} | " + " | ".join(c[i][1] for c in cols) + " |")
    lines.append("| iterations (converged) | " + " | ".join(
        f"{r['iterations']} ({'yes' if r['converged'] else 'no'})" for _, r in runs) + " |")
    lines.append("| gap to a fixed patient closed by the updates (first update) | "
                 + " | ".join(_gap_cell(r) for _, r in runs) + " |")
    labels = ["Fig. 10 largest joint RMSE [deg], original -> individualized",
              "Fig. 10 mean \\|tau_e\\| [Nm]", "Fig. 10 mean w"]
    figs = [_fig10(r) for _, r in runs]
    for m, label in enumerate(labels):
        lines.append(f"| {label} | " + " | ".join(
            f"{f[2 * m]:.3f} -> {f[2 * m + 1]:.3f}" for f in figs) + " |")
    lines += ["", "Largest joint RMSE per session [deg]:", ""]
    lines += [f"- {name}: {_history_cell(r['rmse_deg_history'])}" for name, r in runs]
    return lines


def plot_settings_rmse(res: Mapping[str, Any], beside: Mapping[str, Any],
                       out_dir: Path) -> list[Path]:
    """``settings_rmse``: both runs' largest joint RMSE per session, with the tolerance."""
    fig, ax = new_figure(figsize=(8, 4), layout="constrained")
    for j, (name, r) in enumerate((("this run", res), (str(beside.get("run_dir")), beside))):
        h = [max(x.values()) for x in r["rmse_deg_history"]]
        preset = r["settings"].get("preset")
        ax.plot(range(1, len(h) + 1), h, marker="o", ms=3, color=f"C{j}",
                label=f"{name} (preset {preset})" if preset else name)
    tol = float(res.get("tolerance_deg", 2.0))
    ax.axhline(tol, color="k", ls="--", lw=1, label=f"tolerance {tol:g} deg")
    ax.set_xlabel("session")
    ax.set_ylabel("largest joint RMSE [deg]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title("Learning settings side by side")
    return save_figure(fig, out_dir, "settings_rmse")
