"""Machine description printed by every benchmark."""

from __future__ import annotations

import os
import platform


def machine() -> str:
    """One line: CPU model, cores, Python, numpy."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numpy

    return (f"machine: {cpu}; {os.cpu_count()} cores; {platform.system()} {platform.machine()}; "
            f"Python {platform.python_version()}; numpy {numpy.__version__}")
