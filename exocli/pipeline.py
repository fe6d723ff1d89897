"""The stages of exo, composed from the library modules.

Each function here is one subcommand's work without its command-line parsing: it reads
its inputs, validates them, does one step of the paper and writes one MCAP file through
:class:`~exocli.mcapio.McapWriter` (temporary file, rename on success, provenance).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypedDict, cast

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from exocli._progress import bar_disable
from exocli.csvlog import ColumnMap, read_demo_csv
from exocli.demos import (
    Demonstration,
    next_start_ns,
    write_demonstration,
    write_foxglove_joint_states,
    write_series,
)
from exocli.errors import DataError, ExoError, ParameterError
from exocli.feasibility import check_reference
from exocli.jsontypes import JSON, Event
from exocli.live import LiveOptions
from exocli.mcapio import McapWriter, check_output_path, read_mcap
from exocli.rosbag import BagMap

Progress = Callable[[int], None]


@dataclass(frozen=True)
class StageResult:
    """What a stage wrote: the file, its message count and a summary (printed as JSON)."""

    output: Path
    messages: int
    summary: StageSummary


class StageSummary(TypedDict, total=False):
    """The summary of a :class:`StageResult`: ``demos`` and ``joints`` (every stage that
    writes demonstrations or a ProMP), the EM figures (``fit-promp``)."""

    demos: int
    joints: list[str]
    em_iterations: int
    em_converged: bool
    duration_mean_s: float
    duration_std_s: float


class ChannelInfo(TypedDict):
    """One topic of :func:`inspect_file`."""

    schema: str
    count: int
    rate_hz: float


class DemosInfo(TypedDict):
    """The ``/demos`` records of :func:`inspect_file`; ``items``: per demonstration its
    ``demo, subject, repetition, task, wearer, source, duration_s, n_samples``."""

    count: int
    subjects: list[str]
    tasks: list[str]
    durations_s: list[float]
    items: list[dict[str, JSON]]


class Provenance(TypedDict, total=False):
    """A file's provenance record (:class:`exocli.mcapio.McapWriter`)."""

    exo_version: str
    command: str
    seeds: dict[str, JSON]
    parameters: dict[str, JSON]
    inputs_sha256: dict[str, str]


class ModelInfo(TypedDict):
    """One ``exo.model.*`` record of :func:`inspect_file`."""

    kind: str
    version: str | None
    joint_names: list[str]
    meta: dict[str, JSON]


class AttachmentInfo(TypedDict):
    """One attachment of :func:`inspect_file` (its size in bytes)."""

    name: str
    media_type: str
    bytes: int


class FileInspection(TypedDict):
    """What :func:`inspect_file` returns (``exo inspect`` prints it)."""

    file: str
    duration_s: float
    channels: dict[str, ChannelInfo]
    demos: DemosInfo
    provenance: Provenance
    attachments: list[AttachmentInfo]
    metadata: list[str]
    models: list[ModelInfo]
    unknown_topics: list[str]


class UpdateSummary(TypedDict):
    """What :func:`update_promp_stage` returns (``exo update-promp`` prints it)."""

    rmse_deg: dict[str, float]
    max_rmse_deg: float
    converged: bool
    tolerance_deg: float
    updates: int
    model_duration_s: float
    time_scale: list[float | None] | None
    output: str


class GraderSummary(TypedDict):
    """What :func:`train_grader_stage` returns (``exo train-grader`` prints it)."""

    output: str
    demos: int
    joints: list[str]
    held_out_samples: int
    train_samples: int
    held_out_exceed_fraction: float
    threshold: float
    e_median: float
    e_quantile: float
    best_epoch: int
    train_seconds: float
    split: GraderSplit


class GraderSplit(TypedDict, total=False):
    """How :func:`train_grader_stage` split the people (``by``: ``subjects`` or
    ``demonstrations``); ``calibration_exceedance``: per calibration subject the fraction
    of his samples above the threshold (``by = subjects`` only)."""

    by: str
    train_subjects: list[str]
    calibration_subjects: list[str]
    calibration_exceedance: dict[str, float]


class GradeSummary(TypedDict):
    """What :func:`grade_stage` returns (``exo grade`` prints it); ``demos``: per
    demonstration its index and score statistics."""

    output: str
    samples: int
    threshold: float
    outside_fraction: float
    percentiles: dict[str, float]
    max: float
    mean_w: float
    demos: list[dict[str, JSON]]


class MpcSummary(TypedDict):
    """The MPC's figures of a session summary (solve times in us, the band in rad)."""

    ticks: int
    solved_fraction: float
    in_band_fraction: float
    max_band_excess_rad: float
    q_slack_max_rad: float
    q_slack_fraction: float
    p99_us: float
    median_us: float
    max_us: float
    build_p99_us: float


class RepetitionSummary(TypedDict):
    """One repetition of a session summary."""

    rmse_deg: dict[str, float]
    mean_abs_tau_e_nm: float
    mean_w: float


class SessionSummary(TypedDict):
    """What :func:`run_session_stage` returns (``exo run-session`` prints it): the figures
    of :meth:`exocli.sim.session.SessionLog.summary` as JSON values, and ``output``; the
    per-joint dicts are keyed by joint name (and ``all`` for the pooled figure)."""

    rmse_deg: dict[str, float]
    mean_abs_tau_e_nm: float
    mean_abs_tau_e_per_joint_nm: dict[str, float]
    mean_abs_tau_e_true_nm: dict[str, float]
    mean_w: float
    w_range: list[float]
    s_max: float
    observer_rel_rms: dict[str, float]
    impedance_error_rms: float
    impedance_error_rms_per_joint: dict[str, float]
    impedance_error_ratio: dict[str, float]
    impedance_error_ratio_true: dict[str, float]
    mpc: MpcSummary
    safety_events: list[Event]
    hold_s: float
    limits_violated: bool
    truth_max: dict[str, float | bool]
    per_repetition: list[RepetitionSummary]
    output: str


class FrictionSummary(TypedDict):
    """What :func:`identify_friction_stage` returns (``exo identify-friction`` prints it):
    eq. 14's ``a, b, c`` per joint and the convergence and tracking checks."""

    params: dict[str, dict[str, float]]
    converged: bool
    converged_at_s: float | None
    curve_settled: bool
    tracking_ok: bool
    tracking_max_error_rad: float
    sim_time_s: float
    wall_time_s: float
    tracking_error_rad: dict[str, float]
    tracking_error_per_joint_rad: dict[str, dict[str, float]]
    law: str
    output: str


def import_csv(files: Sequence[str | Path], output: str | Path, *, units: str = "deg",
               joints: Sequence[str] | None = None, task: str = "unknown",
               subject: str | None = None, columns: ColumnMap | None = None) -> StageResult:
    """``exo import-csv``: one demonstration per CSV file into one MCAP file.

    Every CSV is read and validated before anything is written, so a bad file leaves no
    output behind. All files must have the same joints. ``columns``: a
    :class:`exocli.csvlog.ColumnMap` (its joints, when it names them, are the required
    ones); default the exo layout in ``units``.
    """
    if not files:
        raise ParameterError("give at least one CSV file")
    demos: list[Demonstration] = []
    if columns is not None and columns.joints is not None:
        joints = [n for n, _ in columns.joints]
    first_names: tuple[str, ...] | None = tuple(joints) if joints else None
    for path in files:
        d0 = read_demo_csv(path, units=units, joint_names=first_names, subject=subject,
                           task=task, columns=columns)
        if first_names is None:
            first_names = d0.joint_names
        demos.append(d0)
    params: dict[str, Any] = {"stage": "import-csv", "units": units}
    if columns is not None:
        params.update(units=columns.angle_unit, columns={
            k: v for k, v in columns.__dict__.items() if k not in ("required", "joints")})
    return write_imported(demos, output, files, {
        **params, "joints": list(first_names or ()), "task": task,
        "files": [str(f) for f in files]})


def import_mcap(files: Sequence[str | Path], output: str | Path, *,
                bag_map: BagMap | None = None,
                task: str = "unknown", subject: str | None = None) -> StageResult:
    """``exo import-mcap``: one demonstration per ROS 2 MCAP bag into one MCAP file.

    ``bag_map``: an :class:`exocli.rosbag.BagMap` (topics, joint mapping); every bag is
    read and checked before anything is written. All bags must give the same joints.
    """
    from exocli.rosbag import read_demo_bag

    if not files:
        raise ParameterError("give at least one ROS 2 bag (.mcap)")
    bm = bag_map if bag_map is not None else BagMap()
    check_output_path(output, files)
    demos: list[Demonstration] = []
    for path in files:
        demos.append(read_demo_bag(path, bm, joint_names=demos[0].joint_names if demos
                                   else None, subject=subject, task=task))
    return write_imported(demos, output, files, {
        "stage": "import-mcap", "joint_topic": bm.joint_topic,
        "interaction_topic": bm.interaction_topic, "sea_topic": bm.sea_topic,
        "joints": list(demos[0].joint_names), "joint_map": dict(bm.joints or ()),
        "task": task, "files": [str(f) for f in files]})


def write_imported(demos: Sequence[Demonstration], output: str | Path,
                   files: Sequence[str | Path], parameters: dict[str, JSON]) -> StageResult:
    """Write imported demonstrations (one per input file) as a demonstration file.

    Repetitions are numbered per subject in file order.
    """
    reps: dict[str, int] = {}
    numbered = []
    for d0 in demos:
        rep = reps.get(d0.subject, 0)
        reps[d0.subject] = rep + 1
        numbered.append(Demonstration(**{**d0.__dict__, "repetition": rep}))
    demos = numbered
    first_names = demos[0].joint_names if demos else ()
    with McapWriter(output, inputs=files, parameters=parameters) as w:
        start = 0
        for i, d in enumerate(demos):
            start = write_demonstration(w, i, d, start)
    return StageResult(Path(output), w.message_count, {
        "demos": len(demos), "joints": list(first_names or ())})


def _model_info(name: str, rec: dict[str, str]) -> ModelInfo:
    import json

    def js(key: str, default: Any) -> Any:
        try:
            return json.loads(rec.get(key, ""))
        except ValueError:
            return default

    return {"kind": rec.get("kind", name.removeprefix("exo.model.")),
            "version": rec.get("version"), "joint_names": js("joint_names", []),
            "meta": js("meta", {})}


def inspect_file(path: str | Path) -> FileInspection:
    """``exo inspect``: what an exo MCAP file holds, as a JSON-ready dict.

    Keys: ``file``, ``duration_s``, ``channels`` (per topic: schema, count, rate_hz),
    ``demos`` (count, subjects, tasks, durations_s, items), ``provenance``,
    ``attachments`` (name, media_type, bytes), ``metadata`` (record names).
    """
    f = read_mcap(path, topics=("/demos",))
    demo_msgs = [m for _, m in f.messages.get("/demos", [])]
    durations = [float(m["duration_s"]) for m in demo_msgs]
    for m in demo_msgs:
        if not isinstance(m.get("duration_s"), (int, float)):
            raise DataError("a /demos message has no duration_s", f.path)
    return {
        "file": str(f.path),
        "duration_s": f.duration_s,
        "channels": {t: {"schema": c.schema_name, "count": c.count, "rate_hz": c.rate_hz}
                     for t, c in sorted(f.channels.items())},
        "demos": {
            "count": len(demo_msgs),
            "subjects": sorted({str(m["subject"]) for m in demo_msgs}),
            "tasks": sorted({str(m["task"]) for m in demo_msgs}),
            "durations_s": durations,
            "items": [{k: m.get(k) for k in ("demo", "subject", "repetition", "task", "wearer",
                                             "source", "duration_s", "n_samples")}
                      for m in demo_msgs],
        },
        "provenance": cast("Provenance", f.provenance),  # the writer's record, decoded
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)}
                        for a in f.attachments.values()],
        "metadata": sorted(f.metadata),
        "models": [_model_info(name, rec) for name, rec in sorted(f.metadata.items())
                   if name.startswith("exo.model.")],
        "unknown_topics": f.unknown_topics,
    }


def _log_every(log_rate_hz: float, dt: float) -> int:
    """Ticks per logged sample for a logging rate; the rate must divide the physics rate."""
    rate = 1.0 / dt
    if not (0 < log_rate_hz <= rate):
        raise ParameterError(f"--log-rate must be in (0, {rate:g}] Hz, not {log_rate_hz:g}")
    k = rate / log_rate_hz
    if abs(k - round(k)) > 1e-9:
        raise ParameterError(f"--log-rate {log_rate_hz:g} Hz does not divide the {rate:g} Hz "
                             "physics rate; use e.g. 100, 200, 500 or 1000")
    return int(round(k))


#: Rest recorded after the wearer's intended motion ends, s (the arm comes to rest).
RECORD_SETTLE_S = 0.5


def default_record_workers() -> int:
    """Worker processes of ``exo record`` by default: the usable cores, at most 2."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(2, cores))


class _Collected:
    """Stands in for the :class:`McapWriter` of one demonstration: keeps the encoded messages.

    ``write`` is :meth:`McapWriter.write` itself (the same JSON encoding); the writer of the
    file replays the messages in order with :meth:`McapWriter.write_encoded`, so a file
    written from collected messages is the file written directly.
    """

    write = McapWriter.write

    def __init__(self) -> None:
        self.messages: list[tuple[str, int, bytes]] = []

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self.messages.append((topic, log_time_ns, data))


@dataclass(frozen=True)
class _RecordJob:
    """One demonstration of ``exo record``: who, where in the file, where in the noise."""

    index: int
    subject: int
    repetition: int
    start_ns: int
    noise_offset: int


class _DemoRecorder:
    """Records demonstrations of ``exo record`` on one rig (one per worker process).

    The serial run reuses one rig, so its sensor noise is one stream over all
    demonstrations; a job says how many readings precede its demonstration
    (``noise_offset``) and the recorder moves the stream there
    (:meth:`~exocli.sim.plant.ExoPlant.seek_noise`), so any worker records any job exactly
    as the serial run does.
    """

    def __init__(self, plant_path: str | Path | None, seed: int, task: tuple[str, Any],
                 wearer: str | Path, log_every: int) -> None:
        from exocli.sim.demo import transparent_rig
        from exocli.sim.params import load_plant
        from exocli.sim.patients import load_profile

        self.params = load_plant(plant_path)
        self.profile = load_profile(wearer, self.params.active_names)
        self.seed, self.log_every = seed, log_every
        self.task_name, self.task = task  # (name, exocli.sim.tasks.Task)
        self.rig = transparent_rig(self.params, seed=seed)

    def person(self, subject: int, repetition: int) -> Any:
        """The (possibly impaired) subject of a demonstration."""
        from exocli.sim.patients import Patient

        return Patient(subject, self.task, seed=self.seed, repetition=repetition,
                       joint_names=self.params.active_names, profile=self.profile)

    def record(self, job: _RecordJob) -> list[tuple[str, int, bytes]]:
        """Simulate one demonstration; its messages ``(topic, log time, JSON)`` in order."""
        from exocli.sim.demo import record_demonstration

        rig, names = self.rig, self.params.active_names
        rig.plant.seek_noise(job.noise_offset)
        person = self.person(job.subject, job.repetition)
        log = record_demonstration(rig.plant, rig.model, person, rig.controller,
                                   rig.observer, log_every=self.log_every,
                                   settle=RECORD_SETTLE_S)
        demo = Demonstration(
            joint_names=names, t=log.t, q=log.q, qd=log.qd, tau_e=log.tau_e_hat,
            tau_sea=log.tau_sea, subject=f"S{job.subject + 1}", repetition=job.repetition,
            task=self.task_name, source="sim", wearer=self.profile.name)
        out = _Collected()
        write_demonstration(out, job.index, demo, job.start_ns)  # type: ignore[arg-type]
        _write_sim_truth(out, job.index, job.start_ns, log, person)  # type: ignore[arg-type]
        return out.messages

    def close(self) -> None:
        self.rig.close()


_WORKER_RECORDER: _DemoRecorder | None = None


def _record_worker_init(*args: Any) -> None:
    global _WORKER_RECORDER
    _WORKER_RECORDER = _DemoRecorder(*args)


def _record_in_worker(job: _RecordJob) -> list[tuple[str, int, bytes]]:
    if _WORKER_RECORDER is None:  # pragma: no cover - initializer failed
        raise ExoError("record worker not initialised")
    return _WORKER_RECORDER.record(job)


def record_demonstrations(output: str | Path, *, subjects: int = 3, repetitions: int = 7,
                          task: str = "drink", seed: int = 0, plant_path: str | Path | None = None,
                          log_rate_hz: float = 100.0, wearer: str | Path = "healthy",
                          first_repetition: int = 0, progress: bool = True,
                          workers: int | None = None, start_time: str | None = None
                          ) -> StageResult:
    """``exo record``: healthy subjects demonstrate a task wearing the simulated robot.

    The robot runs in transparent mode (:class:`~exocli.control.TransparentController`:
    it cancels its own model dynamics and the friction it knows); each subject drives it
    through a human impedance (:class:`~exocli.sim.wearers.HealthySubject`). Physics,
    controller and interaction observer run at 1 kHz; samples are logged at
    ``log_rate_hz``. The plant file used travels as the attachment ``plant.toml``.

    The demonstrations are simulated (and their messages encoded) in ``workers`` processes
    and written in order: the file's messages are the same whatever the number of workers.

    Parameters
    ----------
    output : path
    subjects, repetitions : int
        Number of subjects and demonstrations per subject (the paper: 3 subjects).
    task : str
        A built-in task (``drink``, ``reach``), or a demonstration or ProMP file whose
        task the subjects perform (:func:`exocli.taskfile.resolve_task`: the task stored
        in it, else its demonstrations' mean movement); a task from a file is stored in
        the recording (model ``task``), so ``fit-promp`` passes it on to the plan.
    seed : int
        Seeds subjects, trial variation and sensor noise: the same seed gives the same file.
    plant_path : path, optional
        Plant TOML (default: the packaged one).
    log_rate_hz : float
    first_repetition : int
        Index of the first repetition: ``--first-repetition 7`` after a default recording
        gives new trials of the same subjects (held-out data).
    wearer : str or path
        Wearer profile: ``healthy`` (default) or an impaired profile name or TOML file
        (:mod:`exocli.sim.patients`), applied to every subject.
    progress : bool
        Show a progress bar on stderr.
    workers : int, optional
        Worker processes (default :func:`default_record_workers`; 1: in this process).
    start_time : str, optional
        ``now`` or an ISO-8601 date-time: the log time of the first demonstration
        (:func:`exocli.mcapio.foxglove.parse_start_time`); None: 0.

    Raises
    ------
    ParameterError
        On nonsense parameters (counts below 1, an unknown task, a log rate that does not
        divide the physics rate, a profile with sensor faults).
    InputFileError, DataError, ModelError
        A task file that is missing, holds neither demonstrations nor a ProMP, or is for
        other joints than the plant's.
    """
    from exocli.mcapio import foxglove as fox
    from exocli.sim.demo import demo_ticks, log_times
    from exocli.sim.params import DEFAULT_PLANT, load_plant
    from exocli.sim.patients import PROFILE_DIR, Patient, load_profile
    from exocli.sim.tasks import TrajectoryTask
    from exocli.taskfile import resolve_task, write_task

    if subjects < 1 or repetitions < 1:
        raise ParameterError("--subjects and --repetitions must be at least 1")
    if first_repetition < 0:
        raise ParameterError("--first-repetition must be at least 0")
    if workers is not None and workers < 1:
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    params = load_plant(plant_path)
    source = resolve_task(task, params.active_names)
    name, template, task_file = source.name, source.task, source.file
    where = "" if task_file is None else f"{task_file}: "
    if template.joint_names == params.active_names:
        # the fastest tempo a subject takes (exocli.sim.wearers: 0.8 x the nominal duration)
        fast = 0.8 * template.duration
        tt = np.arange(0.0, fast, 0.01)
        tq, tdq, tddq = template.evaluate(tt / fast)
        check_reference(params, tt, tq, tdq / fast, tddq / fast ** 2, torque_every=1,
                        what=f"{where}task '{name}' at its fastest tempo ({fast:.2f} s)",
                        fix=source.slower("{scale}"))
    log_every = _log_every(log_rate_hz, params.dt)
    profile = load_profile(wearer, params.active_names)
    if profile.has_sensor_faults:
        raise ParameterError(f"wearer profile '{profile.name}' has sensor-dropout events; "
                             "record makes demonstrations in transparent mode, without the "
                             "safety supervisor: use it with exo run-session")
    plant_file = Path(plant_path) if plant_path is not None else DEFAULT_PLANT
    inputs = [plant_file] if plant_path is not None else []
    if task_file is not None:
        inputs.append(task_file)
    if Path(profile.source).resolve().parent != PROFILE_DIR:
        inputs.append(Path(profile.source))  # a user's profile file: hashed in the provenance
    names = params.active_names
    total = subjects * repetitions
    n_workers = min(default_record_workers() if workers is None else workers, total)
    setup = (plant_path, seed, (name, template), wearer, log_every)
    # where each demonstration lies in the file and in the serial run's noise stream
    # (the rig's plant draws one reading when it is made)
    t0 = fox.parse_start_time(start_time)
    jobs: list[_RecordJob] = []
    start, noise = t0, 1
    for s in range(subjects):
        for r in range(first_repetition, first_repetition + repetitions):
            person = Patient(s, template, seed=seed, repetition=r, joint_names=names,
                             profile=profile)
            if template.joint_names == names:
                # each person's own movement (his tempo, amplitude and timing): a fast
                # subject can need more than the task at its fastest tempo
                tt = np.arange(0.0, person.duration, 0.01)
                check_reference(params, tt, *person.intended(tt), torque_every=1,
                                what=f"{where}subject S{s + 1}'s repetition {r} of task "
                                     f"'{name}' ({person.duration:.2f} s)",
                                fix=source.slower("{scale}"))
            ticks = demo_ticks(person, params.dt, RECORD_SETTLE_S)
            jobs.append(_RecordJob(len(jobs), s, r, start, noise))
            start = next_start_ns(start, log_times(ticks, params.dt, log_every))
            noise += 1 + ticks
    with McapWriter(output, inputs=inputs, seeds={"seed": seed}, parameters={
            "stage": "record", "subjects": subjects, "repetitions": repetitions,
            "task": name, **({"task_file": str(task_file)} if task_file else {}),
            "log_rate_hz": log_rate_hz, "wearer": profile.name,
            "first_repetition": first_repetition,
            "plant": str(plant_path) if plant_path else "default",
            **({"start_time": fox.iso_time(t0)} if start_time is not None else {})}) as w, \
            tqdm(total=total, desc="record", unit="demo", disable=bar_disable(progress),
                 leave=False) as bar:
        w.add_attachment("plant.toml", "application/toml", plant_file.read_bytes())
        w.add_metadata(fox.TIME_METADATA, fox.time_metadata(t0))
        if isinstance(template, TrajectoryTask):
            write_task(w, template)  # what the subjects performed, for fit-promp
        descriptions = fox.robot_descriptions(params, adjusted=False)

        def put(messages: list[tuple[str, int, bytes]]) -> None:
            for topic, data in descriptions:  # at the demonstration's start (/demos)
                w.write_encoded(topic, messages[0][1], data)
            w.write_encoded_all(messages)
            bar.update(1)

        if n_workers == 1:
            rec = _DemoRecorder(*setup)
            try:
                for job in jobs:
                    put(rec.record(job))
            finally:
                rec.close()
        else:
            _record_parallel(jobs, n_workers, setup, put)
    return StageResult(Path(output), w.message_count, {"demos": total, "joints": list(names)})


def _record_parallel(jobs: list[_RecordJob], n_workers: int, setup: tuple,
                     put: Callable[[list[tuple[str, int, bytes]]], None]) -> None:
    """Record ``jobs`` in ``n_workers`` processes; ``put`` each result in job order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx,
                             initializer=_record_worker_init, initargs=setup) as pool:
        futures = [pool.submit(_record_in_worker, job) for job in jobs]
        try:
            for fut in futures:
                put(fut.result())
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _write_sim_truth(w: McapWriter, index: int, start: int, log: Any, wearer: Any) -> None:
    """The ``/robot/motor_command`` and ``/sim/...`` channels of one simulated demonstration."""
    names = log.joint_names
    write_series(w, "/robot/motor_command", index, start, log.t, names,
                 {"u": log.u, "saturated": log.saturated})
    write_series(w, "/sim/joint_state", index, start, log.t, names,
                 {"position": log.q_true, "velocity": log.qd_true,
                  "motor_position": log.theta, "motor_velocity": log.thetad})
    write_series(w, "/sim/interaction_torque", index, start, log.t, names,
                 {"torque": log.tau_e_true})
    write_series(w, "/sim/friction_torque", index, start, log.t, names,
                 {"torque": log.tau_f_true})
    qd_int = np.array([wearer.intent(float(t))[1] for t in log.t])
    write_series(w, "/sim/intent", index, start, log.t, names,
                 {"position": log.q_intent, "velocity": qd_int})


# --------------------------------------------------------------------------- ProMP stages

PROMP_HINT = "fit one with 'exo fit-promp demos.mcap -o promp.mcap'"
#: Sampling rate of the /promp/band channel, Hz.
BAND_RATE_HZ = 100.0


@dataclass(frozen=True)
class LoadedProMP:
    """A ProMP read from a file, with its settings."""

    model: Any
    band_k: float
    updates: int
    path: Path
    task: str | None = None
    #: demonstrations the model was first fitted to (None: a file without the record)
    initial_demos: int | None = None
    movement: Any = None  # the task stored with the plan (exocli.taskfile), or None


def write_promp(w: McapWriter, model: Any, band_k: float, updates: int,
                extra_meta: dict[str, Any] | None = None) -> None:
    """Store a ProMP (attachment + metadata) and its ``/promp/band`` channel."""
    from exocli.mcapio.models import write_model
    from exocli.promp import FORMAT_VERSION, split_y

    meta = {"band_k": band_k, "updates": updates, "n_bases": model.n_bases,
            "duration_mean_s": model.duration_mean, "duration_std_s": model.duration_std,
            "n_trajectories": float(model.n_trajectories), **(extra_meta or {})}
    write_model(w, "promp", FORMAT_VERSION, model.joint_names, model.to_arrays(), meta)
    dur = float(model.duration_mean)
    t = np.arange(0.0, dur + 1e-9, 1.0 / BAND_RATE_HZ)
    t[-1] = min(t[-1], dur)
    mean, std = model.mean_and_std(t)
    lo, hi = model.band(t, k=band_k)  # the safe band (its width: ProMP.band)
    mq, mqd = split_y(mean)
    sq, sqd = split_y(std)
    (lq, lqd), (hq, hqd) = split_y(lo), split_y(hi)
    names = list(model.joint_names)
    for i, ti in enumerate(t.tolist()):
        w.write("/promp/band", int(round(ti * 1e9)), {
            "t": ti, "z": min(ti / dur, 1.0), "k": band_k, "name": names,
            "mean_position": mq[i].tolist(), "std_position": sq[i].tolist(),
            "lower_position": lq[i].tolist(), "upper_position": hq[i].tolist(),
            "mean_velocity": mqd[i].tolist(), "std_velocity": sqd[i].tolist(),
            "lower_velocity": lqd[i].tolist(), "upper_velocity": hqd[i].tolist()})


def load_promp(path: str | Path, joint_names: Sequence[str] | None = None) -> LoadedProMP:
    """Read a ProMP written by ``fit-promp`` or ``update-promp``."""
    from exocli.errors import ModelError
    from exocli.mcapio.models import read_model
    from exocli.promp import FORMAT_VERSION, ProMP

    f = read_mcap(path, topics=())
    stored = read_model(f, "promp", FORMAT_VERSION, joint_names, hint=PROMP_HINT)
    try:
        model = ProMP.from_arrays(stored.arrays)
    except ExoError as e:
        raise ModelError(f"the promp model cannot be loaded: {e.detail}", f.path) from None
    except (TypeError, ValueError, KeyError, IndexError):
        raise ModelError("the promp model's arrays are corrupt or incomplete", f.path) from None
    if tuple(model.joint_names) != stored.joint_names:
        raise ModelError("the promp model's joint names disagree with its metadata", f.path)
    task = stored.meta.get("task")
    from exocli.taskfile import read_task

    n0 = stored.meta.get("initial_demos", stored.meta.get("demos"))
    return LoadedProMP(model, float(stored.meta.get("band_k", 2.0)),
                       int(stored.meta.get("updates", 0)), f.path,
                       str(task) if task is not None else None,
                       int(n0) if isinstance(n0, int | float) else None,
                       read_task(f, model.joint_names))


def take_demonstrations(demos: Sequence[Demonstration], count: int, path: str | Path
                        ) -> list[Demonstration]:
    """``count`` demonstrations spread over the subjects: the first of each subject (in
    the order the subjects first appear), then the second of each, ... (Sec. V-C
    initializes the ProMP with seven demonstrations of the healthy database).

    Raises
    ------
    ParameterError
        ``count`` is below 2 or above the number of demonstrations.
    """
    if not 2 <= count <= len(demos):
        raise ParameterError(f"--demos {count}: {path} holds {len(demos)} demonstrations; "
                             f"give 2 to {len(demos)}")
    by_subject: dict[str, list[int]] = {}
    for i, d in enumerate(demos):
        by_subject.setdefault(d.subject, []).append(i)
    order = [idx[r] for r in range(max(len(v) for v in by_subject.values()))
             for idx in by_subject.values() if r < len(idx)]
    return [demos[i] for i in sorted(order[:count])]


def fit_promp_stage(demos_path: str | Path, output: str | Path, *, n_bases: int = 20,
                    band_k: float = 2.0, subject: str | None = None,
                    time_scale: float | None = None, duration_s: float | None = None,
                    n_demos: int | None = None) -> StageResult:
    """``exo fit-promp``: fit a ProMP (EM, eqs. 3-7) to the demonstrations of a file.

    ``subject`` (a name of the file's ``/demos`` records, e.g. ``S1``) restricts the fit to
    that person's demonstrations: his own plan (the healthy baseline of an individualized
    movement, ``make reproduce``'s grader calibration). ``time_scale`` F (or
    ``duration_s``, the mean duration in s) slows the fitted model F times
    (:meth:`exocli.promp.ProMP.time_scaled`): for demonstrations faster than the plant
    can follow (:mod:`exocli.feasibility`). ``n_demos`` fits only that many
    demonstrations, spread over the subjects (:func:`take_demonstrations`).
    """
    if time_scale is not None and duration_s is not None:
        raise ParameterError("give --time-scale or --duration, not both")
    for opt, v in (("--time-scale", time_scale), ("--duration", duration_s)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ParameterError(f"{opt} must be a positive number, not {v}")
    from exocli.demos import select_subject
    from exocli.promp import fit_promp
    from exocli.taskfile import demos_task, load_demos_and_task, slowed_task, write_task

    if n_bases < 2:
        raise ParameterError(f"--bases must be at least 2, not {n_bases}")
    if not band_k > 0:
        raise ParameterError(f"--band-k must be positive, not {band_k}")
    check_output_path(output, [demos_path])
    every, stored_task = load_demos_and_task(demos_path)
    demos = select_subject(every, subject, demos_path)
    if n_demos is not None:
        demos = take_demonstrations(demos, n_demos, demos_path)
    names = demos[0].joint_names
    try:
        model = fit_promp([(d.t, d.q, d.qd) for d in demos], names, n_bases=n_bases)
    except ExoError as e:
        raise type(e)(e.detail, demos_path) from None
    fitted_s = float(model.duration_mean)
    try:  # the demonstrations' task, stored with the plan (exocli.taskfile)
        task = demos_task(every, stored_task, demos_path,
                          model if subject is None and n_demos is None else None,
                          n_bases=n_bases)
    except ExoError as e:
        raise type(e)(e.detail, demos_path) from None
    if duration_s is not None:
        time_scale = duration_s / fitted_s
    if time_scale is not None:
        model = model.time_scaled(time_scale)
        task = slowed_task(task, every, demos_path, time_scale)
    params: dict[str, Any] = {"stage": "fit-promp", "bases": n_bases, "band_k": band_k}
    if time_scale is not None:
        params.update(time_scale=time_scale, fitted_duration_s=fitted_s)
    if subject is not None:
        params["subject"] = subject
    if n_demos is not None:
        params["demos"] = n_demos
    with McapWriter(output, inputs=[demos_path], parameters=params) as w:
        tasks = sorted({d.task for d in demos})
        write_promp(w, model, band_k, 0, {"demos": len(demos), "initial_demos": len(demos),
                                          "task": tasks[0] if len(tasks) == 1 else "mixed"})
        if task is not None:
            write_task(w, task)
    return StageResult(Path(output), w.message_count, {
        "demos": len(demos), "joints": list(names), "em_iterations": model.em_iterations,
        "em_converged": bool(model.em_converged), "duration_mean_s": model.duration_mean,
        "duration_std_s": model.duration_std})


#: Values of ``update-promp --timing`` (:func:`session_repetitions`,
#: :func:`update_promp_stage`).
TIMINGS = ("patient", "average", "plan")


def check_timing(timing: str) -> None:
    """Raise :class:`ParameterError` unless ``timing`` is one of :data:`TIMINGS`."""
    if timing not in TIMINGS:
        raise ParameterError(f"--timing must be one of {', '.join(TIMINGS)}, not {timing!r}")


@dataclass(frozen=True)
class SessionRepetition:
    """One repetition of a session, prepared for ``update-promp``.

    Attributes
    ----------
    index : int
        Demonstration (repetition) index in the file.
    demo : Demonstration
        The actual motion, re-timed for the update (see :func:`session_repetitions`).
    duration : float or None, s
        The movement duration to update with (``None``: the demo's own span).
    planned : ndarray, shape (T, n), rad, or None
        The trajectory planned for the repetition on its reference clock, phase <= 1
        (``None`` for a plain recording).
    actual : ndarray, shape (T, n), rad
        The actual angles at the same samples as ``planned``.
    t_plan : ndarray, shape (T,), s
        Reference clock of those samples.
    time_scale : float or None
        The estimated time scale (``timing="patient"`` or ``"average"``), else ``None``.
    time_scale_used : bool
        The estimate set ``duration`` (:attr:`exocli.promp.TimeScale.informative`); else
        the planned duration was kept.
    """

    index: int
    demo: Any
    duration: float | None
    planned: Any
    actual: Any
    t_plan: Any
    time_scale: float | None
    time_scale_used: bool = False


def session_repetitions(path: str | Path, model: Any, timing: str = "patient"
                        ) -> list[SessionRepetition]:
    """The repetitions of a session or recording file, prepared for the ProMP update.

    A session from ``run-session`` carries its plan on ``/plan/reference`` and its
    reference clock on ``/plan/phase``. Samples of a safe hold (the clock stands still)
    are dropped and the motion is timed by the reference clock ``t_ref``. The planned-vs-
    actual RMSE is taken on the planned movement (phase <= 1). For the update:

    * ``timing="plan"``: the motion is cut at phase 1 and is given the planned duration
      (``t_ref / phase``; the model's duration never changes);
    * ``timing="patient"`` (default) and ``"average"``: the patient's own duration is
      estimated from the whole repetition, settling time included
      (:func:`exocli.promp.estimate_time_scale` against ``model``'s mean): the motion is
      cut at that duration and the update is given it (a truncated movement updates
      only the phases it reached; what the model's duration becomes:
      :func:`update_promp_stage`). An estimate that is not informative (on a bound of
      the search, or from a trial that did not move a quarter of the model's range on
      any joint) is logged but not used: the planned duration, as for ``"plan"``.

    A plain recording (no plan) is one movement of its own duration either way.
    """
    from exocli.demos import demos_from_file
    from exocli.promp import clock_running, estimate_time_scale, planned_samples

    check_timing(timing)
    names = model.joint_names
    f = read_mcap(path, require=("/demos", "/robot/joint_state"), joint_names=names,
                  topics=("/demos", "/robot/joint_state", "/plan/reference", "/plan/phase"),
                  hint="give a session from 'exo run-session' or a recording")
    plans: dict[int, list] = {}
    for _, m in f.messages.get("/plan/reference", []):
        plans.setdefault(m["demo"], []).append(m["position"])
    clocks: dict[int, list] = {}
    for _, m in f.messages.get("/plan/phase", []):
        clocks.setdefault(m["demo"], []).append((m["t_ref"], m["phase"]))
    out = []
    for i, d in enumerate(demos_from_file(f)):
        plan = plans.get(i)
        if plan is not None and len(plan) != len(d.t):
            raise DataError(f"repetition {i}: /plan/reference has {len(plan)} samples, the "
                            f"joint state {len(d.t)}", f.path)
        plan_a = None if plan is None else np.asarray(plan, dtype=float)
        clock = clocks.get(i)
        if clock is None:
            out.append(SessionRepetition(i, d, None, plan_a, d.q, d.t, None))
            continue
        if len(clock) != len(d.t):
            raise DataError(f"repetition {i}: /plan/phase has {len(clock)} samples, the "
                            f"joint state {len(d.t)}", f.path)
        t_ref, phase = np.asarray(clock, dtype=float).T
        moving = clock_running(t_ref)  # the clock stands still in a safe hold
        planned = planned_samples(t_ref, phase)
        if np.count_nonzero(planned) < 3:
            raise DataError(f"repetition {i}: fewer than 3 samples of movement (phase "
                            "<= 1)", f.path)
        alpha, used = None, False
        pos = phase > 0
        if not np.any(pos):
            raise DataError(f"repetition {i}: /plan/phase never leaves 0", f.path)
        # the planned duration (t_ref / phase), not the span of the logged samples
        keep, duration = planned, float(np.median(t_ref[pos] / phase[pos]))
        if timing != "plan":
            ts = estimate_time_scale(model, t_ref[moving], d.q[moving])
            alpha, used = ts.alpha, ts.informative
            if used:  # else (flat cost, or on a bound of the search): the planned one
                duration = ts.duration
                keep = moving & (t_ref <= t_ref[moving][0] + duration)
        # never shorter than the samples (a phase logged with few digits can end a hair
        # after the duration it implies)
        duration = max(duration, float(t_ref[keep][-1] - t_ref[keep][0]))
        demo = replace(d, t=t_ref[keep], q=d.q[keep], qd=d.qd[keep],
                       tau_e=None if d.tau_e is None else d.tau_e[keep],
                       tau_sea=None if d.tau_sea is None else d.tau_sea[keep])
        out.append(SessionRepetition(i, demo, duration,
                                     None if plan_a is None else plan_a[planned],
                                     d.q[planned], t_ref[planned], alpha, used))
    return out


def update_promp_stage(promp_path: str | Path, session_path: str | Path, output: str | Path,
                       *, weight: float = 1.0, forgetting: float = 0.8,
                       tolerance_deg: float = 2.0, timing: str = "patient",
                       band_width: str = "fitted") -> UpdateSummary:
    """``exo update-promp``: individualize the ProMP with a session's actual motion.

    For every demonstration (repetition) of the session, the RMSE per joint between the
    trajectory planned for it and the actual motion is measured, then the model is updated
    with the actual motion (:func:`exocli.promp.update_promp`: one more trajectory of weight
    ``weight``, older ones discounted by ``forgetting``), timed as ``timing`` says
    (:func:`session_repetitions`). When the session carries no plan (a recording from
    ``exo record``), the plan is the model's mean, time-scaled by phase. ``band_width``
    (``"fitted"`` or ``"updated"``) says whether the safe band keeps the input model's
    width or follows the updated covariance (:func:`exocli.promp.update_promp`).

    The updated model's duration, by ``timing``:

    * ``"patient"`` (default): the plan is re-timed to the patient at once: after the
      updates the model is time-scaled (:meth:`exocli.promp.ProMP.time_scaled`) to the
      mean of the session's informative duration estimates, so the next session is
      planned at the tempo the patient moved at. Guided along the plan, the patient
      shows only a fraction of his own tempo (the robot keeps him near the plan's
      clock), so a duration averaged like the shape would close a few per cent of the
      gap per session (docs/decisions.md, "Timing the patient's motion");
    * ``"average"``: the estimated duration enters the model's duration as one more
      trajectory's, weighted as the shape (``forgetting``, ``weight``): the paper's
      "one more demonstration" for the duration too (``iterate --preset paper``);
    * ``"plan"``: the planned duration, unchanged.

    A session without an informative estimate leaves the duration as ``"average"`` does
    with the planned one.

    Returns
    -------
    dict
        ``{"rmse_deg": {joint: x}, "max_rmse_deg": x, "converged": bool,
        "tolerance_deg": x, "updates": k, "model_duration_s": x (the updated model's),
        "time_scale": [x per repetition] or None, "output": path}``; RMSE pooled over
        the session.
    """
    from exocli.promp import check_band_width, rmse_deg, update_promp

    if not weight > 0:
        raise ParameterError(f"--weight must be positive, not {weight}")
    if not 0 < forgetting <= 1:
        raise ParameterError(f"--forgetting must be in (0, 1], not {forgetting}")
    if not tolerance_deg > 0:
        raise ParameterError(f"--tolerance-deg must be positive, not {tolerance_deg}")
    check_timing(timing)
    check_band_width(band_width)
    check_output_path(output, [promp_path, session_path])
    loaded = load_promp(promp_path)
    model = loaded.model
    names = model.joint_names
    reps = session_repetitions(session_path, model, timing)
    sq_sum = np.zeros(len(names))
    count = 0
    records = []
    updates = loaded.updates
    for rep in reps:
        if rep.planned is None:
            r = rmse_deg(model, rep.t_plan, rep.actual)
            source = "model_mean"
        else:
            r = np.sqrt(np.mean(np.rad2deg(rep.actual - rep.planned) ** 2, axis=0))
            source = "plan"  # the trajectory planned for this session (run-session)
        sq_sum += r**2 * len(rep.t_plan)
        count += len(rep.t_plan)
        demo = rep.demo
        model = update_promp(model, demo.t, demo.q, demo.qd, weight=weight,
                             forgetting=forgetting, duration=rep.duration,
                             band_width=band_width)
        updates += 1
        records.append((updates, rep, r, source, float(model.n_trajectories)))
    tempo = [rep.duration for rep in reps
             if rep.time_scale_used and rep.duration is not None]
    if timing == "patient" and tempo:  # re-timed at once: the tempo the patient moved at
        model = model.time_scaled(float(np.mean(tempo)) / model.duration_mean)
    pooled = np.sqrt(sq_sum / count)
    with McapWriter(output, inputs=[promp_path, session_path], parameters={
            "stage": "update-promp", "weight": weight, "forgetting": forgetting,
            "tolerance_deg": tolerance_deg, "timing": timing, "band_width": band_width}) as w:
        write_promp(w, model, loaded.band_k, updates, {"weight": weight,
                                                        "forgetting": forgetting,
                                                        "timing": timing,
                                                        "band_width": band_width,
                                                        **({"initial_demos":
                                                            loaded.initial_demos}
                                                           if loaded.initial_demos else {}),
                                                        **({"task": loaded.task}
                                                           if loaded.task else {})})
        if loaded.movement is not None:  # the patient's task stays the demonstrations'
            from exocli.taskfile import write_task

            write_task(w, loaded.movement)
        for upd, rep, r, source, ntraj in records:
            msg = {"update": upd, "demo": rep.index, "name": list(names),
                   "rmse_deg": r.tolist(), "planned_from": source, "weight": weight,
                   "forgetting": forgetting, "n_trajectories": ntraj,
                   "duration_s": float(rep.duration if rep.duration is not None
                                       else rep.demo.t[-1] - rep.demo.t[0])}
            if rep.time_scale is not None:
                msg["time_scale"] = rep.time_scale
                msg["time_scale_used"] = rep.time_scale_used
            w.write("/promp/update", 0, msg)
    scales = [rep.time_scale for rep in reps]
    return {"rmse_deg": {n: float(v) for n, v in zip(names, pooled, strict=True)},
            "max_rmse_deg": float(pooled.max()), "converged": bool(pooled.max() < tolerance_deg),
            "tolerance_deg": tolerance_deg, "updates": updates,
            "model_duration_s": float(model.duration_mean),
            "time_scale": None if all(a is None for a in scales) else scales,
            "output": str(output)}


# --------------------------------------------------------------------------- grader stages

GRADER_HINT = "train one with 'exo train-grader demos.mcap -o grader.mcap'"


def _features(demos: Sequence[Demonstration], path: str | Path) -> list[np.ndarray]:
    from exocli.grader import make_features

    out = []
    for i, d in enumerate(demos):
        if d.tau_e is None:
            raise DataError(f"demonstration {i} has no /robot/interaction_torque; the grader "
                            "scores joint state and interaction torque (record it, or give "
                            "tau_<joint> columns to import-csv)", path)
        out.append(make_features(d.q, d.qd, d.tau_e))
    return out


#: Values of ``train-grader --split``.
GRADER_SPLITS = ("subjects", "demonstrations")


def demo_subjects(path: str | Path, demos: Sequence[Demonstration],
                  provenance: dict[str, Any] | None = None) -> list[str]:
    """The person behind each demonstration of a file, as ``S<k>@<seed>``.

    A session (``exo run-session --subject k-1 --seed N``) is one person throughout; a
    recording names its subjects (``S1`` ...) and its seed. The same person of the same
    seed has the same name in both, so his mean-guided and own-plan sessions are held out
    together. ``provenance``: the file's provenance record if it has been read already
    (:attr:`exocli.mcapio.McapFile.provenance`); None: read from ``path``.
    """
    prov = (read_mcap(path, topics=()).provenance if provenance is None else provenance) or {}
    params, seeds = prov.get("parameters") or {}, prov.get("seeds") or {}
    seed = seeds.get("seed", "?")
    if params.get("stage") == "run-session" and isinstance(params.get("subject"), int):
        return [f"S{params['subject'] + 1}@{seed}"] * len(demos)
    return [f"{d.subject}@{seed}" for d in demos]


def train_grader_stage(demos_path: str | Path | Sequence[str | Path], output: str | Path, *,
                       epochs: int = 150, seed: int = 0, threshold: float = 3.0,
                       state_weight: float = 0.0, torque_weight: float = 1.0,
                       split: str = "demonstrations", progress: bool = True
                       ) -> GraderSummary:
    """``exo train-grader``: train the VAE safety grader on healthy demonstrations.

    ``demos_path`` is one file or several: recordings (``exo record``, ``import-csv``)
    and/or healthy sessions (``exo run-session --patient healthy`` without a grader), whose
    repetitions are demonstrations too. Train the grader on data of the mode it will
    score: a grader for closed-loop sessions on healthy robot-guided sessions (the
    interaction torque of the impedance-guided mode is several times that of the
    transparent mode, docs/decisions.md, "Grader trained on guided sessions").

    ``split="subjects"`` (leave-subjects-out) holds a quarter of the *people*
    (:func:`demo_subjects`, chosen with the seed; :func:`exocli.grader.subject_split`) out
    of training and calibrates on them, so the threshold holds for people the grader has
    not seen; ``"demonstrations"`` holds out a quarter of the demonstrations of everyone.
    The score is scaled so that its held-out median is 0 and its held-out 99th percentile
    is ``threshold`` (:mod:`exocli.grader`). ``state_weight`` and ``torque_weight`` weigh
    the joint-state and the torque residuals in the score
    (:class:`exocli.grader.GraderConfig`). The defaults (0, 1) are the closed-loop
    session grader's: it scores how unusual the interaction torque is for the joint
    state, so a patient's own motion raises the score only through the torque it takes
    (with (1, 0.25), :class:`~exocli.grader.GraderConfig`'s transparent-mode defaults, the
    individualized motion scores *higher* than the original on damped-elbow:
    docs/decisions.md, "Grader score weights").
    """
    from exocli.demos import read_demonstrations
    from exocli.grader import SCHEMA_VERSION, GraderConfig, subject_split, train_grader
    from exocli.mcapio.models import write_model

    if epochs < 1:
        raise ParameterError(f"--epochs must be at least 1, not {epochs}")
    if not threshold > 0:
        raise ParameterError(f"--threshold must be positive, not {threshold}")
    for opt, v in (("--state-weight", state_weight), ("--torque-weight", torque_weight)):
        if not 0 <= v <= 1:
            raise ParameterError(f"{opt} must be in [0, 1], not {v}")
    if state_weight == 0 and torque_weight == 0:
        raise ParameterError("--state-weight and --torque-weight are both 0: the score "
                             "would be 0")
    if split not in GRADER_SPLITS:
        raise ParameterError(f"--split must be one of {', '.join(GRADER_SPLITS)}, not {split!r}")
    config = GraderConfig(epochs=epochs, seed=seed, threshold=threshold,
                          state_weight=state_weight, torque_weight=torque_weight)
    paths = [demos_path] if isinstance(demos_path, str | Path) else list(demos_path)
    if not paths:
        raise ParameterError("train-grader needs at least one input file")
    check_output_path(output, paths)
    demos: list[Demonstration] = []
    feats: list[np.ndarray] = []
    people: list[str] = []
    for p in paths:
        d, f = read_demonstrations(p)
        if demos and tuple(d[0].joint_names) != tuple(demos[0].joint_names):
            raise DataError(f"joints {tuple(d[0].joint_names)} differ from those of "
                            f"{paths[0]} {tuple(demos[0].joint_names)}", p)
        demos += d
        feats += _features(d, p)
        people += demo_subjects(p, d, f.provenance)
    demos_path = paths[0]
    if len(demos) < 2:
        raise DataError("the grader needs at least 2 demonstrations (one is held out for "
                        "calibration)", demos_path)
    held_out = None
    train_feats = feats
    if split == "subjects":
        if len(set(people)) < 2:
            raise DataError(f"--split subjects needs healthy data of at least 2 people; "
                            f"these files hold {len(set(people))} ({people[0]}); give more "
                            "or use --split demonstrations", demos_path)
        train_people, cal_people = subject_split(people, config.held_out_fraction, seed)
        train_feats = [f for f, who in zip(feats, people, strict=True) if who in train_people]
        held_out = [f for f, who in zip(feats, people, strict=True) if who in cal_people]
    with tqdm(total=epochs, desc="train-grader", unit="epoch", disable=bar_disable(progress),
              leave=False) as bar:
        def tick(epoch: int, val: float) -> None:
            bar.update(1)
            bar.set_postfix(val_loss=f"{val:.3f}")

        try:
            model = train_grader(train_feats, demos[0].joint_names, config, held_out=held_out,
                                 progress=tick)
        except ExoError as e:
            raise type(e)(e.detail, demos_path) from None
    if split == "subjects":
        exceed = {who: float(np.mean(model.score_features(np.concatenate(
            [f for f, p in zip(feats, people, strict=True) if p == who])) > model.threshold))
            for who in cal_people}
        model.split = {"by": "subjects", "train_subjects": train_people,
                       "calibration_subjects": cal_people, "calibration_exceedance": exceed}
    else:
        model.split = {"by": "demonstrations", "train_subjects": sorted(set(people)),
                       "calibration_subjects": sorted(set(people))}
    meta = model.metadata()
    meta.pop("train_seconds", None)  # wall time is not stored: the file stays deterministic
    arrays = model.to_arrays()
    if "stats" in arrays and arrays["stats"].shape == (2,):
        arrays["stats"] = np.array([arrays["stats"][0], 0.0])
    with McapWriter(output, inputs=paths, seeds={"seed": seed}, parameters={
            "stage": "train-grader", "epochs": epochs, "threshold": threshold,
            "split": split, "config": config.to_dict()}) as w:
        write_model(w, "grader", SCHEMA_VERSION, model.joint_names, arrays, meta)
        for i, (tr, va) in enumerate(zip(model.train_curve.tolist(), model.val_curve.tolist(),
                                         strict=True)):
            w.write("/grader/training", i * 1_000_000_000, {"epoch": i + 1, "train_loss": tr,
                                                           "val_loss": va})
    return {"output": str(output), "demos": len(demos), "joints": list(model.joint_names),
            "held_out_samples": model.n_held_out_samples,
            "train_samples": model.n_train_samples,
            "held_out_exceed_fraction": model.held_out_exceed_fraction,
            "threshold": model.threshold, "e_median": model.e_median,
            "e_quantile": model.e_quantile, "best_epoch": model.best_epoch,
            "train_seconds": model.train_seconds, "split": cast("GraderSplit", model.split)}


def load_grader(path: str | Path, joint_names: Sequence[str] | None = None) -> Any:
    """Read a grader written by ``train-grader`` (refuses another joint set)."""
    from exocli.errors import ModelError
    from exocli.grader import SCHEMA_VERSION, GraderModel
    from exocli.mcapio.models import read_model

    f = read_mcap(path, topics=())
    stored = read_model(f, "grader", SCHEMA_VERSION, joint_names, hint=GRADER_HINT)
    try:
        return GraderModel.from_arrays(stored.arrays, joint_names=joint_names)
    except ExoError as e:
        raise ModelError(f"the grader cannot be loaded: {e.detail}", f.path) from None


def grade_stage(recording: str | Path, grader_path: str | Path, output: str | Path
                ) -> GradeSummary:
    """``exo grade``: score every sample of a recording with a trained grader.

    Writes ``/grader/score`` (s, w(s), safe) next to a copy of the recording's joint state
    and returns the fraction of samples outside the safe region and score percentiles,
    overall and per demonstration.
    """
    from exocli.demos import load_demonstrations
    from exocli.impedance import WeightingFunction

    check_output_path(output, [recording, grader_path])
    demos = load_demonstrations(recording)
    grader = load_grader(grader_path)
    names = demos[0].joint_names
    if tuple(grader.joint_names) != tuple(names):
        from exocli.errors import ModelError

        raise ModelError(f"the grader is for joints {list(grader.joint_names)}, the recording "
                         f"has {list(names)}", grader_path)
    feats = _features(demos, recording)
    weight = WeightingFunction()
    per_demo: list[dict[str, JSON]] = []
    all_s = []
    with McapWriter(output, inputs=[recording, grader_path], parameters={
            "stage": "grade", "threshold": grader.threshold}) as w:
        start = 0
        for i, (d, x) in enumerate(zip(demos, feats, strict=True)):
            s = grader.score_features(x)
            ws = cast("np.ndarray", weight(s))  # eq. 17 elementwise: an array of w
            write_demonstration(w, i, d, start)
            for tt, si, wi in zip(d.t.tolist(), s.tolist(), ws.tolist(), strict=True):
                w.write("/grader/score", start + int(round(tt * 1e9)),
                        {"demo": i, "t": tt, "s": si, "w": wi, "safe": si < grader.threshold})
            start = next_start_ns(start, d.t)
            all_s.append(s)
            per_demo.append({"demo": i, "subject": d.subject, "wearer": d.wearer,
                             "outside_fraction": float(np.mean(s >= grader.threshold)),
                             "median": float(np.median(s))})
    s_all = np.concatenate(all_s)
    return {"output": str(output), "samples": int(s_all.size), "threshold": grader.threshold,
            "outside_fraction": float(np.mean(s_all >= grader.threshold)),
            "percentiles": {f"p{q}": float(np.percentile(s_all, q)) for q in (1, 50, 90, 99)},
            "max": float(s_all.max()), "mean_w": float(np.mean(weight(s_all))),
            "demos": per_demo}


# --------------------------------------------------------------------------- friction stage

FRICTION_HINT = "identify one with 'exo identify-friction promp.mcap -o friction.mcap'"
FRICTION_FORMAT = 1
FRICTION_LAWS = ("pe", "rls", "gradient")


def promp_reference(model: Any, dt: float, blend_s: float = 0.5
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One closed period of the ProMP mean at step ``dt``: ``q_f, q_f', q_f''``, (T, n).

    Demonstrations need not end where they started: the mean's mismatch at the wrap (the
    period's end, extrapolated one step, against its start: position ``d_p``, velocity
    ``d_v``, acceleration ``d_a``) is removed by subtracting ``d_p h_0(t / P)`` over the
    whole period ``P`` and ``d_v b h_1(u) + d_a b^2 h_2(u)`` over its last ``b = blend_s``
    seconds (``u`` from 0 to 1 there), with the quintics ``h_0 = 10 u^3 - 15 u^4 + 6 u^5``,
    ``h_1 = -4 u^3 + 7 u^4 - 3 u^5``, ``h_2 = (u^3 - 2 u^4 + u^5) / 2`` (zero with their
    first two derivatives at 0; at 1 each carries one of value, slope and curvature): the
    repeated reference is continuous in position, velocity and acceleration, and moves
    from the mean by at most ``|d_p| + 0.1 |d_v| + 0.0044 |d_a|`` (rad; ``b`` = 0.5 s).
    """
    dur = float(model.duration_mean)
    t = np.arange(0.0, dur, dt)
    q, qd = model.mean_trajectory(t)
    q, qd = q.copy(), qd.copy()
    qdd = np.gradient(qd, dt, axis=0)
    P = t.size * dt  # the next period starts at t = P
    d_p = q[-1] + qd[-1] * dt + 0.5 * qdd[-1] * dt * dt - q[0]
    d_v = qd[-1] + qdd[-1] * dt - qd[0]
    d_a = qdd[-1] - qdd[0]
    z = (t / P)[:, None]
    q -= d_p * (10 * z**3 - 15 * z**4 + 6 * z**5)
    qd -= d_p * (30 * z**2 - 60 * z**3 + 30 * z**4) / P
    b = min(float(blend_s), 0.5 * P)
    u = np.clip((t - (P - b)) / b, 0.0, None)[:, None]
    q -= d_v * b * (-4 * u**3 + 7 * u**4 - 3 * u**5) + d_a * b * b * (
        0.5 * u**3 - u**4 + 0.5 * u**5)
    qd -= d_v * (-12 * u**2 + 28 * u**3 - 15 * u**4) + d_a * b * (
        1.5 * u**2 - 4 * u**3 + 2.5 * u**4)
    return q, qd, np.gradient(qd, dt, axis=0)


def identify_friction_stage(promp_path: str | Path, output: str | Path, *,
                            plant_path: str | Path | None = None, duration_s: float = 120.0,
                            seed: int = 0, law: str = "pe", gain_scale: float | None = None,
                            progress: bool = True) -> FrictionSummary:
    """``exo identify-friction``: disturbance learning on the arm with no wearer (eq. 15).

    The plant tracks the ProMP mean trajectory, repeated (the persistently exciting
    ``q_f``), while the adaptive law learns the friction parameters, until the estimated
    curves settle or ``duration_s`` of simulated time ends; then the same trajectory runs
    once with the learned compensation and once without (Figs. 5-6).

    Laws (:mod:`exocli.friction`): ``pe`` (default) fits the curve to the friction torque
    seen by the SEA and the robot model (prediction error); ``rls`` is eq. 15 with a
    least-squares gain; ``gradient`` is eq. 15 as printed, ``Gamma = gain_scale *
    diag(1, 0.5, 0.5)``.
    """
    from exocli.friction import (
        AdaptiveFrictionLaw,
        PredictionErrorFrictionLaw,
        RecursiveLeastSquaresFrictionLaw,
    )
    from exocli.mcapio.models import write_model
    from exocli.sim.identification import identify_friction
    from exocli.sim.params import DEFAULT_PLANT, load_plant

    if law not in FRICTION_LAWS:
        raise ParameterError(f"--law must be one of {', '.join(FRICTION_LAWS)}, not '{law}'")
    if not duration_s > 0:
        raise ParameterError(f"--duration must be positive, not {duration_s}")
    if gain_scale is not None and not gain_scale > 0:
        raise ParameterError(f"--gain-scale must be positive, not {gain_scale}")
    inputs = [promp_path] + ([plant_path] if plant_path is not None else [])
    check_output_path(output, inputs)
    params = load_plant(plant_path)
    names = params.active_names
    model = load_promp(promp_path, joint_names=names).model
    q_f, qd_f, qdd_f = promp_reference(model, params.dt)
    check_reference(params, cast("NDArray[np.float64]", np.arange(len(q_f)) * params.dt),
                    q_f, qd_f, qdd_f,
                    what=f"{promp_path}: the ProMP mean (the identification reference)")
    adaptive: AdaptiveFrictionLaw | RecursiveLeastSquaresFrictionLaw | PredictionErrorFrictionLaw
    if law == "gradient":
        kw: dict[str, Any] = {} if gain_scale is None else {"gain_scale": gain_scale}
        adaptive = AdaptiveFrictionLaw(names, **kw)
    elif gain_scale is not None:
        raise ParameterError("--gain-scale applies to --law gradient only")
    elif law == "rls":
        adaptive = RecursiveLeastSquaresFrictionLaw(names)
    else:
        adaptive = PredictionErrorFrictionLaw(names)
    with tqdm(total=round(duration_s), desc="identify-friction", unit="sim s",
              disable=bar_disable(progress), leave=False) as bar:
        def tick(sim_s: float) -> None:
            bar.update(max(0, round(sim_s) - bar.n))

        try:
            res = identify_friction(params, q_f, qd_f, qdd_f, duration_s=duration_s,
                                    law=adaptive, seed=seed, progress=tick)
        except ExoError as e:
            raise type(e)(e.detail, promp_path) from None
    plant_file = Path(plant_path) if plant_path is not None else DEFAULT_PLANT
    nl = list(names)
    with McapWriter(output, inputs=inputs, seeds={"seed": seed}, parameters={
            "stage": "identify-friction", "duration_s": duration_s, "law": law,
            "gain_scale": gain_scale, "plant": str(plant_path) if plant_path else "default",
            "settings": res.settings}) as w:
        w.add_attachment("plant.toml", "application/toml", plant_file.read_bytes())
        write_model(w, "friction", FRICTION_FORMAT, names, {"psi": res.psi,
                                                            "eps": np.array(res.eps)}, {
            "law": law, "converged": bool(res.converged),
            "curve_settled": bool(res.curve_settled), "tracking_ok": bool(res.tracking_ok),
            "converged_at_s": res.converged_at_s, "sim_time_s": res.sim_time_s,
            "velocity_range": res.velocity_range.tolist(),
            "mae_with_rad": res.mae_with.tolist(), "mae_without_rad": res.mae_without.tolist()})
        for t, psi in zip(res.history_t.tolist(), res.history_psi, strict=True):
            w.write("/friction/estimate", int(round(t * 1e9)), {
                "t": t, "name": nl, "a": psi[:, 0].tolist(), "b": psi[:, 1].tolist(),
                "c": psi[:, 2].tolist()})
        for t, ch in zip(res.check_t.tolist(), res.curve_change, strict=True):
            w.write("/friction/check", int(round(t * 1e9)),
                    {"t": t, "name": nl, "curve_change": ch.tolist()})
        start = int(round(res.sim_time_s * 1e9)) + 1_000_000_000
        for run, q in (("with", res.track_q_with), ("without", res.track_q_without)):
            for i, t in enumerate(res.track_t.tolist()):
                w.write("/friction/tracking", start + int(round(t * 1e9)), {
                    "run": run, "t": t, "name": nl, "reference": res.track_q_f[i].tolist(),
                    "position": q[i].tolist(), "error": (q[i] - res.track_q_f[i]).tolist()})
            start += int(round((res.track_t[-1] + 1.0) * 1e9))
    return {
        "params": {n: {"a": float(p[0]), "b": float(p[1]), "c": float(p[2])}
                   for n, p in zip(names, res.psi, strict=True)},
        "converged": bool(res.converged), "converged_at_s": res.converged_at_s,
        "curve_settled": bool(res.curve_settled), "tracking_ok": bool(res.tracking_ok),
        "tracking_max_error_rad": float(res.tracking_max_error_rad),
        "sim_time_s": res.sim_time_s, "wall_time_s": res.wall_time_s,
        "tracking_error_rad": {"with": float(res.mae_with_overall),
                               "without": float(res.mae_without_overall)},
        "tracking_error_per_joint_rad": {
            n: {"with": float(a), "without": float(b)}
            for n, a, b in zip(names, res.mae_with, res.mae_without, strict=True)},
        "law": law, "output": str(output)}


def load_friction(path: str | Path, joint_names: Sequence[str] | None = None) -> Any:
    """Read the friction model of ``identify-friction`` as a :class:`FrictionModel`."""
    from exocli.errors import ModelError
    from exocli.friction import FrictionModel
    from exocli.mcapio.models import read_model

    f = read_mcap(path, topics=())
    stored = read_model(f, "friction", FRICTION_FORMAT, joint_names, hint=FRICTION_HINT)
    psi, eps = stored.arrays.get("psi"), stored.arrays.get("eps")
    if psi is None or eps is None or psi.shape != (len(stored.joint_names), 3) \
            or eps.shape != () or not float(eps) > 0:
        raise ModelError("the friction model's arrays are corrupt or incomplete", f.path)
    return FrictionModel(stored.joint_names, psi, float(eps))


# --------------------------------------------------------------------------- session stage


def check_plan(params: Any, loaded: LoadedProMP, friction: Any) -> None:
    """Refuse a session plan (the ProMP mean at its mean duration) the plant cannot follow.

    Parameters
    ----------
    params : exocli.sim.params.PlantParams
    loaded : LoadedProMP
    friction : exocli.friction.FrictionModel
        The identified friction.

    Raises
    ------
    exocli.feasibility.FeasibilityError
        Range, velocity or motor torque out of the plant's limits (:mod:`exocli.feasibility`).
    """
    t = np.arange(0.0, float(loaded.model.duration_mean), 0.01)
    q, qd = loaded.model.mean_trajectory(t)
    check_reference(params, t, q, qd, np.gradient(qd, t, axis=0), friction=friction,
                    torque_every=1, what=f"{loaded.path}: the ProMP mean (the session's plan)")


#: Settings that sessions run by another command (``exo iterate``) take when they are not
#: given: ``{"next_ns": int or None, "live": LiveOptions or None}`` (:func:`session_defaults`).
_SESSION_DEFAULTS: ContextVar[dict[str, Any] | None] = ContextVar("exo_session_defaults",
                                                                  default=None)


@contextmanager
def session_defaults(start_time: str | None = None, live: LiveOptions | None = None
                     ) -> Iterator[None]:
    """Run the sessions of a command inside with a start time and a live view.

    ``exo iterate --start-time T`` places its sessions one after another from ``T`` (each
    starts where the previous one ended), so the run's files line up on one timeline;
    ``--live`` serves every session while it runs.

    Parameters
    ----------
    start_time : str, optional
        ``now`` or an ISO-8601 date-time (:func:`exocli.mcapio.foxglove.parse_start_time`).
    live : exocli.live.LiveOptions, optional
    """
    from exocli.mcapio import foxglove as fox

    t0 = fox.parse_start_time(start_time) if start_time is not None else None
    token = _SESSION_DEFAULTS.set({"next_ns": t0, "live": live})
    try:
        yield
    finally:
        _SESSION_DEFAULTS.reset(token)


def run_session_stage(promp_path: str | Path, grader_path: str | Path | None,
                      friction_path: str | Path, patient: str | Path, output: str | Path, *,
                      repetitions: int = 1, seed: int = 0, plant_path: str | Path | None = None,
                      subject: int = 0, first_repetition: int = 0, adjust: bool = True,
                      mpc_solver: str = "daqp", progress: bool = True,
                      planner_address: str | None = None,
                      secret_file: str | Path | None = None,
                      planner_timeout_s: float = 0.01, start_time: str | None = None,
                      live: LiveOptions | None = None, task: str = "plan"
                      ) -> SessionSummary:
    """``exo run-session``: the closed loop with a simulated patient (eqs. 8-19).

    The ProMP mean is the planned trajectory; every MPC tick (100 Hz) the grader scores
    the patient's state and the MPC adjusts the reference inside the safe band; the
    variable impedance controller (1 kHz) tracks it with ``w(s)``; the safety supervisor
    enforces the limits. Returns the session summary (also stored in the file as the
    metadata record ``exo.session.summary``).

    Parameters
    ----------
    grader_path : path or None
        None: no grader (:class:`exocli.grader.NoGrader`, score 0, ``w = w(0)``) -- the
        healthy calibration sessions a session grader is trained on.
    subject, first_repetition : int
        The simulated person is ``(seed, subject)``; repetition ``r`` of the session is
        his trial ``first_repetition + r`` (trial-to-trial variation). The sensor-noise
        seed of repetition ``r`` is ``seed + first_repetition + r``.
    adjust : bool
        False: no MPC, the reference is the ProMP mean (the baseline).
    start_time : str, optional
        ``now`` or an ISO-8601 date-time: the log time of the session's start
        (:func:`exocli.mcapio.foxglove.parse_start_time`); None: 0, as before.
    live : exocli.live.LiveOptions, optional
        Also serve the session over the Foxglove WebSocket protocol while it runs
        (:mod:`exocli.live`); the file is the same.
    task : str
        What the simulated patient intends (:func:`exocli.sim.tasks.session_task`):
        ``plan`` (default, the plan's task), ``mean`` (the plan's mean movement) or a
        built-in task name.
    """
    import json

    from exocli.grader import NoGrader
    from exocli.mcapio import foxglove as fox
    from exocli.sim.params import load_plant
    from exocli.sim.patients import PROFILE_DIR, Patient, load_profile
    from exocli.sim.session import run_session
    from exocli.sim.tasks import session_task

    if repetitions < 1:
        raise ParameterError(f"--repetitions must be at least 1, not {repetitions}")
    if subject < 0:
        raise ParameterError(f"--subject must be at least 0, not {subject}")
    if first_repetition < 0:
        raise ParameterError(f"--first-repetition must be at least 0, not {first_repetition}")
    inputs: list[str | Path] = [promp_path, friction_path]
    if grader_path is not None:
        inputs.insert(1, grader_path)
    if plant_path is not None:
        inputs.append(plant_path)
    check_output_path(output, inputs)
    params = load_plant(plant_path)
    names = params.active_names
    profile = load_profile(patient, names)
    if Path(profile.source).resolve().parent != PROFILE_DIR:
        inputs.append(Path(profile.source))
    loaded = load_promp(promp_path, joint_names=names)
    grader = NoGrader(names) if grader_path is None else load_grader(grader_path,
                                                                     joint_names=names)
    friction = load_friction(friction_path, joint_names=names)
    check_plan(params, loaded, friction)
    task, task_def = session_task(loaded.model, loaded.task, task, loaded.path,
                                  loaded.movement)
    t0 = fox.parse_start_time(start_time)
    defaults = _SESSION_DEFAULTS.get()
    if defaults is not None:
        if start_time is None and defaults["next_ns"] is not None:
            t0, start_time = defaults["next_ns"], "given"
        live = live if live is not None else defaults["live"]

    def wearer(rep: int) -> Any:
        return Patient(subject, task_def, seed=seed, repetition=first_repetition + rep,
                       joint_names=names, profile=profile)

    wearer.profile = profile  # type: ignore[attr-defined]  # named in the session info
    remote = None
    if planner_address is not None:
        from exocli.runtime.service import RemotePlanner
        from exocli.serve import read_secret
        from exocli.sim.session import session_config

        cfg = session_config(params, planner_timeout_s=planner_timeout_s)
        remote = RemotePlanner(planner_address, names, cfg.dt, cfg.mpc_every,
                               secret=read_secret(secret_file), timeout_s=cfg.planner_timeout_s)
        why = None
        if remote.welcome["adjust"] != adjust:
            why = (f"runs with the MPC {'on' if remote.welcome['adjust'] else 'off'}; give "
                   "run-session the same --mpc/--no-mpc as exo serve")
        elif abs(remote.welcome["duration"] - float(loaded.model.duration_mean)) > 1e-9:
            why = (f"plans with a ProMP of mean duration {remote.welcome['duration']:.4f} s, "
                   f"this robot's is {float(loaded.model.duration_mean):.4f} s; give exo serve "
                   "and run-session the same --promp")
        if why is not None:
            remote.close()
            raise ParameterError(f"the planner at {planner_address} {why}")
    server = None
    try:
        if live is not None:
            from exocli.live import LiveSession

            server = LiveSession(live, params, names, t0,
                                 float(getattr(grader, "threshold", math.inf)))
        with tqdm(total=repetitions, desc="run-session", unit="rep", disable=bar_disable(progress),
                  leave=False) as bar:
            log = run_session(params, loaded.model, grader, friction, wearer,
                              repetitions=repetitions, seed=seed + first_repetition,
                              band_k=loaded.band_k, mpc_solver=mpc_solver, adjust=adjust,
                              progress=lambda done, total: bar.update(1), planner=remote,
                              on_sample=None if server is None else server.on_sample)
    except BaseException:
        if server is not None:
            server.close()
        raise
    finally:
        if remote is not None:
            remote.close()
    summary = log.summary()
    with McapWriter(output, inputs=inputs, seeds={"seed": seed}, parameters={
            "stage": "run-session", "patient": profile.name, "repetitions": repetitions,
            "subject": subject, "first_repetition": first_repetition,
            "grader": "none" if grader_path is None else "file", "mpc": adjust,
            "mpc_solver": mpc_solver, "planner": planner_address or "in-process",
            "task": task,
            "plant": str(plant_path) if plant_path else "default",
            **({"start_time": fox.iso_time(t0)} if start_time is not None else {})}) as w:
        w.add_metadata(fox.TIME_METADATA, fox.time_metadata(t0))
        if server is not None:
            w.tee = server.tee  # what was not streamed during the run goes out now
        try:
            _write_session(w, log, profile.name, task, float(loaded.model.duration_mean),
                           plant=params, start_ns=t0)
        finally:
            if server is not None:
                server.close()
        w.add_metadata("exo.session.summary", {"json": json.dumps(_jsonable(summary))})
    if defaults is not None and defaults["next_ns"] is not None:
        end = t0
        for rep in log.repetitions:
            end = next_start_ns(end, rep.t)
        defaults["next_ns"] = end  # the next session of the run starts here
    return cast("SessionSummary", {**_jsonable(summary), "output": str(output)})


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _write_session(w: McapWriter, log: Any, patient: str, task: str, duration: float,
                   *, plant: Any = None, start_ns: int = 0) -> None:
    """All channels of a closed-loop session (one demo per repetition).

    ``duration`` is the ProMP mean duration (s): ``/plan/phase`` carries ``t_ref / duration``.
    ``plant`` (PlantParams): also the robot descriptions, the adjusted reference as joint
    states and the safety events as ``foxglove.Log`` (:mod:`exocli.mcapio.foxglove`);
    ``start_ns``: log time of the first repetition's start, ns.
    """
    from exocli.mcapio import foxglove as fox

    names = tuple(log.joint_names)
    start = start_ns
    descriptions = fox.robot_descriptions(plant, adjusted=True) if plant is not None else []
    for k, rep in enumerate(log.repetitions):
        for topic, data in descriptions:
            w.write_encoded(topic, start, data)
        demo = Demonstration(joint_names=names, t=rep.t, q=rep.q, qd=rep.qd,
                             tau_e=rep.tau_e_hat, tau_sea=rep.tau_sea, subject="patient",
                             repetition=k, task=task, source="sim", wearer=patient)
        write_demonstration(w, k, demo, start)
        write_series(w, "/robot/motor_command", k, start, rep.t, names,
                     {"u": rep.u, "saturated": rep.saturated})
        write_series(w, "/plan/reference", k, start, rep.t, names,
                     {"position": rep.q_ref, "velocity": rep.qd_ref})
        write_series(w, "/plan/adjusted", k, start, rep.t, names,
                     {"position": rep.q_d, "velocity": rep.qd_d})
        if plant is not None:
            write_foxglove_joint_states(fox.Retopic(w, "/foxglove/adjusted_joint_states"),
                                        start, rep.t, names, rep.q_d, rep.qd_d)
        for tt, tr in zip(rep.t.tolist(), np.asarray(rep.t_ref).tolist(), strict=True):
            w.write("/plan/phase", start + int(round(tt * 1e9)),
                    {"demo": k, "t": tt, "t_ref": tr, "phase": tr / duration})
        write_series(w, "/plan/band", k, start, rep.t, names,
                     {"lower": rep.band_lo, "upper": rep.band_hi})
        write_series(w, "/control/impedance_error", k, start, rep.t, names,
                     {"torque": rep.impedance_error})
        write_series(w, "/sim/joint_state", k, start, rep.t, names,
                     {"position": rep.q_true, "velocity": rep.qd_true})
        write_series(w, "/sim/interaction_torque", k, start, rep.t, names,
                     {"torque": rep.tau_e_true})
        thr = float(log.info.get("score_threshold", math.inf))  # the grader's (inf: none)
        for tt, si, wi in zip(rep.t.tolist(), np.asarray(rep.s).tolist(),
                              np.asarray(rep.w).tolist(), strict=True):
            w.write("/grader/score", start + int(round(tt * 1e9)),
                    {"demo": k, "t": tt, "s": si, "w": wi, "safe": si < thr})
        for tt, st, us, inb in zip(np.asarray(rep.mpc_t).tolist(), list(rep.mpc_status),
                                   np.asarray(rep.mpc_time_us).tolist(),
                                   np.asarray(rep.mpc_in_band).tolist(), strict=True):
            w.write("/mpc/status", start + int(round(tt * 1e9)),
                    {"demo": k, "t": tt, "status": str(st), "solve_time_us": us,
                     "in_band": bool(inb)})
        if rep.score_forecast is not None:  # a remote planner's session has none
            for tt, tr, lead, sh, sp in np.asarray(rep.score_forecast).tolist():
                w.write("/mpc/score_forecast", start + int(round(tt * 1e9)),
                        {"demo": k, "t": tt, "t_ref": tr, "lead_s": lead, "s_hat": sh,
                         "s_hat_pred": sp})
        for ev in rep.events:
            tt = float(ev["t"])
            ns = start + int(round(tt * 1e9))
            msg = {"demo": k, "t": tt, "kind": str(ev["kind"]),
                   "joint": None if ev.get("joint") is None else str(ev["joint"]),
                   "detail": str(ev.get("detail", ""))}
            w.write("/safety/events", ns, msg)
            if plant is not None:
                w.write("/safety/log", ns, fox.log_message(ns, k, msg))
        start = next_start_ns(start, rep.t)
