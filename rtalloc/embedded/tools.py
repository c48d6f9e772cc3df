"""Running the build tools of the generated code (cmake, the compilers, size, QEMU).

Compilation happens only here, where code is really generated per user (``rtalloc codegen``,
the Cortex-M builds); the native engine of the Python package is built at install. Every tool
runs with a time limit, and any failure, a missing tool or a time-out is a RuntimeError with
the tool's output: one line at the command line, never a hang.
"""

from __future__ import annotations

import subprocess

#: Time limit of one tool invocation [s]: a compile of the OSQP workspace takes seconds.
TOOL_TIMEOUT = 300.0
#: No contraction of a*b+c into fused multiply-adds: the generated C gives the same bits as the
#: host build and the Python engine wherever bit-identity is claimed (the M7 double replay).
STRICT_FP_FLAGS = ("-ffp-contract=off",)


def run_tool(
    cmd: list[str], timeout: float = TOOL_TIMEOUT, check: bool = True
) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` (output captured as text); RuntimeError when it cannot be started, runs
    over ``timeout`` or (with ``check``) exits non-zero."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError as exc:
        raise RuntimeError(f"{cmd[0]} not found: {exc}") from exc
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... took longer than {timeout:g} s") from exc
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed:\n{proc.stdout}\n{proc.stderr}")
    return proc
