"""Shared fixtures: small synthetic demonstration files (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exocli.demos import Demonstration, write_demonstration
from exocli.mcapio import McapWriter

JOINTS = ("J1", "J2", "J4")


def synthetic_demos(n: int = 3, seed: int = 0, joints: tuple[str, ...] = JOINTS
                    ) -> list[Demonstration]:
    """Smooth reach-like demonstrations of different durations, seeded."""
    rng = np.random.default_rng(seed)
    demos = []
    for k in range(n):
        dur = 4.0 + rng.uniform(0, 2)
        t = np.arange(0, dur, 0.01)
        z = t / dur
        shape = 10 * z**3 - 15 * z**4 + 6 * z**5
        bump = np.sin(np.pi * shape)
        amp = np.array([0.6, 1.0, 1.5])[: len(joints)] * (1 + 0.05 * rng.standard_normal())
        q = bump[:, None] * amp[None, :] + 0.1
        qd = np.gradient(q, t, axis=0)
        tau = 0.5 * np.sin(2 * np.pi * z)[:, None] * np.ones(len(joints))
        demos.append(Demonstration(joint_names=joints, t=t, q=q, qd=qd, tau_e=tau, tau_sea=tau,
                                   subject=f"S{k % 2}", repetition=k // 2, task="reach"))
    return demos


def write_demo_file(path: Path, demos: list[Demonstration]) -> Path:
    with McapWriter(path, parameters={"stage": "test"}, seeds={"seed": 0}) as w:
        start = 0
        for i, d in enumerate(demos):
            start = write_demonstration(w, i, d, start)
    return path


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    return write_demo_file(tmp_path / "demos.mcap", synthetic_demos())
