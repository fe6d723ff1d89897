"""The channel registry: every MCAP topic exo writes, with its JSON schema.

The schemas are package data, ``exocli/schemas/<schema name>.json`` (one file per schema;
the repository's top-level ``schemas`` is a link to that folder), loaded with
:mod:`importlib.resources` so that an installed wheel finds them. They are the single
source of truth for what is written (:mod:`exocli.mcapio.writer`) and what is accepted on
reading (:mod:`exocli.mcapio.reader`). Each schema carries ``x-exo-version``; a file whose
embedded schema has another version is refused with a message that says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib.resources import files
from importlib.resources.abc import Traversable
from typing import Any

from exocli.errors import SchemaError

#: Folder with the JSON schemas (package data ``exocli/schemas``; a ``/`` in a schema name
#: is a ``.`` in its file name).
SCHEMA_DIR: Traversable = files("exocli").joinpath("schemas")


@dataclass(frozen=True)
class ChannelSpec:
    """One registered channel.

    Attributes
    ----------
    topic : str
        MCAP topic.
    schema_name : str
        Name of the schema (file ``exocli/schemas/<schema_name>.json``).
    description : str
        What the channel carries, for ``exo inspect`` and the README.
    joint_arrays : tuple of str
        Fields that hold one value per joint; on reading their length must equal the
        number of joint names.
    optional_arrays : tuple of str
        Per-joint fields that may be absent; checked like ``joint_arrays`` when present.
    """

    topic: str
    schema_name: str
    description: str
    joint_arrays: tuple[str, ...] = ()
    optional_arrays: tuple[str, ...] = ()


_CHANNELS: tuple[ChannelSpec, ...] = (
    ChannelSpec("/demos", "exo.Demo", "one message per demonstration: subject, repetition, "
                "task, start and duration"),
    ChannelSpec("/robot/joint_state", "exo.JointState",
                "measured joint angles (encoder) and velocities", ("position", "velocity")),
    ChannelSpec("/robot/sea_torque", "exo.JointTorque",
                "SEA output torque K(theta - q) measured by the potentiometers", ("torque",)),
    ChannelSpec("/robot/interaction_torque", "exo.JointTorque",
                "interaction torque estimate tau_e_hat (model-based observer)", ("torque",)),
    ChannelSpec("/robot/motor_command", "exo.MotorCommand",
                "motor torque command u (eq. 2) after saturation", ("u", "saturated")),
    ChannelSpec("/foxglove/joint_states", "foxglove.JointStates",
                "the measured joint state as foxglove.JointStates, for Foxglove's 3D/plot panels"),
    ChannelSpec("/sim/joint_state", "exo.SimJointState",
                "simulator truth: link (and motor) angles and velocities",
                ("position", "velocity"), ("motor_position", "motor_velocity")),
    ChannelSpec("/sim/interaction_torque", "exo.JointTorque",
                "simulator truth: interaction torque tau_e between wearer and robot (eq. 1)",
                ("torque",)),
    ChannelSpec("/sim/friction_torque", "exo.JointTorque",
                "simulator truth: cable-drive disturbance tau_f (eq. 14)", ("torque",)),
    ChannelSpec("/sim/intent", "exo.JointState",
                "simulator truth: the wearer's intended joint trajectory",
                ("position", "velocity")),
    ChannelSpec("/promp/band", "exo.ProMPBand",
                "ProMP mean and safe band (eq. 6) of angles and velocities over the mean "
                "duration", ("mean_position", "std_position", "lower_position", "upper_position",
                             "mean_velocity", "std_velocity", "lower_velocity",
                             "upper_velocity")),
    ChannelSpec("/promp/update", "exo.ProMPUpdate",
                "individualization updates: planned-vs-actual RMSE per joint", ("rmse_deg",)),
    ChannelSpec("/grader/score", "exo.Score",
                "safety grader: anomaly score s (eq. 8), weight w(s) (eq. 17), safe flag"),
    ChannelSpec("/grader/training", "exo.TrainingCurve",
                "safety grader training curve (loss per epoch)"),
    ChannelSpec("/friction/estimate", "exo.FrictionEstimate",
                "disturbance learning: friction parameter estimates over time (eq. 15)",
                ("a", "b", "c")),
    ChannelSpec("/friction/check", "exo.FrictionCheck",
                "disturbance learning: convergence checks (relative curve change)",
                ("curve_change",)),
    ChannelSpec("/friction/tracking", "exo.TrackingRun",
                "tracking of the reference with and without friction compensation (Figs. 5-6)",
                ("reference", "position", "error")),
    ChannelSpec("/plan/reference", "exo.JointState",
                "session: the planned trajectory (ProMP mean) of each repetition",
                ("position", "velocity")),
    ChannelSpec("/plan/adjusted", "exo.JointState",
                "session: the reference adjusted by the MPC (eqs. 10-13)",
                ("position", "velocity")),
    ChannelSpec("/plan/phase", "exo.PlanPhase",
                "session: reference clock t_ref and ProMP phase of every logged sample"),
    ChannelSpec("/plan/band", "exo.Band", "session: the ProMP safe band of joint angles",
                ("lower", "upper")),
    ChannelSpec("/control/impedance_error", "exo.JointTorque",
                "session: impedance error C_d (q' - q_d') + K_d (q - q_d) - tau_e / w (Fig. 7)",
                ("torque",)),
    ChannelSpec("/mpc/status", "exo.MPCStatus", "session: MPC solve status and time per tick"),
    ChannelSpec("/mpc/score_forecast", "exo.ScoreForecast",
                "session: the MPC's score s_hat and its prediction one horizon ahead"),
    ChannelSpec("/safety/events", "exo.SafetyEvent",
                "session: safety supervisor events (limits enforced, sensor faults, holds)"),
    ChannelSpec("/safety/log", "foxglove.Log",
                "session: the safety events as foxglove.Log (hold error, limit warning, "
                "score episode info), for Foxglove's Log panel"),
    ChannelSpec("/robot_description", "std_msgs/String",
                "the plant's URDF with visual geometry, for Foxglove's 3D panel (animated by "
                "/foxglove/joint_states)"),
    ChannelSpec("/robot_description/adjusted", "std_msgs/String",
                "session: a semi-transparent second arm (links prefixed adjusted/), animated "
                "by /foxglove/adjusted_joint_states"),
    ChannelSpec("/foxglove/adjusted_joint_states", "foxglove.JointStates",
                "session: the adjusted reference q_d as foxglove.JointStates"),
)

CHANNELS: dict[str, ChannelSpec] = {c.topic: c for c in _CHANNELS}


@cache
def load_schema(schema_name: str) -> dict[str, Any]:
    """Load a registered JSON schema.

    Parameters
    ----------
    schema_name : str
        For example ``"exo.JointState"``.

    Returns
    -------
    dict
        The parsed schema.
    """
    res = SCHEMA_DIR.joinpath(f"{schema_name.replace('/', '.')}.json")
    if not res.is_file():
        raise SchemaError(f"no schema file for '{schema_name}' in the installed exo "
                          f"({SCHEMA_DIR}); reinstall exo (pip install exocli, or pip install . "
                          "in its repository)")
    return json.loads(res.read_text(encoding="utf-8"))


def schema_names() -> list[str]:
    """The names of every schema file shipped with exo, sorted."""
    return sorted(r.name.removesuffix(".json") for r in SCHEMA_DIR.iterdir()
                  if r.name.endswith(".json"))


@cache
def schema_bytes(schema_name: str) -> bytes:
    """The schema as it is embedded in MCAP files (compact, deterministic JSON)."""
    return json.dumps(load_schema(schema_name), sort_keys=True, separators=(",", ":")).encode()


def schema_version(schema: dict[str, Any]) -> int | None:
    """The ``x-exo-version`` of a parsed schema, or None when it has none."""
    v = schema.get("x-exo-version")
    return v if isinstance(v, int) else None


def channel(topic: str) -> ChannelSpec:
    """Look up a registered channel; unknown topics are a programming error."""
    try:
        return CHANNELS[topic]
    except KeyError:
        raise SchemaError(f"topic '{topic}' is not in exo's channel registry") from None
