"""What a soak samples of a running process: resident memory, open descriptors, log size."""

from __future__ import annotations

import os
from pathlib import Path


def proc_figures(pid: int) -> tuple[float, int]:
    """(resident memory [MiB], open descriptors) of a live process, from ``/proc``."""
    rss = 0.0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def folder_bytes(d: Path) -> int:
    """Bytes of the files under ``d`` (files renamed or removed meanwhile are skipped)."""
    total = 0
    for p in d.rglob("*"):
        try:
            total += p.stat().st_size if p.is_file() else 0
        except FileNotFoundError:
            pass
    return total
