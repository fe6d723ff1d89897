"""Figures of the paper's results, drawn from exo's MCAP files (matplotlib, PNG and PDF).

Every function reads the files a stage wrote (never in-memory results), so a figure can
be re-drawn from any run directory. The ``*_figure`` / ``*_figures`` functions return
:class:`matplotlib.figure.Figure` objects (to show, adjust or save as you like); the
``plot_*`` functions write them as ``<name>.png`` and ``<name>.pdf``.

The figures are made without :mod:`matplotlib.pyplot` and without choosing a backend
(``matplotlib.use`` is never called), so importing exo leaves a program's matplotlib
set-up alone; a :class:`~matplotlib.figure.Figure` saves itself with any backend.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from matplotlib.figure import Figure

from exocli.friction import friction_curve
from exocli.mcapio import McapFile, read_mcap


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float],
               layout: Literal["constrained", "compressed", "tight"] | None = "constrained",
               **subplots: Any) -> tuple[Figure, Any]:
    """A figure and its axes, like ``pyplot.subplots`` but not registered with pyplot.

    Parameters
    ----------
    nrows, ncols : int
    figsize : (float, float)
        Inches.
    layout : str
        Matplotlib layout engine.
    **subplots
        Passed to :meth:`matplotlib.figure.Figure.subplots` (``sharex``, ``squeeze``...).

    Returns
    -------
    (Figure, axes)
    """
    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_figure(fig: Figure, out_dir: Path, name: str) -> list[Path]:
    """Write ``fig`` as ``<name>.png`` and ``<name>.pdf`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        p = out_dir / f"{name}.{ext}"
        fig.savefig(p, dpi=130)
        paths.append(p)
    return paths


def plant_friction(data: Mapping[str, Any], names: Sequence[str]) -> np.ndarray | None:
    """(a, b, c) per joint, shape (n, 3), from a parsed plant TOML (None if one is missing)."""
    table = {j["name"]: j.get("friction") for j in data.get("joint", [])}
    if not all(table.get(n) for n in names):
        return None
    return np.array([table[n] for n in names], dtype=float)


def attached_friction(f: McapFile, names: Sequence[str]) -> np.ndarray | None:
    """True (a, b, c) per joint from the attached plant.toml, when the file is simulated."""
    att = f.attachments.get("plant.toml")
    if att is None:
        return None
    return plant_friction(tomllib.loads(att.data.decode()), names)


def plot_friction(path: str | Path, out_dir: str | Path) -> list[Path]:
    """:func:`friction_figures` written into ``out_dir`` (PNG and PDF each)."""
    paths: list[Path] = []
    for name, fig in friction_figures(path).items():
        paths += save_figure(fig, Path(out_dir), name)
    return paths


def friction_figures(path: str | Path) -> dict[str, Figure]:
    """Disturbance-learning figures of an ``identify-friction`` file, by name.

    ``friction_convergence``: the estimates (a, b, c) per joint over simulated time, with
    the plant's true values when known (paper Table II); ``friction_curves``: identified
    vs true curve ``F(v)`` over the velocities the reference visits; ``friction_tracking``:
    tracking error per joint with and without the learned compensation (Figs. 5-6).
    """
    from exocli.pipeline import load_friction

    f = read_mcap(path)
    model = load_friction(path)
    names = tuple(model.names)
    truth = attached_friction(f, names)
    est = f.messages.get("/friction/estimate", [])
    t = np.array([m["t"] for _, m in est])
    psi = np.array([[m["a"], m["b"], m["c"]] for _, m in est])  # (H, 3, n)
    figs: dict[str, Figure] = {}

    fig, axes = new_figure(3, len(names), figsize=(4 * len(names), 7), sharex=True,
                             squeeze=False, layout="constrained")
    for j, name in enumerate(names):
        for k, label in enumerate(("a [Nm]", "b [Nm s/rad]", "c [Nm s²/rad²]")):
            ax = axes[k, j]
            ax.plot(t, psi[:, k, j], color="C0", label="estimate")
            if truth is not None:
                ax.axhline(truth[j, k], color="k", ls="--", lw=1, label="true")
            ax.set_ylabel(label)
            if k == 0:
                ax.set_title(f"{name}")
            if k == 2:
                ax.set_xlabel("simulated time [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle("Disturbance learning (eq. 15): friction estimates")
    figs["friction_convergence"] = fig

    import json

    meta = json.loads(f.metadata["exo.model.friction"]["meta"])
    vr = np.array(meta.get("velocity_range", [[-1.0, 1.0]] * len(names)))
    fig, axes = new_figure(1, len(names), figsize=(4 * len(names), 3.2), squeeze=False,
                             layout="constrained")
    for j, name in enumerate(names):
        ax = axes[0, j]
        v = np.linspace(vr[j, 0], vr[j, 1], 201)
        fh = friction_curve(np.repeat(v[:, None], len(names), 1), model.params, model.eps)
        ax.plot(v, fh[:, j], color="C0", label="identified")
        if truth is not None:
            ft = friction_curve(np.repeat(v[:, None], len(names), 1), truth, model.eps)
            ax.plot(v, ft[:, j], "k--", lw=1, label="true")
        ax.set_title(name)
        ax.set_xlabel("joint velocity [rad/s]")
        ax.set_ylabel("F(v) [Nm]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Friction curve F(v) = (a + b|v| + c v²) sgn(v) over the visited velocities")
    figs["friction_curves"] = fig

    trk = f.messages.get("/friction/tracking", [])
    fig, axes = new_figure(len(names), 1, figsize=(8, 2.3 * len(names)), sharex=True,
                             squeeze=False, layout="constrained")
    for run, color in (("without", "C0"), ("with", "C3")):
        rows = [m for _, m in trk if m["run"] == run]
        tt = np.array([m["t"] for m in rows])
        err = np.array([m["error"] for m in rows])
        for j in range(len(names)):
            mae = np.mean(np.abs(err[:, j]))
            axes[j, 0].plot(tt, err[:, j], color=color,
                            ls="-" if run == "with" else "--",
                            label=f"{run} compensation (mean |e| {mae:.4f} rad)")
    for j, name in enumerate(names):
        axes[j, 0].set_ylabel(f"{name} error [rad]")
        axes[j, 0].axhline(0, color="k", lw=0.5)
        axes[j, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Tracking the ProMP mean with and without friction compensation (Figs. 5-6)")
    figs["friction_tracking"] = fig
    return figs


def plot_promp(path: str | Path, out_dir: str | Path, demos_path: str | Path | None = None,
               subject: str | None = None) -> list[Path]:
    """:func:`promp_figure` written into ``out_dir`` as ``promp_fig6`` (PNG and PDF)."""
    return save_figure(promp_figure(path, demos_path, subject), Path(out_dir), "promp_fig6")


def promp_figure(path: str | Path, demos_path: str | Path | None = None,
                 subject: str | None = None) -> Figure:
    """Paper Fig. 6: the ProMP mean ± std of every joint.

    With ``demos_path`` the demonstrations of its fit (those of ``subject`` if
    given) are drawn behind it, each phase-normalised to the model's mean duration.
    """
    from exocli.demos import load_demonstrations, select_subject

    f = read_mcap(path, topics=("/promp/band",))
    band = [m for _, m in f.messages.get("/promp/band", [])]
    names = band[0]["name"]
    t = np.array([m["t"] for m in band])
    mean = np.array([m["mean_position"] for m in band])
    std = np.array([m["std_position"] for m in band])
    lower = np.array([m["lower_position"] for m in band])  # the safe band (its own width)
    upper = np.array([m["upper_position"] for m in band])
    k = float(band[0]["k"])
    fig, axes = new_figure(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True,
                             squeeze=False, layout="constrained")
    if demos_path is not None:
        for d in select_subject(load_demonstrations(demos_path), subject, demos_path):
            tt = d.t / d.duration * t[-1]
            for j in range(len(names)):
                axes[j, 0].plot(tt, np.rad2deg(d.q[:, j]), color="0.6", lw=0.6, alpha=0.7)
    for j, name in enumerate(names):
        ax = axes[j, 0]
        m, sd = np.rad2deg(mean[:, j]), np.rad2deg(std[:, j])
        ax.fill_between(t, m - sd, m + sd, color="0.75", alpha=0.8, label="± 1 std")
        ax.plot(t, np.rad2deg(lower[:, j]), "k:", lw=0.8,
                label=f"safe band (± {k:g} std; the MPC's bounds)")
        ax.plot(t, np.rad2deg(upper[:, j]), "k:", lw=0.8)
        ax.plot(t, m, "k-", lw=1.6, label="mean")
        ax.set_ylabel(f"{name} [deg]")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time on the mean duration [s]")
    fig.suptitle("ProMP of the demonstrations: mean ± std per joint (paper Fig. 6)")
    return fig
