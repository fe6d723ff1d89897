"""``exo serve``: the planner as a service, and the secret both sides share.

The stage reads the models (the file I/O the runtime does not do), builds a
:class:`~exocli.runtime.Planner` with the robot's limits and runs a
:class:`~exocli.runtime.service.PlannerServer` until it is interrupted.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from exocli.errors import InputFileError, ParameterError

if TYPE_CHECKING:
    from exocli.runtime import Planner

#: Environment variable holding the shared secret when no --secret-file is given.
SECRET_ENV = "EXO_PLANNER_SECRET"


def read_secret(path: str | Path | None) -> bytes | None:
    """The shared secret: the file's bytes (surrounding whitespace dropped), else the
    ``EXO_PLANNER_SECRET`` variable, else None."""
    if path is None:
        env = os.environ.get(SECRET_ENV, "")
        return env.encode() or None
    try:
        data = Path(path).read_bytes().strip()
    except OSError as e:
        raise InputFileError(f"cannot read the secret file ({e.strerror})", path) from None
    if len(data) < 16:
        raise ParameterError(f"the secret in {path} has {len(data)} bytes; use at least 16 "
                             "(e.g. 'head -c 32 /dev/urandom | base64 > secret')")
    return data


def build_planner(promp_path: str | Path, grader_path: str | Path | None, *,
                  plant_path: str | Path | None = None, adjust: bool = True,
                  mpc_solver: str = "daqp") -> Planner:
    """A :class:`~exocli.runtime.Planner` on the model files, for the plant's limits."""
    from exocli.grader import NoGrader
    from exocli.pipeline import load_grader, load_promp
    from exocli.runtime import Planner
    from exocli.sim.params import load_plant
    from exocli.sim.session import session_config

    params = load_plant(plant_path)
    names = params.active_names
    loaded = load_promp(promp_path, joint_names=names)
    grader = NoGrader(names) if grader_path is None else load_grader(grader_path,
                                                                     joint_names=names)
    cfg = session_config(params, band_k=loaded.band_k, adjust=adjust, mpc_solver=mpc_solver)
    return Planner(loaded.model, grader, cfg)


def serve_stage(promp_path: str | Path, grader_path: str | Path | None, *, address: str,
                plant_path: str | Path | None = None, adjust: bool = True,
                mpc_solver: str = "daqp", secret_file: str | Path | None = None,
                allow_remote: bool = False) -> dict[str, str | int]:
    """Serve plans until SIGINT or SIGTERM; returns the counts of served and refused
    messages."""
    from exocli.runtime.service import PlannerServer

    secret = read_secret(secret_file)
    planner = build_planner(promp_path, grader_path, plant_path=plant_path, adjust=adjust,
                            mpc_solver=mpc_solver)
    server = PlannerServer(planner, address, secret=secret, allow_remote=allow_remote)
    stopping = {"now": False}

    def _stop(_sig: int, _frame: FrameType | None) -> None:
        stopping["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    bound = address if server.port is None else f"{address[:-2]}:{server.port}"
    print(f"exo serve: planning for {', '.join(planner.joint_names)} on {bound}"
          + (" (authenticated)" if secret else ""), file=sys.stderr, flush=True)
    try:
        server.serve(stop=lambda: stopping["now"])
    finally:
        server.close()
    return {"address": bound, "served": server.served, "refused": server.refused}
