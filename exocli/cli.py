"""The ``exo`` command line: parses options and calls :mod:`exocli.pipeline`.

Every user-fixable problem is an :class:`~exocli.errors.ExoError`; it is printed as one
line ``exo: error: <file>: <problem>`` on stderr and the command exits with code 2,
without a traceback and without leaving an output file.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from exocli import __version__
from exocli.errors import ExoError

app = typer.Typer(
    name="exo",
    help="Safe and individualized motion planning for upper-limb exoskeletons "
         "(Chen et al., ICRA 2024). Each subcommand reads and writes MCAP files.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])

EXIT_USER_ERROR = 2


def _handle_errors(fn: F) -> F:
    """Turn an ExoError into one line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except ExoError as e:
            typer.echo(f"exo: error: {e}", err=True)
            raise typer.Exit(EXIT_USER_ERROR) from None
        except KeyboardInterrupt:
            typer.echo("exo: interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"exo {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """exo: staged filters exchanging MCAP files."""


Output = Annotated[Path, typer.Option("-o", "--output", help="Output MCAP file.",
                                      dir_okay=False)]
PlantOpt = Annotated[Path | None, typer.Option(
    "--plant", help="Plant parameter TOML file (default: the packaged one).")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]
SecretOpt = Annotated[Path | None, typer.Option(
    "--secret-file", help="Shared secret of the planner service (default: the "
                          "EXO_PLANNER_SECRET variable; none: unauthenticated loopback).")]
TimingOpt = Annotated[str, typer.Option(
    "--timing", metavar="[patient|average|plan]",
    help="How a session's motion is timed for the update: 'patient' (default: estimate the "
         "patient's duration and re-time the model to it), 'average' (the estimated "
         "duration enters the model's as one more trajectory's, weighted as the shape; "
         "the paper preset's) or 'plan' (cut at and given the duration the session was "
         "planned with).")]
BandWidthOpt = Annotated[str, typer.Option(
    "--band-width", metavar="[fitted|updated]",
    help="Width of the updated model's safe band (the MPC's bounds): 'fitted' (default: the "
         "band moves with the individualized mean and keeps the input model's width, for a "
         "fitted model the demonstrations' spread) or 'updated' (it follows the updated "
         "covariance).")]


StartTimeOpt = Annotated[str | None, typer.Option(
    "--start-time", help="Log time of the file's start: an ISO-8601 date-time "
                         "(2026-03-02T09:30:00+01:00; UTC without an offset) or 'now'. "
                         "Default: the file starts at 0, and the same seed gives the same "
                         "file.")]
LiveOpt = Annotated[bool, typer.Option(
    "--live", help="Also serve the running session to Foxglove over WebSocket "
                   "(docs/foxglove.md); the file is the same.")]
HostOpt = Annotated[str, typer.Option(
    "--host", help="Address the --live server binds (loopback by default; 0.0.0.0: every "
                   "interface).")]
PortOpt = Annotated[int, typer.Option(
    "--port", help="TCP port of the --live server (0: a free one, printed).")]
RealtimeOpt = Annotated[bool, typer.Option(
    "--realtime", help="With --live: pace the simulation to the wall clock.")]


def _live_options(live: bool, host: str, port: int, realtime: bool) -> Any:
    if not live:
        if realtime:
            from exocli.errors import ParameterError

            raise ParameterError("--realtime needs --live")
        return None
    from exocli.live import LiveOptions

    return LiveOptions(host=host, port=port, realtime=realtime)


@app.command("record")
@_handle_errors
def record_cmd(
    output: Output,
    subjects: Annotated[int, typer.Option(help="Number of healthy subjects.")] = 3,
    repetitions: Annotated[int, typer.Option(help="Demonstrations per subject.")] = 7,
    task: Annotated[str, typer.Option(
        help="What the subjects perform: a built-in task (drink, reach) or a file to take "
             "the task from: demonstrations (exo record, import-csv, import-mcap; their "
             "mean movement) or a ProMP (fit-promp).")] = "drink",
    seed: Annotated[int, typer.Option(help="Random seed (subjects, variation, noise).")] = 0,
    plant: PlantOpt = None,
    log_rate: Annotated[float, typer.Option(
        "--log-rate", help="Logging rate, Hz (physics always runs at 1 kHz).")] = 100.0,
    wearer: Annotated[str, typer.Option(
        help="Wearer profile: healthy, or an impaired profile name or TOML file "
             "(damped-elbow, weak-shoulder, spastic-elbow, spasm).")] = "healthy",
    first_repetition: Annotated[int, typer.Option(
        help="Index of the first repetition (new trials of the same subjects).")] = 0,
    workers: Annotated[int | None, typer.Option(
        help="Worker processes simulating demonstrations side by side (default: the "
             "cores, at most 2); the file is the same for any number.")] = None,
    start_time: StartTimeOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Simulate healthy demonstrations in PyBullet (transparent mode) into one MCAP."""
    from exocli.pipeline import record_demonstrations

    res = record_demonstrations(output, subjects=subjects, repetitions=repetitions, task=task,
                                seed=seed, plant_path=plant, log_rate_hz=log_rate,
                                wearer=wearer, first_repetition=first_repetition,
                                progress=not quiet, workers=workers, start_time=start_time)
    typer.echo(f"wrote {res.output} ({res.summary['demos']} demonstrations, "
               f"{res.messages} messages)", err=True)


@app.command("import-csv")
@_handle_errors
def import_csv_cmd(
    files: Annotated[list[Path], typer.Argument(help="CSV logs, one per demonstration.")],
    output: Output,
    units: Annotated[str | None, typer.Option(
        help="Units of the angle columns: deg or rad (default: the preset's, exo: deg, "
             "corc: rad).")] = None,
    joints: Annotated[str | None, typer.Option(
        help="Required joints, comma-separated (default: the q_ columns of the first file), "
             "or NAME=KEY pairs.")] = None,
    task: Annotated[str, typer.Option(help="Task name to record.")] = "unknown",
    subject: Annotated[str | None, typer.Option(
        help="Subject id for every file (default: each file's name).")] = None,
    preset: Annotated[str, typer.Option(
        help="Column layout: exo (time, q_<joint>, ...) or corc (CORC LogHelper: time, "
             "JointPositions_1..n, rad). Options below override it.")] = "exo",
    time_column: Annotated[str | None, typer.Option(help="Name of the time column.")] = None,
    time_unit: Annotated[str | None, typer.Option(help="Unit of the time column: s or ms.")
                         ] = None,
    position: Annotated[str | None, typer.Option(
        help="Angle columns, {joint} for the joint key (q_{joint}).")] = None,
    velocity: Annotated[str | None, typer.Option(
        help="Velocity columns (qd_{joint}); default: differentiated if absent.")] = None,
    interaction_torque: Annotated[str | None, typer.Option(
        help="Interaction torque estimate columns, Nm (tau_{joint}).")] = None,
    sea_torque: Annotated[str | None, typer.Option(
        help="SEA / motor output torque columns, Nm (tau_sea_{joint}).")] = None,
) -> None:
    """Import real joint logs (one CSV per demonstration) into one MCAP.

    --joints J1=1,J2=2,J4=3 maps exo joints to the log's joint keys (the {joint} of the
    column patterns); plain names (J1,J2) are the required joints, in order.
    """
    from exocli.csvlog import column_map, parse_joint_map
    from exocli.pipeline import import_csv

    pairs = parse_joint_map(joints)
    keyed = pairs is not None and any("=" in j for j in (joints or "").split(","))
    names = [n for n, _ in pairs] if pairs and not keyed else None
    cmap = column_map(preset, time=time_column, time_unit=time_unit, angle_unit=units,
                      position=position, velocity=velocity, interaction=interaction_torque,
                      sea=sea_torque, joints=pairs if keyed else None)
    res = import_csv(files, output, units=cmap.angle_unit, joints=names, task=task,
                     subject=subject, columns=cmap)
    typer.echo(f"wrote {res.output} ({res.summary['demos']} demonstrations, joints "
               f"{','.join(res.summary['joints'])})", err=True)


@app.command("import-mcap")
@_handle_errors
def import_mcap_cmd(
    files: Annotated[list[Path], typer.Argument(
        help="ROS 2 bags (.mcap, sensor_msgs/msg/JointState), one per demonstration.")],
    output: Output,
    joint_topic: Annotated[str, typer.Option(help="JointState topic of the joint samples.")
                           ] = "/joint_states",
    joints: Annotated[str | None, typer.Option(
        help="exo joints and their ROS names, J1=shoulder_flex,J2=...; plain names are "
             "both (default: the joints of the first message).")] = None,
    interaction_topic: Annotated[str | None, typer.Option(
        help="JointState topic whose effort is the interaction torque estimate, Nm.")] = None,
    sea_topic: Annotated[str | None, typer.Option(
        help="JointState topic whose effort is the SEA / motor torque, Nm (may be the "
             "joint topic).")] = None,
    task: Annotated[str, typer.Option(help="Task name to record.")] = "unknown",
    subject: Annotated[str | None, typer.Option(
        help="Subject id for every bag (default: each file's name).")] = None,
) -> None:
    """Import ROS 2 bags (MCAP, no ROS install needed) into one demonstration MCAP."""
    from exocli.csvlog import parse_joint_map
    from exocli.pipeline import import_mcap
    from exocli.rosbag import bag_map

    bm = bag_map(joint_topic, parse_joint_map(joints), interaction_topic, sea_topic)
    res = import_mcap(files, output, bag_map=bm, task=task, subject=subject)
    typer.echo(f"wrote {res.output} ({res.summary['demos']} demonstrations, joints "
               f"{','.join(res.summary['joints'])})", err=True)


@app.command("fit-promp")
@_handle_errors
def fit_promp_cmd(
    demos: Annotated[Path, typer.Argument(help="Demonstrations (exo record / import-csv).")],
    output: Output,
    bases: Annotated[int, typer.Option("--bases", help="Gaussian bases per joint.")] = 20,
    band_k: Annotated[float, typer.Option(
        "--band-k", help="Safe band half-width, in standard deviations.")] = 2.0,
    plot: Annotated[Path | None, typer.Option(
        help="Also draw the figure (Fig. 6, PNG and PDF) into this folder.")] = None,
    subject: Annotated[str | None, typer.Option(
        help="Fit only this subject's demonstrations (a name in the file, e.g. S1).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON summary.")] = False,
    time_scale: Annotated[float | None, typer.Option(
        "--time-scale", help="Slow the fitted movement this many times (2: twice as long; "
                             "for demonstrations too fast for the plant).")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", help="Mean duration of the fitted movement, s (instead of "
                           "--time-scale).")] = None,
    n_demos: Annotated[int | None, typer.Option(
        "--demos", help="Fit only this many demonstrations, spread over the subjects "
                        "(7: the paper's initial ProMP).")] = None,
) -> None:
    """Fit the ProMP (eqs. 3-7, EM) to demonstrations: model + mean and band channels."""
    from exocli.pipeline import fit_promp_stage

    res = fit_promp_stage(demos, output, n_bases=bases, band_k=band_k, subject=subject,
                          time_scale=time_scale, duration_s=duration, n_demos=n_demos)
    if plot is not None:
        from exocli.figures import plot_promp

        for p in plot_promp(output, plot, demos, subject=subject):
            typer.echo(f"wrote {p}", err=True)
    if as_json:
        _print_json({"output": str(res.output), **res.summary})
    else:
        s = res.summary
        typer.echo(f"wrote {res.output}: ProMP of {s['demos']} demonstrations, joints "
                   f"{','.join(s['joints'])}, duration {s['duration_mean_s']:.2f} +- "
                   f"{s['duration_std_s']:.2f} s, EM {s['em_iterations']} iterations", err=True)


@app.command("update-promp")
@_handle_errors
def update_promp_cmd(
    promp: Annotated[Path, typer.Argument(help="The ProMP the session was planned with.")],
    session: Annotated[Path, typer.Argument(help="A session (or recording) of the patient.")],
    output: Output,
    weight: Annotated[float, typer.Option(
        help="Weight of the session's trajectory relative to one demonstration.")] = 1.0,
    forgetting: Annotated[float, typer.Option(
        help="Factor in (0, 1] applied to the weight of everything seen before (1: the "
             "paper's refit on all trajectories; 0.8: iterate's default preset).")] = 0.8,
    tolerance_deg: Annotated[float, typer.Option(
        "--tolerance-deg", help="Convergence tolerance on every joint's RMSE, deg.")] = 2.0,
    timing: TimingOpt = "patient",
    band_width: BandWidthOpt = "fitted",
    as_json: Annotated[bool, typer.Option(
        "--json", help="Print the RMSE, the model's duration and the time scales as JSON.")
                       ] = False,
) -> None:
    """Individualize the ProMP with a session's actual motion; print planned-vs-actual RMSE."""
    from exocli.pipeline import update_promp_stage

    res = update_promp_stage(promp, session, output, weight=weight, forgetting=forgetting,
                             tolerance_deg=tolerance_deg, timing=timing,
                             band_width=band_width)
    if as_json:
        _print_json({k: res[k] for k in ("rmse_deg", "max_rmse_deg", "converged",
                                          "tolerance_deg", "model_duration_s", "time_scale")})
    else:
        per = ", ".join(f"{j} {v:.2f}" for j, v in res["rmse_deg"].items())
        typer.echo(f"RMSE planned vs actual (deg): {per}; "
                   f"{'converged' if res['converged'] else 'not converged'} "
                   f"(tolerance {res['tolerance_deg']:g} deg); model duration "
                   f"{res['model_duration_s']:.3f} s")
        typer.echo(f"wrote {res['output']} (update {res['updates']})", err=True)


@app.command("train-grader")
@_handle_errors
def train_grader_cmd(
    demos: Annotated[list[Path], typer.Argument(
        help="Healthy demonstrations with torque: recordings and/or healthy sessions.")],
    output: Output,
    epochs: Annotated[int, typer.Option(help="Training epochs.")] = 150,
    seed: Annotated[int, typer.Option(help="Seed of the split, initialisation and batches.")
                    ] = 0,
    threshold: Annotated[float, typer.Option(
        help="Safe-region threshold the held-out 99th percentile is calibrated to.")] = 3.0,
    state_weight: Annotated[float, typer.Option(
        "--state-weight", help="Weight of the joint-state residuals in the score, in [0, 1] "
                               "(0: score the torque given the state; 1 with "
                               "--torque-weight 0.25 for a transparent-mode grader).")] = 0.0,
    torque_weight: Annotated[float, typer.Option(
        "--torque-weight", help="Weight of the torque residuals in the score, in [0, 1].")
                             ] = 1.0,
    split: Annotated[str, typer.Option(
        "--split", metavar="[subjects|demonstrations]",
        help="What is held out for the calibration: a quarter of everyone's "
             "demonstrations, or a quarter of the people (subjects, "
             "leave-subjects-out).")] = "demonstrations",
    as_json: Annotated[bool, typer.Option("--json", help="Print the calibration as JSON.")
                       ] = False,
    quiet: QuietOpt = False,
) -> None:
    """Train the VAE safety grader (eq. 8) on healthy demonstrations and calibrate it."""
    from exocli.pipeline import train_grader_stage

    res = train_grader_stage(demos, output, epochs=epochs, seed=seed, threshold=threshold,
                             state_weight=state_weight, torque_weight=torque_weight,
                             split=split, progress=not quiet)
    if as_json:
        _print_json(res)
    else:
        typer.echo(f"calibration: {res['held_out_exceed_fraction'] * 100:.2f} % of "
                   f"{res['held_out_samples']} held-out healthy samples above the threshold "
                   f"{res['threshold']:g} (trained on {res['train_samples']} samples, "
                   f"{res['train_seconds']:.1f} s)")
        sp = res["split"]
        per = ", ".join(f"{k} {v * 100:.2f} %" for k, v in
                        sp.get("calibration_exceedance", {}).items())
        typer.echo(f"split by {sp['by']}: trained on {len(sp['train_subjects'])} subjects, "
                   f"calibrated on {', '.join(sp['calibration_subjects'])}"
                   + (f" (above the threshold: {per})" if per else ""))
        typer.echo(f"wrote {res['output']}", err=True)


@app.command("grade")
@_handle_errors
def grade_cmd(
    recording: Annotated[Path, typer.Argument(help="A recording or imported log with torque.")],
    grader: Annotated[Path, typer.Option("--grader", help="Grader from train-grader.")],
    output: Output,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Score every sample of a recording: s, w(s) and the safe flag on /grader/score."""
    from exocli.pipeline import grade_stage

    res = grade_stage(recording, grader, output)
    if as_json:
        _print_json({k: v for k, v in res.items() if k != "output"})
    else:
        p = res["percentiles"]
        typer.echo(f"{res['outside_fraction'] * 100:.2f} % of {res['samples']} samples outside "
                   f"the safe region (s >= {res['threshold']:g}); score p50 {p['p50']:.2f}, "
                   f"p99 {p['p99']:.2f}, max {res['max']:.2f}; mean w {res['mean_w']:.2f}")
        typer.echo(f"wrote {res['output']}", err=True)


@app.command("identify-friction")
@_handle_errors
def identify_friction_cmd(
    promp: Annotated[Path, typer.Argument(help="ProMP whose mean is the excitation q_f.")],
    output: Output,
    plant: PlantOpt = None,
    duration: Annotated[float, typer.Option(
        help="Longest learning time, simulated seconds.")] = 120.0,
    seed: Annotated[int, typer.Option(help="Sensor-noise seed.")] = 0,
    law: Annotated[str, typer.Option(
        help="Law: pe (prediction error on the SEA torque, default), rls (eq. 15 with a "
             "least-squares gain) or gradient (eq. 15 as printed).")] = "pe",
    gain_scale: Annotated[float | None, typer.Option(
        "--gain-scale", help="Scale of Gamma = diag(1, 0.5, 0.5) for --law gradient.")
    ] = None,
    plot: Annotated[Path | None, typer.Option(
        help="Also draw the figures (PNG and PDF) into this folder.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """Learn the cable-drive friction (eq. 15) on the arm without a wearer."""
    from exocli.pipeline import identify_friction_stage

    res = identify_friction_stage(promp, output, plant_path=plant, duration_s=duration,
                                  seed=seed, law=law, gain_scale=gain_scale,
                                  progress=not quiet)
    if plot is not None:
        from exocli.figures import plot_friction

        for written in plot_friction(output, plot):
            typer.echo(f"wrote {written}", err=True)
    if as_json:
        _print_json({k: res[k] for k in ("params", "converged", "tracking_error_rad",
                                          "tracking_error_per_joint_rad", "converged_at_s",
                                          "sim_time_s", "law")})
        return
    for name, p in res["params"].items():
        e = res["tracking_error_per_joint_rad"][name]
        typer.echo(f"{name}: a {p['a']:.3f} Nm, b {p['b']:.3f} Nm s/rad, c {p['c']:.3f} "
                   f"Nm s^2/rad^2; tracking error {e['with']:.4f} rad with compensation, "
                   f"{e['without']:.4f} rad without")
    te = res["tracking_error_rad"]
    conv = (f"converged after {res['converged_at_s']:.0f} s" if res["converged"]
            else f"not converged in {res['sim_time_s']:.0f} s")
    typer.echo(f"{conv}; mean tracking error {te['with']:.4f} rad with, {te['without']:.4f} "
               "rad without compensation (paper: 0.034 vs 0.068)")
    typer.echo(f"wrote {res['output']}", err=True)


@app.command("run-session")
@_handle_errors
def run_session_cmd(
    promp: Annotated[Path, typer.Option("--promp", help="ProMP (fit-promp / update-promp).")],
    friction: Annotated[Path, typer.Option(
        "--friction", help="Friction model (identify-friction).")],
    patient: Annotated[str, typer.Option(
        "--patient", help="Patient profile name (healthy, damped-elbow, weak-shoulder, "
                          "spastic-elbow, spasm, sensor-dropout) or a TOML file.")],
    output: Output,
    grader: Annotated[Path | None, typer.Option(
        "--grader", help="Safety grader (train-grader). Without it: score 0, w = w(0) (the "
                         "healthy calibration sessions a grader is trained on).")] = None,
    repetitions: Annotated[int, typer.Option(help="Repetitions of the task.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the patient's habits and the noise.")
                    ] = 0,
    subject: Annotated[int, typer.Option(
        help="Which simulated person (healthy subject index) the patient is.")] = 0,
    first_repetition: Annotated[int, typer.Option(
        "--first-repetition", help="The patient's trial index of the first repetition.")
                                ] = 0,
    mpc: Annotated[bool, typer.Option(
        "--mpc/--no-mpc", help="Adjust the reference by MPC (off: the ProMP mean).")] = True,
    plant: PlantOpt = None,
    mpc_solver: Annotated[str, typer.Option(
        "--mpc-solver", help="qpsolvers backend of the MPC.")] = "daqp",
    planner: Annotated[str | None, typer.Option(
        "--planner", help="Ask the planner service at this ZeroMQ address ('exo serve', "
                          "e.g. tcp://127.0.0.1:5555) instead of planning in this "
                          "process.")] = None,
    planner_timeout: Annotated[float, typer.Option(
        "--planner-timeout", help="Seconds the robot waits for each answer of --planner; a "
                                  "later one is missing and the robot holds.")] = 0.01,
    secret_file: SecretOpt = None,
    start_time: StartTimeOpt = None,
    live: LiveOpt = False,
    host: HostOpt = "127.0.0.1",
    port: PortOpt = 8765,
    realtime: RealtimeOpt = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    quiet: QuietOpt = False,
    task: Annotated[str, typer.Option(
        "--task", help="What the simulated patient intends: plan (default: the plan's task, "
                       "the built-in template of that name or else the plan's mean), mean, "
                       "drink or reach.")] = "plan",
) -> None:
    """Closed loop: ProMP plan, MPC adjustment, variable impedance, simulated patient."""
    from exocli.pipeline import run_session_stage

    res = run_session_stage(promp, grader, friction, patient, output,
                            repetitions=repetitions, seed=seed, plant_path=plant,
                            subject=subject, first_repetition=first_repetition, adjust=mpc,
                            mpc_solver=mpc_solver, progress=not quiet,
                            planner_address=planner, secret_file=secret_file,
                            planner_timeout_s=planner_timeout, start_time=start_time,
                            live=_live_options(live, host, port, realtime), task=task)
    if as_json:
        _print_json({k: v for k, v in res.items() if k != "output"})
        return
    per = ", ".join(f"{j} {v:.2f}" for j, v in res["rmse_deg"].items())
    m = res.get("mpc", {})
    mpc_text = (f"MPC solved {100 * m.get('solved_fraction', 0):.1f} % (p99 "
                f"{m.get('p99_us', 0):.0f} us)" if mpc else "MPC off")
    typer.echo(f"RMSE planned vs actual (deg): {per}; mean |tau_e| "
               f"{res['mean_abs_tau_e_nm']:.2f} Nm; mean w {res['mean_w']:.2f}; {mpc_text}; "
               f"{len(res['safety_events'])} safety events")
    typer.echo(f"wrote {res['output']}", err=True)


@app.command("serve")
@_handle_errors
def serve_cmd(
    promp: Annotated[Path, typer.Option("--promp", help="ProMP (fit-promp / update-promp).")],
    grader: Annotated[Path | None, typer.Option(
        "--grader", help="Safety grader (train-grader); without it score 0.")] = None,
    address: Annotated[str, typer.Option(
        "--address", help="ZeroMQ address to bind (loopback by default; port 0 picks a "
                          "free one).")] = "tcp://127.0.0.1:5555",
    allow_remote: Annotated[bool, typer.Option(
        "--allow-remote", help="Allow binding an address that is not loopback (needs "
                               "--secret-file).")] = False,
    secret_file: SecretOpt = None,
    mpc: Annotated[bool, typer.Option(
        "--mpc/--no-mpc", help="Adjust the reference by MPC (off: the ProMP mean).")] = True,
    plant: PlantOpt = None,
    mpc_solver: Annotated[str, typer.Option(
        "--mpc-solver", help="qpsolvers backend of the MPC.")] = "daqp",
) -> None:
    """The planner as a service for a robot's controller (docs/runtime.md)."""
    from exocli.serve import serve_stage

    res = serve_stage(promp, grader, address=address, plant_path=plant, adjust=mpc,
                      mpc_solver=mpc_solver, secret_file=secret_file,
                      allow_remote=allow_remote)
    typer.echo(f"exo serve: stopped after {res['served']} answers, {res['refused']} refused",
               err=True)


@app.command("iterate")
@_handle_errors
def iterate_cmd(
    promp: Annotated[Path, typer.Option("--promp", help="Initial ProMP (fit-promp).")],
    friction: Annotated[Path, typer.Option(
        "--friction", help="Friction model (identify-friction).")],
    patient: Annotated[str, typer.Option(
        "--patient", help="Patient profile name or TOML file.")],
    run_dir: Annotated[Path, typer.Option(
        "--run-dir", "-d", help="Run directory (created; resumed when it holds a run).",
        file_okay=False)],
    grader: Annotated[Path | None, typer.Option(
        "--grader", help="Safety grader (train-grader). Without it: score 0 and w = w(0) "
                         "in every session (fixed impedance).")] = None,
    max_iterations: Annotated[int, typer.Option(
        "--max-iterations", help="At most this many sessions in total.")] = 100,
    tolerance_deg: Annotated[float, typer.Option(
        "--tolerance-deg", help="RMSE tolerance on every joint, deg (see --stop-window).")
    ] = 2.0,
    preset: Annotated[str, typer.Option(
        "--preset", metavar="[default|paper]",
        help="Learning settings: 'default' (forgetting 0.8, stop after 3 sessions in a row, "
             "the band keeps the fitted width; make reproduce) or 'paper' (Sec. V-C: "
             "forgetting 1, the first session below the tolerance, the updated band). "
             "--weight, --forgetting, --stop-window, --timing, --band-width override it.")
    ] = "default",
    stop_window: Annotated[int | None, typer.Option(
        "--stop-window", help="Stop after this many consecutive sessions below the "
                              "tolerance (1: the paper's rule, the first one); a run "
                              "needs at least this many sessions. Default: the preset's.")
    ] = None,
    seed: Annotated[int, typer.Option(
        help="Seed of the patient and the noise (the same person every session).")] = 0,
    subject: Annotated[int, typer.Option(help="Which simulated person the patient is.")] = 0,
    repetitions: Annotated[int, typer.Option(help="Repetitions per session.")] = 1,
    weight: Annotated[float | None, typer.Option(
        help="Each session counts as this many demonstrations (preset: 1).")] = None,
    forgetting: Annotated[float | None, typer.Option(
        help="Factor in (0, 1] on everything seen before each update (preset default: "
             "0.8, paper: 1).")] = None,
    plant: PlantOpt = None,
    mpc_solver: Annotated[str, typer.Option(
        "--mpc-solver", help="qpsolvers backend of the MPC.")] = "daqp",
    timing: Annotated[str | None, TimingOpt.__metadata__[0]] = None,
    band_width: Annotated[str | None, BandWidthOpt.__metadata__[0]] = None,
    start_time: Annotated[str | None, typer.Option(
        "--start-time", help="Log time of the first session's start (ISO-8601 or 'now'); "
                             "each later session of this call starts where the previous "
                             "one ended. Default: every session starts at 0.")] = None,
    live: LiveOpt = False,
    host: HostOpt = "127.0.0.1",
    port: PortOpt = 8765,
    realtime: RealtimeOpt = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    quiet: QuietOpt = False,
    task: Annotated[str, typer.Option(
        "--task", help="What the simulated patient intends in every session: plan "
                       "(default: the task the initial ProMP was fitted on) or a built-in "
                       "task (drink, reach).")] = "plan",
) -> None:
    """Run-session + update-promp until every joint's RMSE is below the tolerance in
    --stop-window sessions in a row (resumable; --preset paper: the paper's setting)."""
    from exocli.pipeline import session_defaults
    from exocli.runs import iterate, preset_settings

    ls = preset_settings(preset, weight=weight, forgetting=forgetting, stop_window=stop_window,
                         timing=timing, band_width=band_width)
    with session_defaults(start_time, _live_options(live, host, port, realtime)):
        res = iterate(promp, grader, friction, patient, run_dir,
                      max_iterations=max_iterations, tolerance_deg=tolerance_deg, seed=seed,
                      plant_path=plant, subject=subject, repetitions=repetitions,
                      weight=ls.weight, forgetting=ls.forgetting, mpc_solver=mpc_solver,
                      timing=ls.timing, stop_window=ls.stop_window,
                      band_width=ls.band_width, progress=not quiet, preset=preset, task=task)
    if as_json:
        _print_json(res)
        return
    last = res["rmse_deg_history"][-1] if res["rmse_deg_history"] else {}
    per = ", ".join(f"{j} {v:.2f}" for j, v in last.items())
    state = "converged" if res["converged"] else "not converged"
    typer.echo(f"{res['iterations']} iterations, {state}; last RMSE (deg): {per}")
    typer.echo(f"final model {res['final_promp']}", err=True)


@app.command("layout")
@_handle_errors
def layout_cmd(
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="Layout file to write (JSON).")] = Path("exo-layout.json"),
    plant: PlantOpt = None,
) -> None:
    """A Foxglove layout for session files and --live (docs/foxglove.md)."""
    from exocli.layout import write_layout

    typer.echo(f"wrote {write_layout(output, plant)}", err=True)


@app.command("report")
@_handle_errors
def report_cmd(
    run_dir: Annotated[Path, typer.Argument(help="Run directory of 'exo iterate'.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Report folder.",
                                         file_okay=False)],
    friction: Annotated[Path | None, typer.Option(
        "--friction", help="identify-friction output: Table II and Figs. 5-6.")] = None,
    demos: Annotated[Path | None, typer.Option(
        "--demos", help="Demonstrations drawn behind Fig. 6.")] = None,
    plant: PlantOpt = None,
    compare: Annotated[bool, typer.Option(
        "--compare/--no-compare",
        help="Run the original and the final model on the same patient and seed (Fig. 10)."
    )] = True,
    compare_trials: Annotated[int, typer.Option(
        "--compare-trials", help="Trials of the patient pooled in each comparison session."
    )] = 5,
    mpc_trials: Annotated[int, typer.Option(
        "--mpc-trials", help="New trials of the final model on every impaired profile, MPC "
                             "on and off (the table of samples with s > 3); 0 skips them.")] = 2,
    beside: Annotated[Path | None, typer.Option(
        "--beside", help="Another run's report folder, shown beside this run (learning "
                         "settings, RMSE history, Fig. 10).", file_okay=False)] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as JSON.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """Figures (PNG + PDF) and report.md of a run, next to the paper's numbers."""
    from exocli.report import make_report

    res = make_report(run_dir, output, friction_path=friction, demos_path=demos,
                      plant_path=plant, compare=compare, compare_trials=compare_trials,
                      progress=not quiet, beside=beside, mpc_trials=mpc_trials)
    if as_json:
        _print_json(res)
        return
    state = "converged" if res["converged"] else "not converged"
    typer.echo(f"{res['iterations']} iterations, {state} (max RMSE "
               f"{res['final_max_rmse_deg']:.2f} deg)")
    typer.echo(f"wrote {Path(output) / 'report.md'} and {len(res['files']) - 1} other files",
               err=True)


@app.command("cohort")
@_handle_errors
def cohort_cmd(
    spec: Annotated[Path, typer.Argument(help="Study spec TOML (docs/cohort.md).")],
    out_dir: Annotated[Path, typer.Option(
        "--dir", "-d", help="Study directory (created; resumed when it holds a study).",
        file_okay=False)],
    address: Annotated[str | None, typer.Option(
        "--address", help="HOST:PORT of a running Ray cluster's head (default: a local "
                          "Ray instance).")] = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", help="At most this many cells at once (default: the cores, or the "
                          "cluster's CPUs).")] = None,
    models: Annotated[Path | None, typer.Option(
        "--models", help="Use promp.mcap, grader.mcap, friction.mcap of this folder "
                         "instead of the spec's [models].", file_okay=False)] = None,
    overrides: Annotated[list[str] | None, typer.Option(
        "--set", help="KEY=VALUE over the spec (TOML value), e.g. "
                      "'grid.forgetting=[0.8, 1.0]'; repeatable.")] = None,
    quiet: QuietOpt = False,
) -> None:
    """Cells of patients x seeds x settings, each iterate + the Fig. 10 comparison, as Ray
    tasks (resumable); cells.csv, summary.md, figures/."""
    from exocli.cohort import run_study

    res = run_study(spec, out_dir, address=address, workers=workers, models_dir=models,
                    overrides=overrides or (), progress=not quiet)
    typer.echo(f"{res['done']} of {res['cells']} cells done; {Path(out_dir) / 'summary.md'}")


@app.command("results")
@_handle_errors
def results_cmd(
    out_dir: Annotated[Path, typer.Argument(help="Output directory of 'make reproduce' (out) "
                                            "or sample_sessions.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Markdown file to write.",
                                         dir_okay=False)] = Path("docs/results.md"),
    bench: Annotated[Path | None, typer.Option(
        "--bench", help="Output of 'make bench' (default: OUT_DIR/bench.txt if present).")] = None,
    readme: Annotated[Path | None, typer.Option(
        "--readme", help="Also rewrite the generated results block of this README.")] = None,
) -> None:
    """docs/results.md (and the README's results table) from the pipeline's outputs."""
    from exocli.results import write_results

    cmd = f"exo results {out_dir} -o {output}" + (f" --bench {bench}" if bench else "")
    res = write_results(out_dir, output, bench_path=bench, readme=readme, command=cmd)
    typer.echo(f"wrote {res['output']}" + (f"; {res['readme']} updated" if res["readme_changed"]
                                           else ""), err=True)


@app.command("inspect")
@_handle_errors
def inspect_cmd(
    file: Annotated[Path, typer.Argument(help="An exo MCAP file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    check: Annotated[bool, typer.Option(
        "--check", help="Validate every message (schema, finite numbers, joint count, time "
                        "order, demonstration indices) and list every problem, one per "
                        "line on stderr; exit code 2 if there is any.")] = False,
) -> None:
    """Show channels, duration, demonstrations, provenance and attachments of a file."""
    from exocli.pipeline import inspect_file

    if check:
        _check_file(file, as_json)
        return
    info = inspect_file(file)
    if as_json:
        _print_json(info)
        return
    out = [f"{info['file']}: {info['duration_s']:.3f} s"]
    out.append("channels:")
    for topic, c in info["channels"].items():
        out.append(f"  {topic:<32} {c['schema']:<22} {c['count']:>8} msgs {c['rate_hz']:>8.1f} Hz")
    d = info["demos"]
    if d["count"]:
        durs = d["durations_s"]
        out.append(f"demos: {d['count']} (subjects {', '.join(d['subjects'])}; tasks "
                   f"{', '.join(d['tasks'])}; duration {min(durs):.2f}-{max(durs):.2f} s, "
                   f"mean {sum(durs) / len(durs):.2f} s)")
    prov = info["provenance"]
    if prov:
        out.append(f"provenance: exo {prov.get('exo_version')}; command: {prov.get('command')}")
        out.append(f"  seeds: {json.dumps(prov.get('seeds'))}")
        out.append(f"  parameters: {json.dumps(prov.get('parameters'))}")
        for name, digest in (prov.get("inputs_sha256") or {}).items():
            out.append(f"  input {name}: sha256 {digest}")
    for m in info["models"]:
        out.append(f"model: {m['kind']} (format {m['version']}) for joints "
                   f"{','.join(m['joint_names'])}: {json.dumps(m['meta'])}")
    for a in info["attachments"]:
        out.append(f"attachment: {a['name']} ({a['media_type']}, {a['bytes']} bytes)")
    if info["unknown_topics"]:
        out.append(f"topics exo does not know: {', '.join(info['unknown_topics'])}")
    typer.echo("\n".join(out))


def _check_file(file: Path, as_json: bool) -> None:
    """``exo inspect --check``: every problem of a file, exit code 2 if there is any."""
    from exocli.mcapio import check_mcap

    res = check_mcap(file)
    if as_json:
        _print_json({"file": str(file), "messages": res.messages,
                     "problems": [str(e) for e in res.problems]})
    for e in res.problems:
        typer.echo(f"exo: error: {e}", err=True)
    if res.problems:
        raise typer.Exit(EXIT_USER_ERROR)
    if not as_json:
        typer.echo(f"{file}: no problems ({res.messages} messages checked)")


def main() -> None:
    """Console-script entry point.

    Usage errors (a missing or unknown option, a value of the wrong type) are printed as
    one line, like every other bad input, with exit code 2; ``exo`` alone prints the help.
    """
    try:
        rv = app(standalone_mode=False)
    except typer.Abort:
        typer.echo("exo: interrupted", err=True)
        raise SystemExit(130) from None
    except typer.TyperException as e:  # typer's (vendored click) usage errors
        ctx = getattr(e, "ctx", None)
        code = int(getattr(e, "exit_code", EXIT_USER_ERROR))
        if type(e).__name__ == "NoArgsIsHelpError":
            e.show()  # type: ignore[attr-defined]
            raise SystemExit(code) from None
        msg = " ".join(str(e.format_message()).split())
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        typer.echo(f"exo: error: {msg}{hint}", err=True)
        raise SystemExit(code) from None
    raise SystemExit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()
