"""A one-line description of the machine a benchmark ran on."""

from __future__ import annotations

import os
import platform


def machine() -> str:
    """CPU model (from /proc/cpuinfo where available), core count and Python version."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"
