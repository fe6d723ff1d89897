"""``exo cohort``: a study of many patients, seeds and learning settings, on Ray.

A *study spec* (TOML, docs/cohort.md) names the models, the patients (shipped profiles,
profile files and a *population* of profiles drawn from stated distributions), the
seeds and a grid of ``exo iterate`` settings. Every combination is a *cell*: one
:func:`exocli.runs.iterate` run to convergence, then the paper's Fig. 10 comparison of
the original and the individualized model on new trials of the same patient
(:func:`exocli.report.compare_models`, or the whole :func:`exocli.report.make_report`
with ``report = true``). Cells run as Ray tasks (:func:`run_study`)::

    DIR/
        study.json          the resolved spec and the list of its cells
        models/             models made by the stages ([models.make]) and models.json
        patients/           the population's drawn profiles (pop-000.toml, ...)
        cells/<cell>/       one finished cell: cell.json, run/ (iterate), report/
        cells/.<cell>.partial/   a cell being run (renamed to cells/<cell> when done)
        cells.csv           one row per finished cell
        summary.md          per-setting statistics with bootstrap 95 % intervals
        figures/            iterations per setting, Fig. 10 before/after scatter

A cell's directory name ends with a hash of everything its result depends on (models'
and profile's SHA-256, seed, settings), so a re-run skips every finished cell and runs
the others; a cell's work directory is locked (``flock``) while a worker runs it and
``iterate`` resumes inside it, so a cell whose worker died is redone by the Ray task
retry (``max_retries``) or by the next run of the driver, with the same result: every
stage is deterministic given its inputs and seed. Only ``mpc_p99_us`` and
``cell_wall_s`` (:data:`TIMING_COLUMNS`) are measurements of the machine and differ
from run to run.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import socket
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeAlias, TypedDict, cast

import numpy as np

from exocli.errors import ExoError, InputFileError, OutputFileError, ParameterError

#: A value of the JSON records a study reads and writes (``study.json``, ``cell.json``,
#: the rows of ``cells.csv``).
JSONValue: TypeAlias = "str | int | float | bool | None | list[JSONValue] | dict[str, JSONValue]"

#: Format tag of ``study.json`` and ``cell.json``.
STUDY_FORMAT = "exo.cohort/1"
#: Columns of ``cells.csv`` that are wall-clock times, not results (they differ between runs).
TIMING_COLUMNS = ("mpc_p99_us", "cell_wall_s")
#: The ``exo iterate`` options a spec may set (``[settings]``) or vary (``[grid]``), with
#: their defaults (those of ``make reproduce``: forgetting 0.8, stop window 3).
SETTING_DEFAULTS: dict[str, Any] = {
    "max_iterations": 100, "tolerance_deg": 2.0, "stop_window": 3, "forgetting": 0.8,
    "band_width": "fitted", "timing": "patient", "weight": 1.0, "repetitions": 1,
    "subject": 0, "mpc_solver": "daqp", "compare_trials": 5}
#: What a population may draw (besides ``joints.<joint>.<key>``, the joint keys of a
#: profile, and the ``spasm`` table).
POPULATION_SCALARS = ("slowness", "arm_support")
JOINT_KEYS = ("range_scale", "offset", "strength", "extra_damping", "spasticity",
              "spasticity_threshold", "tremor_amplitude", "tremor_frequency")
SPASM_KEYS = ("t", "duration", "torque")
#: Ray task retries of a cell whose worker process died (``max_retries``).
CELL_RETRIES = 3


class CellFailedError(ExoError):
    """One or more cells of a study failed; the finished ones are kept."""


# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Distribution:
    """A population parameter: a fixed number, ``{uniform = [lo, hi]}`` or
    ``{choice = [a, b, ...]}``.

    Parameters
    ----------
    kind : str
        ``fixed``, ``uniform`` or ``choice``.
    values : tuple of float
        The number; the bounds; the choices.
    """

    kind: str
    values: tuple[float, ...]

    def draw(self, rng: np.random.Generator) -> float:
        """One value; every kind draws exactly one number from ``rng`` (aligned streams)."""
        u = float(rng.random())
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            lo, hi = self.values
            return round(lo + (hi - lo) * u, 6)
        return self.values[min(int(u * len(self.values)), len(self.values) - 1)]

    def extremes(self) -> tuple[float, ...]:
        """The values that bound what :meth:`draw` can give (range checks)."""
        return self.values


@dataclass(frozen=True)
class SpasmSpec:
    """A population's spasm: with ``probability``, one spasm event on ``joint``."""

    probability: float
    joint: str
    t: Distribution
    duration: Distribution
    torque: Distribution


@dataclass(frozen=True)
class PopulationSpec:
    """Virtual patients whose profile parameters are drawn (``[patients.population]``).

    Patient ``i`` draws from ``numpy.random.default_rng([seed, i])``, in a fixed order, so
    the first patients of a larger population are the patients of a smaller one.
    """

    count: int
    seed: int
    name: str = "pop"
    base: str = "healthy"
    scalars: dict[str, Distribution] = field(default_factory=dict)
    joints: dict[str, dict[str, Distribution]] = field(default_factory=dict)
    spasm: SpasmSpec | None = None


@dataclass(frozen=True)
class MakeModels:
    """``[models.make]``: make the models with the stages (as ``make reproduce`` does)."""

    seed: int = 0
    subjects: int = 3
    repetitions: int = 7
    healthy_repetitions: int = 7
    friction_duration_s: float = 120.0
    epochs: int = 150
    bases: int = 20


@dataclass(frozen=True)
class ModelsSpec:
    """The models every cell uses: files, or ``make`` (made into ``DIR/models``)."""

    promp: Path | None = None
    grader: Path | None = None
    friction: Path | None = None
    plant: Path | None = None
    use_grader: bool = True
    make: MakeModels | None = None


@dataclass(frozen=True)
class StudySpec:
    """A cohort study (docs/cohort.md has the TOML format)."""

    name: str
    source: Path
    models: ModelsSpec
    profiles: tuple[str, ...]
    profile_files: tuple[Path, ...]
    population: PopulationSpec | None
    seeds: tuple[int, ...]
    settings: dict[str, Any]
    grid: dict[str, tuple[Any, ...]]
    report: bool = False
    bootstrap: int = 2000
    bootstrap_seed: int = 0

    def setting_list(self) -> list[dict[str, JSONValue]]:
        """Every combination of the grid, each with the fixed settings (grid order)."""
        keys = list(self.grid)
        out = []
        for combo in itertools.product(*(self.grid[k] for k in keys)):
            out.append({**SETTING_DEFAULTS, **self.settings, **dict(zip(keys, combo,
                                                                        strict=True))})
        return out


def _err(where: str, message: str, spec: Path) -> ParameterError:
    return ParameterError(f"{where}: {message}", spec)


def _table(data: Mapping[str, Any], key: str, spec: Path, where: str = "") -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise _err(where + key, "must be a table", spec)
    return value


def _known(data: Mapping[str, Any], known: Iterable[str], where: str, spec: Path) -> None:
    known = list(known)
    for key in data:
        if key not in known:
            raise _err(where or "spec", f"unknown key '{key}'; known keys: "
                       f"{', '.join(known)}", spec)


def _int(value: Any, where: str, spec: Path, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise _err(where, f"must be an integer of at least {lo}, not {value!r}", spec)
    return int(value)


def _num(value: Any, where: str, spec: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value):
        raise _err(where, f"must be a number, not {value!r}", spec)
    return float(value)


def _distribution(value: Any, where: str, spec: Path) -> Distribution:
    if isinstance(value, dict):
        if len(value) != 1 or next(iter(value)) not in ("uniform", "choice"):
            raise _err(where, "give a number, {uniform = [lo, hi]} or {choice = [a, b, ...]}"
                       f", not {value!r}", spec)
        kind, vals = next(iter(value.items()))
        if not isinstance(vals, list) or not vals:
            raise _err(where, f"{kind} needs a non-empty list of numbers", spec)
        nums = tuple(_num(v, where, spec) for v in vals)
        if kind == "uniform" and (len(nums) != 2 or not nums[0] <= nums[1]):
            raise _err(where, f"uniform needs [lo, hi] with lo <= hi, not {vals!r}", spec)
        return Distribution(kind, nums)
    return Distribution("fixed", (_num(value, where, spec),))


def _resolve(base: Path, value: Any, where: str, spec: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise _err(where, f"must be a path, not {value!r}", spec)
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p)


def _parse_models(data: dict[str, Any], spec: Path) -> ModelsSpec:
    base = spec.parent
    _known(data, ("dir", "promp", "grader", "friction", "plant", "make"), "models", spec)
    make = None
    if "make" in data:
        m = data["make"]
        if m is True:
            m = {}
        if not isinstance(m, dict):
            raise _err("models.make", "must be a table of stage settings or true", spec)
        fields = MakeModels.__dataclass_fields__
        _known(m, fields, "models.make", spec)
        vals: dict[str, Any] = {}
        for k, v in m.items():
            if k == "friction_duration_s":
                vals[k] = _num(v, f"models.make.{k}", spec)
                if vals[k] <= 0:
                    raise _err(f"models.make.{k}", "must be positive", spec)
            else:
                vals[k] = _int(v, f"models.make.{k}", spec, lo=0 if k == "seed" else 1)
        make = MakeModels(**vals)
        if any(k in data for k in ("dir", "promp", "grader", "friction")):
            raise _err("models", "give either make or model files (dir, promp, grader, "
                       "friction), not both", spec)
    plant = _resolve(base, data["plant"], "models.plant", spec) if "plant" in data else None
    if make is not None:
        return ModelsSpec(plant=plant, make=make)
    if not data:
        raise _err("models", "no models: give dir = \"out\" (promp.mcap, grader.mcap, "
                   "friction.mcap of make reproduce), the files, or [models.make]", spec)
    d = _resolve(base, data["dir"], "models.dir", spec) if "dir" in data else None
    files: dict[str, Path | None] = {}
    use_grader = True
    for role in ("promp", "grader", "friction"):
        if role == "grader" and data.get("grader") is False:
            use_grader, files[role] = False, None
            continue
        if role in data:
            files[role] = _resolve(base, data[role], f"models.{role}", spec)
        elif d is not None:
            files[role] = d / f"{role}.mcap"
        else:
            raise _err(f"models.{role}", "missing: give it, or models.dir", spec)
    for role, p in files.items():
        if p is not None and not p.is_file():
            raise InputFileError(f"no such {role} file (models.{role} of {spec}); make the "
                                 "models with 'make reproduce', or give [models.make]", p)
    if plant is not None and not plant.is_file():
        raise InputFileError(f"no such plant file (models.plant of {spec})", plant)
    return ModelsSpec(promp=files["promp"], grader=files["grader"],
                      friction=files["friction"], plant=plant, use_grader=use_grader)


def _check_profile(text: str | Path, where: str, spec: Path) -> Any:
    from exocli.sim.patients import load_profile

    try:
        return load_profile(text)
    except ParameterError as e:
        raise _err(where, e.detail if e.path is None else f"{e.path}: {e.detail}",
                   spec) from None


def _parse_population(data: dict[str, Any], spec: Path) -> PopulationSpec:
    w = "patients.population"
    _known(data, ("name", "count", "seed", "base", *POPULATION_SCALARS, "joints", "spasm"),
           w, spec)
    if "count" not in data:
        raise _err(w, "needs count = <number of virtual patients>", spec)
    count = _int(data["count"], f"{w}.count", spec, lo=1)
    seed = _int(data.get("seed", 0), f"{w}.seed", spec)
    name = data.get("name", "pop")
    if not isinstance(name, str) or not name.replace("-", "").replace("_", "").isalnum():
        raise _err(f"{w}.name", f"must be a word (letters, digits, - and _), not {name!r}",
                   spec)
    base = data.get("base", "healthy")
    if not isinstance(base, str):
        raise _err(f"{w}.base", "must be a profile name or file", spec)
    if base.endswith(".toml"):
        base = str(_resolve(spec.parent, base, f"{w}.base", spec))
    base_profile = _check_profile(base, f"{w}.base", spec)
    scalars = {k: _distribution(data[k], f"{w}.{k}", spec) for k in POPULATION_SCALARS
               if k in data}
    joints: dict[str, dict[str, Distribution]] = {}
    for jname, table in _table(data, "joints", spec, f"{w}.").items():
        if not isinstance(table, dict):
            raise _err(f"{w}.joints.{jname}", "must be a table", spec)
        _known(table, JOINT_KEYS, f"{w}.joints.{jname}", spec)
        joints[jname] = {k: _distribution(v, f"{w}.joints.{jname}.{k}", spec)
                         for k, v in table.items()}
    spasm = None
    if "spasm" in data:
        s = _table(data, "spasm", spec, f"{w}.")
        _known(s, ("probability", "joint", *SPASM_KEYS), f"{w}.spasm", spec)
        p = _num(s.get("probability", 1.0), f"{w}.spasm.probability", spec)
        if not 0 <= p <= 1:
            raise _err(f"{w}.spasm.probability", f"must be in [0, 1], not {p}", spec)
        defaults = {"t": 2.0, "duration": 0.3, "torque": -12.0}
        spasm = SpasmSpec(p, str(s.get("joint", "J4")), **{
            k: _distribution(s.get(k, defaults[k]), f"{w}.spasm.{k}", spec)
            for k in SPASM_KEYS})
    pop = PopulationSpec(count=count, seed=seed, name=name, base=base, scalars=scalars,
                         joints=joints, spasm=spasm)
    _check_population_ranges(pop, base_profile, spec)
    return pop


def _profile_toml(name: str, description: str, profile: Any, scalars: Mapping[str, float],
                  joints: Mapping[str, Mapping[str, float]],
                  spasm: Mapping[str, Any] | None) -> str:
    """A profile file: ``profile`` (the base) with the drawn values put in."""
    from dataclasses import asdict as dc_asdict

    lines = [f"name = {json.dumps(name)}", f"description = {json.dumps(description)}"]
    for k in POPULATION_SCALARS:
        lines.append(f"{k} = {float(scalars.get(k, getattr(profile, k)))!r}")
    names = sorted(set(profile.joints) | set(joints))
    for jname in names:
        vals = dc_asdict(profile.joint(jname))
        vals.update(joints.get(jname, {}))
        lines += ["", f"[joints.{jname}]"] + [f"{k} = {float(v)!r}" for k, v in vals.items()]
    events = [dc_asdict(e) for e in profile.events]
    if spasm is not None:
        events.append({"kind": "spasm", **spasm})
    for ev in events:
        lines += ["", "[[events]]"]
        for k, v in ev.items():
            if k == "mode" and ev["kind"] != "sensor_dropout":
                continue
            lines.append(f"{k} = {json.dumps(v) if isinstance(v, str) else repr(float(v))}")
    return "\n".join(lines) + "\n"


def _check_population_ranges(pop: PopulationSpec, base: Any, spec: Path) -> None:
    """Every value a distribution can give must be a valid profile value (the profile
    loader's own ranges, :func:`exocli.sim.patients.load_profile`)."""
    from exocli.sim.patients import load_profile

    checks: list[tuple[str, dict, dict, dict | None]] = []
    for k, dist in pop.scalars.items():
        checks += [(f"patients.population.{k}", {k: v}, {}, None) for v in dist.extremes()]
    for jname, keys in pop.joints.items():
        for k, dist in keys.items():
            checks += [(f"patients.population.joints.{jname}.{k}", {}, {jname: {k: v}}, None)
                       for v in dist.extremes()]
    if pop.spasm is not None:
        s = pop.spasm
        for k in SPASM_KEYS:
            for v in getattr(s, k).extremes():
                ev = {"t": s.t.values[0], "duration": s.duration.values[0],
                      "torque": s.torque.values[0], "joint": s.joint, k: v}
                checks.append((f"patients.population.spasm.{k}", {}, {}, ev))
    with tempfile.TemporaryDirectory(prefix="exo-cohort-check-") as tmp:
        path = Path(tmp) / "check.toml"
        for where, scalars, joints, spasm in checks:
            path.write_text(_profile_toml("check", "", base, scalars, joints, spasm))
            try:
                load_profile(path)
            except ParameterError as e:
                raise _err(where, f"a drawn value is out of range ({e.detail}); narrow the "
                           "distribution", spec) from None


def _parse_settings(data: dict[str, Any], where: str, spec: Path, many: bool
                    ) -> dict[str, Any]:
    _known(data, SETTING_DEFAULTS, where, spec)
    out: dict[str, Any] = {}
    for k, v in data.items():
        if many:
            vals = v if isinstance(v, list) else [v]
            if not vals:
                raise _err(f"{where}.{k}", "is an empty list: the grid would have no cell; "
                           "give at least one value", spec)
            out[k] = tuple(vals)
        else:
            if isinstance(v, list):
                raise _err(f"{where}.{k}", "is a list; put varying settings in [grid]", spec)
            out[k] = v
    return out


def _check_setting(s: Mapping[str, Any], where: str, spec: Path) -> None:
    """The checks of ``exo iterate`` and ``exo report`` on one combination of settings."""
    from exocli import pipeline, runs
    from exocli.promp import check_band_width

    def typed(key: str, kind: type) -> None:
        v = s[key]
        if isinstance(v, bool) or not isinstance(v, (int, float) if kind is float else kind):
            raise _err(f"{where}: {key}", f"must be of type {kind.__name__}, not {v!r}", spec)

    try:
        for k in ("max_iterations", "stop_window", "repetitions", "subject", "compare_trials"):
            typed(k, int)
        for k in ("tolerance_deg", "forgetting", "weight"):
            typed(k, float)
        for k in ("band_width", "timing", "mpc_solver"):
            typed(k, str)
        runs._check_parameters(s["max_iterations"], s["tolerance_deg"], s["repetitions"],
                               s["weight"], s["forgetting"], s["subject"], s["stop_window"])
        pipeline.check_timing(s["timing"])
        check_band_width(s["band_width"])
        from exocli.mpc import available_solvers

        if s["mpc_solver"] not in available_solvers():
            raise ParameterError(f"mpc_solver '{s['mpc_solver']}' is not installed; choose "
                                 f"one of {', '.join(available_solvers())}")
        if s["compare_trials"] < 1:
            raise ParameterError(f"compare_trials must be at least 1, not "
                                 f"{s['compare_trials']}")
    except ParameterError as e:
        detail = re.sub(r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", "_"), e.detail)
        raise _err(where, detail, spec) from None


def set_value(data: dict[str, JSONValue], assignment: str) -> None:
    """Apply one ``--set KEY=VALUE`` to a spec's raw TOML table (in place).

    ``KEY`` is dotted (``grid.forgetting``, ``patients.profiles``); ``VALUE`` is a TOML
    value (``[0.8, 1.0]``, ``"fitted"``, ``3``; a trailing comma in an array is fine), or
    else taken as a string.

    Raises
    ------
    ParameterError
        No ``=`` or an empty key.
    """
    key, sep, text = assignment.partition("=")
    if not sep or not key.strip():
        raise ParameterError(f"--set takes KEY=VALUE (e.g. grid.forgetting=[0.8,1.0]), not "
                             f"{assignment!r}")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    parts = key.strip().split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ParameterError(f"--set {key}: {p} is not a table in the spec")
        node = nxt
    node[parts[-1]] = value


def load_spec(path: str | Path, *, overrides: Sequence[str] = (),
              models_dir: str | Path | None = None) -> StudySpec:
    """Read and check a study spec; nothing is written.

    Parameters
    ----------
    path : path
        The TOML file (docs/cohort.md). Relative paths in it are relative to its folder.
    overrides : sequence of str
        ``KEY=VALUE`` assignments applied before the checks (:func:`set_value`).
    models_dir : path, optional
        Use ``promp.mcap``, ``grader.mcap`` and ``friction.mcap`` of this folder (relative
        to the current directory) instead of the spec's ``[models]``.

    Returns
    -------
    StudySpec

    Raises
    ------
    ParameterError
        Unknown key or profile, a value out of range, an empty grid, no patient or seed.
    InputFileError
        The spec or a model file is missing or unreadable.
    """
    spec = Path(path)
    try:
        data = tomllib.loads(spec.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError("no such study spec; see docs/cohort.md for the format",
                             spec) from None
    except OSError as e:
        raise InputFileError(f"cannot read the study spec ({e.strerror})", spec) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(f"not valid TOML ({e})", spec) from None
    for a in overrides:
        set_value(data, a)
    if models_dir is not None:
        plant = _table(data, "models", spec).get("plant")
        data["models"] = {"dir": str(Path(models_dir).resolve())}
        if plant is not None:
            data["models"]["plant"] = plant
    _known(data, ("name", "description", "models", "patients", "study", "settings", "grid"),
           "", spec)
    name = data.get("name", spec.stem)
    if not isinstance(name, str) or not name:
        raise _err("name", "must be a non-empty string", spec)
    models = _parse_models(_table(data, "models", spec), spec)

    pat = _table(data, "patients", spec)
    _known(pat, ("profiles", "files", "population"), "patients", spec)
    profiles = pat.get("profiles", [])
    files = pat.get("files", [])
    if not isinstance(profiles, list) or not all(isinstance(p, str) for p in profiles):
        raise _err("patients.profiles", "must be a list of shipped profile names", spec)
    if not isinstance(files, list):
        raise _err("patients.files", "must be a list of profile files", spec)
    for p in profiles:
        if p.endswith(".toml"):
            raise _err("patients.profiles", f"'{p}' is a file: list it in patients.files",
                       spec)
        _check_profile(p, "patients.profiles", spec)
    paths = tuple(_resolve(spec.parent, f, "patients.files", spec) for f in files)
    for p in paths:
        if not p.is_file():
            raise _err("patients.files", f"no such profile file {p}", spec)
        _check_profile(p, "patients.files", spec)
    population = (_parse_population(_table(pat, "population", spec, "patients."), spec)
                  if "population" in pat else None)
    if not profiles and not paths and population is None:
        raise _err("patients", "no patients: give profiles = [...], files = [...] or a "
                   "[patients.population]", spec)
    labels = [*profiles, *(p.stem for p in paths)]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise _err("patients", f"{dup[0]} is named twice", spec)

    study = _table(data, "study", spec)
    _known(study, ("seeds", "report", "bootstrap", "bootstrap_seed"), "study", spec)
    seeds_v = study.get("seeds", [0])
    if isinstance(seeds_v, dict):
        _known(seeds_v, ("first", "count"), "study.seeds", spec)
        first = _int(seeds_v.get("first", 0), "study.seeds.first", spec)
        seeds_v = list(range(first, first + _int(seeds_v.get("count", 1), "study.seeds.count",
                                                 spec, lo=1)))
    if not isinstance(seeds_v, list) or not seeds_v:
        raise _err("study.seeds", "must be a non-empty list of seeds or {first, count}", spec)
    seeds = tuple(_int(s, "study.seeds", spec) for s in seeds_v)
    if len(set(seeds)) != len(seeds):
        raise _err("study.seeds", "has a seed twice", spec)
    report = study.get("report", False)
    if not isinstance(report, bool):
        raise _err("study.report", "must be true or false", spec)
    settings = _parse_settings(_table(data, "settings", spec), "settings", spec, many=False)
    grid = _parse_settings(_table(data, "grid", spec), "grid", spec, many=True)
    both = sorted(set(settings) & set(grid))
    if both:
        raise _err("grid", f"{both[0]} is in [settings] and [grid]; keep one", spec)
    out = StudySpec(name=name, source=spec, models=models, profiles=tuple(profiles),
                    profile_files=paths, population=population, seeds=seeds,
                    settings=settings, grid=grid, report=report,
                    bootstrap=_int(study.get("bootstrap", 2000), "study.bootstrap", spec,
                                   lo=100),
                    bootstrap_seed=_int(study.get("bootstrap_seed", 0),
                                        "study.bootstrap_seed", spec))
    for s in out.setting_list():
        label = setting_label(s, out.grid) or "settings"
        _check_setting(s, f"[grid] {label}" if out.grid else "settings", spec)
    return out


# --------------------------------------------------------------------------- cells


@dataclass(frozen=True)
class Models:
    """The model files of a study (absolute paths)."""

    promp: str
    grader: str | None
    friction: str
    plant: str | None


@dataclass(frozen=True)
class Cell:
    """One cell: a patient, a seed and a combination of settings.

    ``patient`` is a shipped profile name or a profile file; ``directory`` is where its
    results go (``cells/<cell_id>``).
    """

    cell_id: str
    patient_label: str
    patient_kind: str
    patient: str
    seed: int
    settings: dict[str, Any]
    setting: str
    models: Models
    report: bool
    directory: str


def setting_label(settings: Mapping[str, object], grid: Iterable[str]) -> str:
    """The grid values of a combination, ``forgetting=0.8 stop_window=3`` ('' if no grid)."""
    return " ".join(f"{k}={settings[k]}" for k in grid)


def _sha(path: str | Path) -> str:
    from exocli.mcapio import sha256_file

    return sha256_file(path)


def write_population(pop: PopulationSpec, out_dir: Path) -> list[Path]:
    """Draw the population's profiles into ``out_dir`` (``<name>-000.toml``, ...).

    Each file is written atomically and only if its content changed; the drawn values
    depend on ``(seed, index)`` only.

    Returns
    -------
    list of Path
    """
    from exocli.sim.patients import load_profile

    base = load_profile(pop.base)
    out_dir.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(pop.count - 1)))
    paths = []
    for i in range(pop.count):
        rng = np.random.default_rng([pop.seed, i])
        scalars = {k: pop.scalars[k].draw(rng) for k in POPULATION_SCALARS if k in pop.scalars}
        joints = {j: {k: keys[k].draw(rng) for k in JOINT_KEYS if k in keys}
                  for j, keys in sorted(pop.joints.items())}
        spasm = None
        if pop.spasm is not None:
            has = float(rng.random()) < pop.spasm.probability
            vals = {k: getattr(pop.spasm, k).draw(rng) for k in SPASM_KEYS}
            if has:
                spasm = {"joint": pop.spasm.joint, **vals}
        name = f"{pop.name}-{i:0{width}d}"
        text = _profile_toml(name, f"population '{pop.name}' (seed {pop.seed}), patient {i}, "
                             f"drawn from base '{Path(pop.base).stem}'", base, scalars,
                             joints, spasm)
        path = out_dir / f"{name}.toml"
        if not path.is_file() or path.read_text() != text:
            tmp = path.with_name(path.name + ".partial")
            tmp.write_text(text)
            os.replace(tmp, path)
        paths.append(path)
    return paths


def plan_cells(spec: StudySpec, out_dir: Path, models: Models,
               population: Sequence[Path] = ()) -> list[Cell]:
    """Every cell of the study, in the order of the tables (patients, seeds, grid).

    Parameters
    ----------
    population : sequence of Path
        The drawn profiles (:func:`write_population`).
    """
    from exocli.sim.patients import PROFILE_DIR

    patients: list[tuple[str, str, str, str]] = []  # label, kind, patient, content hash
    for name in spec.profiles:
        patients.append((name, "profile", name, _sha(PROFILE_DIR / f"{name}.toml")))
    for p in spec.profile_files:
        patients.append((p.stem, "file", str(p.resolve()), _sha(p)))
    for p in population:
        patients.append((p.stem, "population", str(p.resolve()), _sha(p)))
    model_hashes = {k: (None if v is None else _sha(v)) for k, v in asdict(models).items()}
    cells = []
    for (label, kind, patient, phash), seed, settings in itertools.product(
            patients, spec.seeds, spec.setting_list()):
        key = json.dumps({"format": STUDY_FORMAT, "patient": phash, "seed": seed,
                          "settings": settings, "models": model_hashes,
                          "report": spec.report}, sort_keys=True)
        digest = hashlib.sha256(key.encode()).hexdigest()[:10]
        cell_id = f"{label}_s{seed}_{digest}"
        cells.append(Cell(cell_id=cell_id, patient_label=label, patient_kind=kind,
                          patient=patient, seed=seed, settings=dict(settings),
                          setting=setting_label(settings, spec.grid) or "default",
                          models=models, report=spec.report,
                          directory=str((out_dir / "cells" / cell_id).resolve())))
    return cells


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=float)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _profile_parameters(patient: str) -> dict[str, Any]:
    """The profile's parameters, flat: slowness, arm_support, <joint>.<key>, spasm_*."""
    from dataclasses import asdict as dc_asdict

    from exocli.sim.patients import load_profile

    p = load_profile(patient)
    out: dict[str, Any] = {"slowness": p.slowness, "arm_support": p.arm_support}
    for j in sorted(p.joints):
        out.update({f"{j}.{k}": v for k, v in dc_asdict(p.joints[j]).items()})
    spasms = [e for e in p.events if e.kind == "spasm"]
    out["spasms"] = len(spasms)
    if spasms:
        out.update({"spasm_t": spasms[0].t, "spasm_duration": spasms[0].duration,
                    "spasm_torque": spasms[0].torque, "spasm_joint": spasms[0].joint})
    out["sensor_dropouts"] = sum(e.kind == "sensor_dropout" for e in p.events)
    return out


def run_cell(cell: Cell) -> CellRecord:
    """Run one cell to its ``cell.json`` (or return the one a finished run left).

    Works in ``cells/.<cell_id>.partial`` (locked while it runs; :func:`exocli.runs.iterate`
    and :func:`exocli.report.compare_models` resume in it), then renames it to
    ``cells/<cell_id>``.

    Returns
    -------
    dict
        The cell record: ``cell``, ``patient``, ``seed``, ``settings``, ``patient_params``,
        ``result`` (the row of ``cells.csv`` less the cell's own columns).
    """
    import fcntl

    from exocli import runs
    from exocli.report import (
        compare_models,
        make_report,
        per_trial_lower,
        session_summary,
    )

    final = Path(cell.directory)
    done = final / "cell.json"
    if done.is_file():
        return json.loads(done.read_text())
    work = final.with_name(f".{final.name}.partial")
    work.mkdir(parents=True, exist_ok=True)
    with open(work / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another attempt at this cell: wait for it
        if done.is_file():
            shutil.rmtree(work, ignore_errors=True)
            return json.loads(done.read_text())
        with open(work / "attempts.jsonl", "a") as f:
            f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                "started": time.time()}) + "\n")
        t0 = time.perf_counter()
        s, m = cell.settings, cell.models
        res = runs.iterate(m.promp, m.grader, m.friction, cell.patient, work / "run",
                           max_iterations=s["max_iterations"], tolerance_deg=s["tolerance_deg"],
                           seed=cell.seed, plant_path=m.plant, subject=s["subject"],
                           repetitions=s["repetitions"], weight=s["weight"],
                           forgetting=s["forgetting"], mpc_solver=s["mpc_solver"],
                           timing=s["timing"], stop_window=s["stop_window"],
                           band_width=s["band_width"], progress=False)
        if cell.report:
            rep = make_report(work / "run", work / "report", compare=True,
                              compare_trials=s["compare_trials"])
            sessions = rep["comparison"]["sessions"]
            orig, indiv = Path(sessions["original"]), Path(sessions["individualized"])
        else:
            orig, indiv = compare_models(work / "run", work / "report",
                                         trials=s["compare_trials"])
        so, si = session_summary(orig), session_summary(indiv)
        its = [session_summary(work / "run" / f"session_{k}.mcap")
               for k in range(1, res["iterations"] + 1)]
        result = _cell_result(res, so, si, its, per_trial_lower(so, si))
        result["cell_wall_s"] = time.perf_counter() - t0
        rec: CellRecord = {
               "format": STUDY_FORMAT, "cell": cell.cell_id, "patient": cell.patient_label,
               "patient_kind": cell.patient_kind, "seed": cell.seed, "setting": cell.setting,
               "settings": cell.settings, "patient_params": _profile_parameters(cell.patient),
               "result": result,
               "files": {"run": "run", "original": f"report/{orig.name}",
                         "individualized": f"report/{indiv.name}"}}
        _write_json(work / "cell.json", rec)
        os.replace(work, final)  # atomic: the cell is complete or absent
        return rec


def _cell_result(res: Mapping[str, Any], so: Mapping[str, Any], si: Mapping[str, Any],
                 its: Sequence[Mapping[str, Any]], pt: Mapping[str, Any] | None
                 ) -> dict[str, JSONValue]:
    """The result columns of a cell (Fig. 10 before/after, safety, MPC)."""
    from exocli.runs import tau_summary

    def fig10(summary: Mapping[str, Any]) -> tuple[float, float, float]:
        return (float(max(summary["rmse_deg"].values())), tau_summary(summary)[0],
                float(summary["mean_w"]))

    before, after = fig10(so), fig10(si)
    out: dict[str, JSONValue] = {
        "iterations": int(res["iterations"]), "converged": bool(res["converged"]),
        "final_max_rmse_deg": float(max(res["rmse_deg_history"][-1].values()))}
    for i, name in enumerate(("rmse_deg", "tau_e_nm", "w")):
        out[f"{name}_before"], out[f"{name}_after"] = before[i], after[i]
        out[f"lower_{name}"] = bool(after[i] < before[i])
    out["lower_all"] = all(out[f"lower_{n}"] for n in ("rmse_deg", "tau_e_nm", "w"))
    if pt:
        for k, col in (("max_rmse_deg", "rmse_deg"), ("mean_abs_tau_e_nm", "tau_e_nm"),
                       ("mean_w", "w")):
            out[f"trials_lower_{col}"] = f"{pt[k]}/{pt['trials']}"
    allsum = [*its, so, si]
    out["safety_events"] = int(sum(len(x.get("safety_events") or []) for x in allsum))
    out["safety_events_compare"] = int(sum(len(x.get("safety_events") or [])
                                           for x in (so, si)))
    p99 = [float((x.get("mpc") or {}).get("p99_us", math.nan)) for x in allsum]
    p99 = [v for v in p99 if math.isfinite(v)]
    out["mpc_p99_us"] = max(p99) if p99 else math.nan
    return out


def _ray_cell(cell: Cell) -> CellRecord | dict[str, str]:
    """The Ray task: a cell, or ``{"error": ...}`` for a user-fixable problem (not retried)."""
    try:
        return run_cell(cell)
    except ExoError as e:
        return {"error": str(e), "cell": cell.cell_id}


# --------------------------------------------------------------------------- models


def make_models(spec: StudySpec, out_dir: Path, progress: Callable[[str], None]) -> Models:
    """The study's models: the spec's files, or made with the stages into ``DIR/models``.

    ``[models.make]`` runs, as ``make reproduce`` does: record -> fit-promp ->
    identify-friction -> healthy sessions (each subject guided along the ProMP mean and
    along his own plan, without grader and MPC) -> train-grader. ``models/models.json``
    records the settings; a later run with the same settings reuses the models.
    """
    from exocli import pipeline

    m = spec.models
    plant = None if m.plant is None else str(m.plant.resolve())
    if m.make is None:
        return Models(promp=str(m.promp.resolve()),  # type: ignore[union-attr]
                      grader=None if m.grader is None else str(m.grader.resolve()),
                      friction=str(m.friction.resolve()), plant=plant)  # type: ignore[union-attr]
    mk = m.make
    d = out_dir / "models"
    record = {"format": STUDY_FORMAT, "make": asdict(mk), "plant": plant}
    grader_file = str((d / "grader.mcap").resolve())
    models = Models(promp=str((d / "promp.mcap").resolve()), grader=grader_file,
                    friction=str((d / "friction.mcap").resolve()), plant=plant)
    marker = d / "models.json"
    if marker.is_file():
        try:
            old = json.loads(marker.read_text())
        except ValueError:
            old = None
        if old is not None and old.get("make") == record["make"] \
                and old.get("plant") == plant \
                and all(Path(p).is_file() for p in (models.promp, grader_file,
                                                    models.friction)):
            return models
    d.mkdir(parents=True, exist_ok=True)
    progress("cohort: making the models with the stages (models/)")
    demos = d / "demos.mcap"
    pipeline.record_demonstrations(demos, subjects=mk.subjects, repetitions=mk.repetitions,
                                   seed=mk.seed, plant_path=plant, progress=False)
    pipeline.fit_promp_stage(demos, models.promp, n_bases=mk.bases)
    pipeline.identify_friction_stage(models.promp, models.friction, plant_path=plant,
                                     duration_s=mk.friction_duration_s, seed=mk.seed,
                                     progress=False)
    healthy = []
    for s in range(mk.subjects):
        own = d / f"promp_own_{s}.mcap"
        pipeline.fit_promp_stage(demos, own, n_bases=mk.bases, subject=f"S{s + 1}")
        for plan, out in ((models.promp, d / f"healthy_session_{s}.mcap"),
                          (own, d / f"healthy_own_{s}.mcap")):
            pipeline.run_session_stage(plan, None, models.friction, "healthy", out,
                                       repetitions=mk.healthy_repetitions, seed=mk.seed,
                                       plant_path=plant, subject=s, adjust=False,
                                       progress=False)
            healthy.append(out)
    pipeline.train_grader_stage(healthy, grader_file, epochs=mk.epochs, seed=mk.seed,
                                progress=False)
    _write_json(marker, record)
    return models


# --------------------------------------------------------------------------- Ray


def check_address(address: str, timeout_s: float = 3.0) -> None:
    """Refuse a ``--address`` that no Ray head answers on (before any work starts).

    Raises
    ------
    ParameterError
        Not ``HOST:PORT`` (or ``auto``), or nothing listens there.
    """
    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ParameterError(f"--address must be HOST:PORT of a Ray head (e.g. "
                             f"127.0.0.1:6379), not {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise ParameterError(f"--address {address}: no Ray head answers there "
                             f"({e.strerror or e}); start one with 'ray start --head "
                             f"--port {port}', or leave --address out to run on a local "
                             "instance") from None


def _init_ray(address: str | None, workers: int | None) -> int:
    """Start or join Ray; the number of cells to run at once.

    A local instance listens on loopback only: Ray treats a machine as a single-node
    "cluster" (its Windows/macOS mode, ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) and binds
    127.0.0.1; a cluster (``address``) is joined as Ray's multi-node mode needs.
    """
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0" if address is None else "1"
    if address is None:  # Ray's default for a new local instance, said without its warning
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    import ray
    from ray._private import ray_constants

    # read when ray is first imported; a process that imported it before follows too
    ray_constants.ENABLE_RAY_CLUSTER = address is not None
    if address is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else (os.cpu_count() or 1)
        n = workers or cores
        ray.init(address="local", num_cpus=n, include_dashboard=False,
                 logging_level=logging.WARNING, log_to_driver=False,
                 object_store_memory=100 * 1024 ** 2)
        return n
    try:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except Exception as e:  # noqa: BLE001 - Ray's own errors (connection, authentication)
        raise ParameterError(f"--address {address}: cannot join the Ray cluster "
                             f"({' '.join(str(e).split())[:200]}); check the address, and "
                             "that RAY_AUTH_TOKEN_PATH names the cluster's token "
                             "(docs/cohort.md)") from None
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return min(workers, cpus) if workers else cpus


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def execute_cells(cells: Sequence[Cell], *, address: str | None = None,
                  workers: int | None = None,
                  progress: Callable[[str], None] = lambda s: None
                  ) -> tuple[dict[str, CellRecord], dict[str, str]]:
    """Run cells as Ray tasks (at most ``workers`` at once); finished ones are skipped.

    Each task has ``max_retries`` :data:`CELL_RETRIES` (a worker process that dies, e.g.
    killed, is retried; the cell resumes in its work directory) and
    ``retry_exceptions=False`` (an error in a cell is deterministic: not retried).

    Returns
    -------
    (dict, dict)
        Records by cell id (:func:`run_cell`) and error messages by cell id.
    """
    records: dict[str, CellRecord] = {}
    errors: dict[str, str] = {}
    todo = []
    for c in cells:
        done = Path(c.directory) / "cell.json"
        if done.is_file():
            records[c.cell_id] = json.loads(done.read_text())
        else:
            todo.append(c)
    where = f"Ray at {address}" if address else "a local Ray instance"
    if not todo:
        progress(f"cohort: all {len(cells)} cells already done")
        return records, errors
    t_start = time.monotonic()
    cap = _init_ray(address, workers)
    import ray

    t_ray = time.monotonic() - t_start

    try:
        progress(f"cohort: {len(cells)} cells, {len(records)} already done, {len(todo)} to "
                 f"run on {where}, {cap} at a time")
        task = ray.remote(num_cpus=1, max_retries=CELL_RETRIES,
                          retry_exceptions=False)(_ray_cell)
        pending = list(reversed(todo))
        running: dict[Any, Cell] = {}
        t0, finished = time.monotonic(), 0
        while pending and len(running) < cap:
            c = pending.pop()
            running[task.remote(c)] = c
        while running:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=30.0)
            for ref in ready:
                c = running.pop(ref)
                try:
                    rec = ray.get(ref)
                except ray.exceptions.RayError as e:
                    rec = {"error": " ".join(str(e).split())[:300]}
                if "error" in rec:
                    errors[c.cell_id] = rec["error"]
                else:
                    records[c.cell_id] = rec
                finished += 1
            while pending and len(running) < cap:
                c = pending.pop()
                running[task.remote(c)] = c
            el = time.monotonic() - t0
            left = len(pending) + len(running)
            eta = (f", ETA {_fmt_s(el / finished * left)}" if finished else "")
            progress(f"cohort: {len(records)}/{len(cells)} done, {len(running)} running, "
                     f"{len(errors)} failed, {_fmt_s(el)} elapsed{eta}")
        progress(f"cohort: ran {finished} cells in {time.monotonic() - t0:.1f} s on {cap} "
                 f"workers (Ray started in {t_ray:.1f} s)")
    finally:
        ray.shutdown()
    return records, errors


# --------------------------------------------------------------------------- results


class CellRecord(TypedDict):
    """A finished cell's ``cell.json`` (:func:`run_cell`): who and what it ran, the
    patient's parameters, its result columns (:func:`_cell_result`) and its files."""

    format: str
    cell: str
    patient: str
    patient_kind: str
    seed: int
    setting: str
    settings: dict[str, JSONValue]
    patient_params: dict[str, JSONValue]
    result: dict[str, JSONValue]
    files: dict[str, str]


def cell_rows(cells: Sequence[Cell], records: Mapping[str, CellRecord]
              ) -> list[dict[str, JSONValue]]:
    """One row per finished cell, in the study's order (the table of ``cells.csv``)."""
    rows = []
    for c in cells:
        rec = records.get(c.cell_id)
        if rec is None:
            continue
        rows.append({"cell": c.cell_id, "setting": c.setting, "patient": c.patient_label,
                     "patient_kind": c.patient_kind, "seed": c.seed,
                     **{k: c.settings[k] for k in SETTING_DEFAULTS},
                     **{f"patient.{k}": v for k, v in rec["patient_params"].items()},
                     **rec["result"]})
    # the patient parameters together, in order of appearance; dropped where they are the
    # same (or absent) in every row
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    first = next((i for i, k in enumerate(keys) if k.startswith("patient.")), len(keys))
    keys = keys[:first] + [k for k in keys[first:] if k.startswith("patient.")] \
        + [k for k in keys[first:] if not k.startswith("patient.")]
    for k in [k for k in keys if k.startswith("patient.")]:
        vals = {json.dumps(r.get(k)) for r in rows}
        if len(vals) == 1 and len(rows) > 1:
            keys.remove(k)
    return [{k: r.get(k, "") for k in keys} for r in rows]


def csv_text(rows: Sequence[Mapping[str, JSONValue]]) -> str:
    """``cells.csv``: floats written with every digit (``repr``)."""
    if not rows:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: repr(v) if isinstance(v, float) else v for k, v in r.items()})
    return buf.getvalue()


def bootstrap_ci(values: Sequence[float], stat: Callable[[np.ndarray], float],
                 rng: np.random.Generator, n: int) -> tuple[float, float, float]:
    """The statistic and its percentile bootstrap 95 % interval over ``n`` resamples."""
    x = np.asarray(values, dtype=float)
    est = float(stat(x))
    if len(x) < 2:
        return est, est, est
    idx = rng.integers(0, len(x), size=(n, len(x)))
    boot = np.array([stat(x[i]) for i in idx])
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return est, float(lo), float(hi)


def summary_markdown(spec: StudySpec, cells: Sequence[Cell],
                     rows: Sequence[Mapping[str, JSONValue]],
                     errors: Mapping[str, str], report_table: str | None = None) -> str:
    """``summary.md``: per setting, bootstrap 95 % intervals of the cells' measures."""
    rng = np.random.default_rng(spec.bootstrap_seed)
    lines = [f"# Cohort study `{spec.name}`", "",
             f"Spec `{spec.source}`; {len(cells)} cells ({len(rows)} finished, "
             f"{len(errors)} failed): {len(set(c.patient_label for c in cells))} patients x "
             f"{len(spec.seeds)} seeds x {len(spec.setting_list())} settings. Every cell is "
             "`exo iterate` to convergence, then the original and the individualized model "
             "on the same new trials of the same patient (paper Fig. 10).", "",
             f"Intervals: percentile bootstrap over the cells of a setting ({spec.bootstrap} "
             f"resamples, seed {spec.bootstrap_seed}). A cell that did not converge counts "
             "its `max_iterations` in the median of iterations. 'lower': the individualized "
             "model's pooled value is lower than the original's (largest joint RMSE [deg], "
             "mean |tau_e| [Nm], mean w).", "",
             "## Per setting", "",
             "| setting | cells | converged | median iterations | RMSE lower | "
             "\\|tau_e\\| lower | w lower | all three lower | median safety events | "
             "median MPC p99 [us] |", "|---|---|---|---|---|---|---|---|---|---|"]

    def ci(v: Sequence[float], stat: Callable[[np.ndarray], float], fmt: str) -> str:
        est, lo, hi = bootstrap_ci(v, stat, rng, spec.bootstrap)
        return f"{est:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"

    settings = list(dict.fromkeys(c.setting for c in cells))
    for s in settings:
        rs = [r for r in rows if r["setting"] == s]
        if not rs:
            lines.append(f"| {s} | 0 | | | | | | | | |")
            continue
        fr = [ci([float(bool(r[k])) for r in rs], np.mean, ".2f")
              for k in ("converged", "lower_rmse_deg", "lower_tau_e_nm", "lower_w",
                        "lower_all")]
        # the result columns are numbers (_cell_result)
        its = ci(cast("list[float]", [r["iterations"] for r in rs]), np.median, ".1f")
        ev = float(np.median([r["safety_events"] for r in rs]))
        p99 = float(np.nanmedian([r["mpc_p99_us"] for r in rs]))
        lines.append(f"| {s} | {len(rs)} | {fr[0]} | {its} | {fr[1]} | {fr[2]} | {fr[3]} | "
                     f"{fr[4]} | {ev:g} | {p99:.0f} |")
    named = [c for c in cells if c.patient_kind != "population"]
    if named:
        lines += ["", "## Per patient", "",
                  "Counts over the seeds of each patient and setting.", "",
                  "| patient | setting | seeds | iterations | converged | RMSE lower | "
                  "\\|tau_e\\| lower | w lower | all three lower |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for p in dict.fromkeys(c.patient_label for c in named):
            for s in settings:
                rs = [r for r in rows if r["patient"] == p and r["setting"] == s]
                if not rs:
                    continue
                k = len(rs)
                cnt = [sum(bool(r[c]) for r in rs) for c in
                       ("converged", "lower_rmse_deg", "lower_tau_e_nm", "lower_w",
                        "lower_all")]
                lines.append(f"| {p} | {s} | {k} | "
                             f"{', '.join(str(r['iterations']) for r in rs)} | "
                             + " | ".join(f"{c}/{k}" for c in cnt) + " |")
    if report_table:
        lines += ["", "## Per cell (exo report of each run)", "", report_table.rstrip()]
    if errors:
        lines += ["", "## Failed cells", ""] + [f"- `{k}`: {v}" for k, v in errors.items()]
    lines += ["", "## Files", "", "- `cells.csv`: one row per cell (patient parameters, "
              "seed, settings, iterations, converged, Fig. 10 measures before/after, safety "
              "events, MPC p99; `mpc_p99_us` and `cell_wall_s` are times measured on the "
              "machine that ran the cell).",
              "- `figures/iterations.png`, `figures/fig10_before_after.png` (and PDF).",
              "- `cells/<cell>/`: `cell.json`, the iterate run `run/` and the comparison "
              "sessions `report/`."]
    return "\n".join(lines) + "\n"


def plot_study(rows: Sequence[Mapping[str, JSONValue]], settings: Sequence[str], out_dir: Path
               ) -> list[Path]:
    """``iterations`` (per setting) and ``fig10_before_after`` (scatter per measure)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from exocli.figures import save_figure

    paths: list[Path] = []
    if not rows:
        return paths
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(settings) + 2), 4.2),
                           layout="constrained")
    rng = np.random.default_rng(0)  # horizontal jitter only
    # the result columns are numbers (_cell_result)
    data = [cast("list[float]", [r["iterations"] for r in rows if r["setting"] == s])
            for s in settings]
    ax.boxplot([d if d else [np.nan] for d in data], positions=range(len(settings)),
               widths=0.5, showfliers=False)
    for i, s in enumerate(settings):
        rs = [r for r in rows if r["setting"] == s]
        for conv, color, label in ((True, "C0", "converged"), (False, "C3", "not converged")):
            y = cast("list[float]", [r["iterations"] for r in rs if bool(r["converged"]) == conv])
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(y)), y, s=18, color=color,
                       alpha=0.8, label=label if i == 0 else None, zorder=3)
    ax.set_xticks(range(len(settings)), [s.replace(" ", "\n") for s in settings], fontsize=8)
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_ylabel("iterations (sessions) of exo iterate")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    ax.set_title(f"Iterations to convergence per setting ({len(rows)} cells)")
    paths += save_figure(fig, out_dir, "iterations")

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4), layout="constrained")
    for ax, (key, label) in zip(axes, (("rmse_deg", "largest joint RMSE [deg]"),
                                       ("tau_e_nm", "mean |tau_e| [Nm]"),
                                       ("w", "mean w [-]")), strict=True):
        allv = [float(cast("float", r[f"{key}_{side}"])) for r in rows
                for side in ("before", "after")]
        lo, hi = min(allv), max(allv)
        pad = 0.05 * (hi - lo or 1.0)
        for i, s in enumerate(settings):
            rs = [r for r in rows if r["setting"] == s]
            ax.scatter([r[f"{key}_before"] for r in rs], [r[f"{key}_after"] for r in rs],
                       s=20, color=f"C{i}", alpha=0.8, label=s)
        ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="k", lw=1, ls="--",
                label="after = before")
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_aspect("equal")
        ax.locator_params(nbins=5)
        ax.set_xlabel(f"original model: {label}")
        ax.set_ylabel(f"individualized model: {label}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 10 measures of every cell, before (original) and after "
                 "(individualized); below the diagonal: lower after individualization")
    paths += save_figure(fig, out_dir, "fig10_before_after")
    return paths


def write_results(spec: StudySpec, cells: Sequence[Cell],
                  records: Mapping[str, CellRecord], errors: Mapping[str, str],
                  out_dir: Path) -> list[dict[str, JSONValue]]:
    """``cells.csv``, ``summary.md`` and ``figures/`` of the finished cells."""
    from exocli.report import profiles_summary

    rows = cell_rows(cells, records)
    table = None
    if spec.report and rows:
        table = profiles_summary([Path(c.directory) / "report" for c in cells
                                  if c.cell_id in records])
    for name, text in (("cells.csv", csv_text(rows)),
                       ("summary.md", summary_markdown(spec, cells, rows, errors, table))):
        tmp = out_dir / f"{name}.partial"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)
    plot_study(rows, list(dict.fromkeys(c.setting for c in cells)), out_dir / "figures")
    return rows


def read_cells_csv(path: str | Path, *, timing: bool = False) -> list[dict[str, str]]:
    """Rows of a ``cells.csv`` as strings; without the :data:`TIMING_COLUMNS` by default."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not timing:
        for r in rows:
            for k in TIMING_COLUMNS:
                r.pop(k, None)
    return rows


def run_study(spec_path: str | Path, out_dir: str | Path, *, address: str | None = None,
              workers: int | None = None, models_dir: str | Path | None = None,
              overrides: Sequence[str] = (), progress: bool = True) -> dict[str, JSONValue]:
    """``exo cohort``: run every unfinished cell of a study, then its tables and figures.

    Everything is checked (spec, profiles, ranges, grid, model files, ``address``)
    before anything is written or started.

    Parameters
    ----------
    spec_path : path
        The study spec (:func:`load_spec`).
    out_dir : path
        The study directory (module docstring); created, and resumed when it holds a run.
    address : str, optional
        ``HOST:PORT`` of a running Ray cluster's head (every node must see ``out_dir``
        and the models at the same paths); default: a local instance.
    workers : int, optional
        At most this many cells at once (default: the local cores, or the cluster's CPUs).
    models_dir, overrides
        As for :func:`load_spec`.
    progress : bool
        Progress lines on stderr (done / running / failed, ETA).

    Returns
    -------
    dict
        ``cells``, ``done``, ``failed``, ``out_dir``, ``wall_s``.

    Raises
    ------
    CellFailedError
        Some cells failed (the others are kept and in the tables): the message names the
        first; running the command again retries them.
    """
    t0 = time.perf_counter()
    say: Callable[[str], None] = (lambda s: print(s, file=sys.stderr, flush=True)) \
        if progress else (lambda s: None)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    spec = load_spec(spec_path, overrides=overrides, models_dir=models_dir)
    if address is not None:
        check_address(address)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputFileError("is a file; give a directory for the study", out)
    out.mkdir(parents=True, exist_ok=True)
    models = make_models(spec, out, say)
    population = (write_population(spec.population, out / "patients")
                  if spec.population is not None else [])
    cells = plan_cells(spec, out, models, population)
    _write_json(out / "study.json", {
        "format": STUDY_FORMAT, "name": spec.name, "spec": str(spec.source.resolve()),
        "spec_sha256": _sha(spec.source), "overrides": list(overrides),
        "models": asdict(models), "seeds": list(spec.seeds), "grid": spec.grid,
        "settings": spec.settings,
        "cells": [{"cell": c.cell_id, "patient": c.patient_label, "seed": c.seed,
                   "setting": c.setting} for c in cells]})
    (out / "cells").mkdir(exist_ok=True)
    records, errors = execute_cells(cells, address=address, workers=workers, progress=say)
    write_results(spec, cells, records, errors, out)
    wall = time.perf_counter() - t0
    say(f"cohort: wrote {out / 'cells.csv'}, {out / 'summary.md'} and {out / 'figures'} "
        f"({_fmt_s(wall)})")
    if errors:
        first = next(iter(errors))
        raise CellFailedError(f"{len(errors)} of {len(cells)} cells failed (first: {first}: "
                              f"{errors[first]}); the finished cells are kept: fix the cause "
                              "and run the same command again to run the failed ones")
    return {"cells": len(cells), "done": len(records), "failed": len(errors),
            "out_dir": str(out), "wall_s": wall}
