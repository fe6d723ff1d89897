"""Where a simulated wearer's task comes from, and the task stored in a file.

A *task* (:class:`exocli.sim.tasks.Task`) is the movement simulated subjects and patients
intend, each with his own style (:class:`exocli.sim.wearers.HealthySubject`: amplitude,
offset, tempo, timing, trial-to-trial variation). It is a built-in template (``drink``,
``reach``) or a movement learnt from demonstrations (a
:class:`~exocli.sim.tasks.TrajectoryTask`: a trajectory in phase and a nominal duration).

A learnt task travels inside the files as the model ``task`` (:func:`write_task`; arrays
``q`` (m, n) rad on ``m`` evenly spaced phases and ``duration`` s, metadata ``name``):

* ``exo record --task FILE`` stores the task its subjects performed in the demonstration
  file;
* ``exo fit-promp`` stores the task of its demonstrations (:func:`demos_task`) in the
  ProMP, scaled with ``--time-scale``; ``exo update-promp`` keeps it, so the patient of
  every session of ``exo iterate`` performs the task the plan was learnt from, not the
  individualized plan.

The task of a demonstration file (:func:`demos_task`):

1. the task stored in it (a recording of ``exo record --task FILE``);
2. none stored, every demonstration simulated (``source`` ``sim``) on a built-in task:
   that template, by its name (``exo record --task drink``);
3. otherwise (imported logs) the mean movement of all its demonstrations: the mean of a
   ProMP fitted on them (:func:`exocli.sim.tasks.task_from_promp`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exocli.demos import DEMO_TOPICS, Demonstration, demos_from_file
from exocli.errors import DataError, InputFileError, ModelError, ParameterError
from exocli.mcapio import McapFile, McapWriter, read_mcap
from exocli.mcapio.models import read_model, write_model
from exocli.sim.tasks import (
    TASKS,
    TRAJECTORY_KNOTS,
    Task,
    TrajectoryTask,
    task_from_promp,
    task_from_trajectory,
    time_scaled_task,
)

#: Model kind and format version of a stored task.
TASK_KIND = "task"
TASK_FORMAT_VERSION = 1
#: Names a demonstration file gives a task it does not know (import-csv's default, or
#: demonstrations of several tasks): a task from such a file is named after the file.
UNNAMED = ("unknown", "mixed")


def write_task(w: McapWriter, task: TrajectoryTask) -> None:
    """Store a learnt task in the file being written (model ``task``)."""
    write_model(w, TASK_KIND, TASK_FORMAT_VERSION, task.joint_names,
                {"q": np.asarray(task.table_q, dtype=float),
                 "duration": np.array(float(task.duration))},
                {"name": task.name, "description": task.description,
                 "knots": int(len(task.via_phase))})


def read_task(f: McapFile, joint_names: Sequence[str] | None = None
              ) -> TrajectoryTask | None:
    """The task stored in a read file, or None when it holds none.

    Raises
    ------
    ModelError
        A stored task of other joints than ``joint_names``, or a damaged one.
    """
    if f"exo.model.{TASK_KIND}" not in f.metadata:
        return None
    stored = read_model(f, TASK_KIND, TASK_FORMAT_VERSION, joint_names)
    try:
        return task_from_trajectory(str(stored.meta["name"]), float(stored.arrays["duration"]),
                                    stored.arrays["q"], stored.joint_names,
                                    knots=int(stored.meta.get("knots", TRAJECTORY_KNOTS)),
                                    description=str(stored.meta.get("description", "")))
    except (KeyError, TypeError, ValueError, ParameterError):
        raise ModelError("the stored task is damaged (arrays q, duration and a name are "
                         "needed); re-create the file", f.path) from None


def load_demos_and_task(path: str | Path, joint_names: Sequence[str] | None = None
                        ) -> tuple[list[Demonstration], TrajectoryTask | None]:
    """The demonstrations of a file and the task stored in it (None: none stored)."""
    from exocli.demos import DEMO_HINT

    f = read_mcap(path, require=DEMO_TOPICS, joint_names=joint_names, hint=DEMO_HINT,
                  topics=("/demos", "/robot/joint_state", "/robot/interaction_torque",
                          "/robot/sea_torque"))
    return demos_from_file(f), read_task(f, joint_names)


def file_task_name(demos: Sequence[Demonstration], path: str | Path) -> str:
    """The task name of a file's demonstrations: theirs, or the file's name for none."""
    names = sorted({d.task for d in demos})
    name = names[0] if len(names) == 1 else "mixed"
    return Path(path).stem if name in UNNAMED else name


def demos_task(demos: Sequence[Demonstration], stored: TrajectoryTask | None,
               path: str | Path, model: Any = None, n_bases: int = 20
               ) -> TrajectoryTask | None:
    """The task of a demonstration file as a movement (module docstring, rules 1-3).

    Parameters
    ----------
    demos : sequence of Demonstration
        Every demonstration of the file.
    stored : TrajectoryTask or None
        The task stored in the file (:func:`load_demos_and_task`).
    path : path
        The file (the task's description; its name when the demonstrations have none).
    model : exocli.promp.ProMP, optional
        A ProMP already fitted on all of ``demos`` (else one is fitted, ``n_bases``).

    Returns
    -------
    TrajectoryTask or None
        None: a built-in template, named by the demonstrations' task (rule 2).
    """
    if stored is not None:
        return stored
    name = file_task_name(demos, path)
    if name in TASKS and all(d.source == "sim" for d in demos):
        return None
    if model is None:
        from exocli.promp import fit_promp

        model = fit_promp([(d.t, d.q, d.qd) for d in demos], demos[0].joint_names,
                          n_bases=n_bases)
    return task_from_promp(model, name, f"the mean movement of the demonstrations in "
                                        f"{Path(path).name}")


def slowed_task(task: TrajectoryTask | None, demos: Sequence[Demonstration],
                path: str | Path, factor: float) -> TrajectoryTask:
    """The task of a file (:func:`demos_task`'s result) ``factor`` times slower.

    A built-in template (``task`` None) is sampled on 1001 phases into a
    :class:`~exocli.sim.tasks.TrajectoryTask` first: a slowed template is a learnt task.
    """
    if task is None:
        tpl = TASKS[file_task_name(demos, path)]
        z = np.linspace(0.0, 1.0, 1001)
        task = task_from_trajectory(tpl.name, tpl.duration, tpl.evaluate(z)[0],
                                    tpl.joint_names, description=tpl.description)
    return time_scaled_task(task, factor)  # type: ignore[return-value]


#: What ``exo record --task`` accepts besides the built-in names.
TASK_FILE_HINT = ("a built-in task (drink, reach), or a demonstration file (exo record, "
                  "import-csv, import-mcap) or a ProMP file (fit-promp) to take the task from")


@dataclass(frozen=True)
class TaskSource:
    """A task and where it came from (:func:`resolve_task`).

    Attributes
    ----------
    name : str
    task : Task
    file : Path or None
        The input file (hashed in a recording's provenance); None for a built-in name.
    kind : {"builtin", "demos", "promp"}
    """

    name: str
    task: Task
    file: Path | None = None
    kind: str = "builtin"

    def slower(self, scale: str) -> str:
        """How to make this task ``scale`` times slower (a feasibility error's fix)."""
        if self.kind == "demos":
            return (f"fit a slower ProMP on it (exo fit-promp {self.file} --time-scale "
                    f"{scale}) and record with --task on that ProMP")
        if self.kind == "promp":
            return (f"fit this ProMP again with a --time-scale {scale} times larger and "
                    "record with --task on that one")
        return f"a task {scale} times slower, or a plant file (--plant) with higher limits"


def resolve_task(spec: str, joint_names: Sequence[str]) -> TaskSource:
    """The task ``exo record --task SPEC`` has its subjects perform.

    Parameters
    ----------
    spec : str
        A built-in task name, or the path of a demonstration file (its task,
        :func:`demos_task`) or of a ProMP file (its stored task, else the built-in
        template it names -- ``drink`` when it names none, as for ``run-session`` --,
        else its mean movement).
    joint_names : sequence of str
        The plant's active joints; a task of other joints is refused.

    Returns
    -------
    TaskSource

    Raises
    ------
    ParameterError
        Neither a built-in name nor an existing file.
    InputFileError, ModelError, DataError
        A file that holds neither demonstrations nor a ProMP, or one for other joints.
    """
    if spec in TASKS:
        return TaskSource(spec, TASKS[spec])
    path = Path(spec)
    if not path.is_file():
        if path.suffix or "/" in spec:
            raise InputFileError(f"no such file (--task takes {TASK_FILE_HINT})", path)
        raise ParameterError(f"unknown task '{spec}'; --task takes {TASK_FILE_HINT}")
    head = read_mcap(path, topics=())
    names = tuple(joint_names)
    if "exo.model.promp" in head.metadata:
        from exocli.pipeline import load_promp

        loaded = load_promp(path)
        if tuple(loaded.model.joint_names) != names:
            raise ModelError(f"the ProMP is for joints {list(loaded.model.joint_names)}, the "
                             f"plant's are {list(names)}", path)
        if loaded.movement is not None:
            return TaskSource(loaded.movement.name, loaded.movement, path, "promp")
        if loaded.task is None or loaded.task in TASKS:  # none stored: drink (session_task)
            name = loaded.task or "drink"
            return TaskSource(name, TASKS[name], path, "promp")
        name = path.stem if loaded.task in UNNAMED else loaded.task
        return TaskSource(name, task_from_promp(loaded.model, name,
                                                f"the mean movement of {path.name}"),
                          path, "promp")
    if "/demos" not in head.channels:
        raise InputFileError(f"holds neither demonstrations nor a ProMP; --task takes "
                             f"{TASK_FILE_HINT}", path)
    demos, stored = load_demos_and_task(path)
    if demos[0].joint_names != names:
        raise DataError(f"the demonstrations are of joints {list(demos[0].joint_names)}, the "
                        f"plant's are {list(names)} (import them with --joints)", path)
    task = demos_task(demos, stored, path)
    if task is None:
        name = file_task_name(demos, path)
        return TaskSource(name, TASKS[name], path, "demos")
    return TaskSource(task.name, task, path, "demos")
