"""Generate the exoskeleton URDF from :class:`~exocli.sim.params.PlantParams`.

The chain is base (fixed shoulder mount) -> J1 .. J5; inactive joints become ``fixed``
joints, so PyBullet's movable joints are exactly the active ones. Four extra fixed links
carry a wearer's segments: two points on the upper arm and two on the forearm (see
``[wearer_attachment]`` in ``plant.toml``), 1e-4 kg when nobody wears the robot.
``ExoPlant.set_wearer`` reloads the URDF with the wearer's masses baked in: PyBullet caches
its inverse-dynamics tree per body, so ``changeDynamics`` would leave
``calculateInverseDynamics`` / ``calculateMassMatrix`` inconsistent with the simulation.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

from exocli.sim.params import PlantParams

#: Mass of an empty wearer point link, kg (zero-mass links are avoided in PyBullet).
EMPTY_MASS = 1e-4
EMPTY_INERTIA = 1e-8

#: Names of the wearer point links, in order (upper arm proximal, distal, forearm p, d).
WEARER_LINKS = ("wearer_upper_arm_0", "wearer_upper_arm_1", "wearer_forearm_0", "wearer_forearm_1")


def _f(v: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def _link_xml(name: str, mass: float, com: tuple[float, ...], inertia: tuple[float, ...]) -> str:
    return (
        f'  <link name="{name}">\n'
        f'    <inertial>\n      <origin xyz="{_f(com)}" rpy="0 0 0"/>\n'
        f'      <mass value="{mass:.9g}"/>\n'
        f'      <inertia ixx="{inertia[0]:.9g}" ixy="0" ixz="0" iyy="{inertia[1]:.9g}" iyz="0"'
        f' izz="{inertia[2]:.9g}"/>\n    </inertial>\n  </link>\n'
    )


WearerPoints = list[tuple[float, float, float]]


def urdf_text(params: PlantParams, mass_scale: float = 1.0,
              wearer: WearerPoints | None = None) -> str:
    """URDF of the exoskeleton.

    Parameters
    ----------
    params : PlantParams
    mass_scale : float
        Multiplies every link mass and inertia (the robot model's mass error).
    wearer : list of 4 (mass kg, transverse inertia kg m^2, axial inertia kg m^2), optional
        The wearer point links (order of ``WEARER_LINKS``); None = nobody (1e-4 kg).

    Returns
    -------
    str
        The URDF document.
    """
    s = mass_scale
    out = ['<?xml version="1.0"?>\n<robot name="exo">\n']
    out.append(_link_xml("base", params.base_mass, (0.0, 0.0, 0.0), (0.01, 0.01, 0.01)))
    parent = "base"
    for j in params.joints:
        lk = j.link
        out.append(_link_xml(lk.name, lk.mass * s, lk.com, tuple(i * s for i in lk.inertia)))
        if j.active:
            out.append(
                f'  <joint name="{j.name}" type="revolute">\n'
                f'    <parent link="{parent}"/>\n    <child link="{lk.name}"/>\n'
                f'    <origin xyz="{_f(j.origin)}" rpy="0 0 0"/>\n'
                f'    <axis xyz="{_f(j.axis)}"/>\n'
                # lower > upper: PyBullet adds no hard limit; the plant enforces the range.
                f'    <limit lower="1" upper="-1" effort="{j.peak_torque:.9g}"'
                f' velocity="{j.velocity_limit:.9g}"/>\n'
                f'    <dynamics damping="0" friction="0"/>\n  </joint>\n'
            )
        else:
            out.append(
                f'  <joint name="{j.name}" type="fixed">\n'
                f'    <parent link="{parent}"/>\n    <child link="{lk.name}"/>\n'
                f'    <origin xyz="{_f(j.origin)}" rpy="0 0 0"/>\n  </joint>\n'
            )
        parent = lk.name
    attach = [
        (params.upper_arm_link, params.upper_arm_span[0]),
        (params.upper_arm_link, params.upper_arm_span[1]),
        (params.forearm_link, params.forearm_span[0]),
        (params.forearm_link, params.forearm_span[1]),
    ]
    pts = wearer if wearer is not None else [(EMPTY_MASS, EMPTY_INERTIA, EMPTY_INERTIA)] * 4
    for name, (link, dist), (pm, pt, pa) in zip(WEARER_LINKS, attach, pts, strict=True):
        out.append(_link_xml(name, pm, (0.0, 0.0, 0.0), (pt, pt, pa)))
        out.append(
            f'  <joint name="{name}_joint" type="fixed">\n'
            f'    <parent link="{link}"/>\n    <child link="{name}"/>\n'
            f'    <origin xyz="0 0 {-dist:.9g}" rpy="0 0 0"/>\n  </joint>\n'
        )
    out.append("</robot>\n")
    return "".join(out)


def urdf_file(params: PlantParams, mass_scale: float = 1.0,
              wearer: WearerPoints | None = None) -> Path:
    """Write the URDF to a cache file (named by its content hash) and return its path.

    Parameters
    ----------
    params : PlantParams
    mass_scale : float
    wearer : list of 4 (mass, transverse inertia, axial inertia), optional

    Returns
    -------
    Path
        ``<tempdir>/exocli-urdf/exo-<sha>.urdf``; reused if it already exists.
    """
    text = urdf_text(params, mass_scale, wearer)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / "exocli-urdf"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"exo-{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".{digest}.tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    return path
