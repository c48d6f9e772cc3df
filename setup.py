"""The native SQP engine as an optional compiled extension, built at install time.

``pip install .`` (or ``-e .``, or ``python -m build``) generates OSQP's embedded workspace for
the 4-variable box QP (``rtalloc/core/native/workspace.py``, loaded by path: the package itself
is not importable in the build environment) and compiles it with the C SQP of
``rtalloc/core/csrc`` and the CPython call of ``rtalloc_pyext.c`` into
``rtalloc.core.native._rtalloc_native``. The extension is optional: when the workspace cannot be
generated or no compiler works, the install still succeeds, says so once, and
``engine="auto"`` uses the Python engine. ``-ffp-contract=off``: no fused multiply-adds, so the
native engine's results are the same bits on x86-64 and aarch64 (the cross-engine tests compare
them bit for bit).

A second optional extension, ``firmware_bridge._framing_native``, is the bridge's MAVLink frame
scan in C (``firmware_bridge/csrc/framing_native.c``); without it the bridge scans in Python.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
CSRC = HERE / "rtalloc" / "core" / "csrc"
NATIVE = "rtalloc.core.native._rtalloc_native"
#: The MAVLink frame scan of firmware_bridge.framing, compiled (plain C, no workspace).
FRAMING = "firmware_bridge._framing_native"
#: Same code on every platform: no contraction of a*b+c into an FMA (gcc, clang).
STRICT_FP = ["-ffp-contract=off"]


def _warn(text: str) -> None:
    print(f"rtalloc: {text}", file=sys.stderr)


def _load_workspace_module():  # type: ignore[no-untyped-def]
    path = CSRC.parent / "native" / "workspace.py"
    spec = importlib.util.spec_from_file_location("_rtalloc_workspace", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildNative(build_ext):
    """Generate the OSQP workspace, then build the extension; any failure leaves it out."""

    def build_extension(self, ext: Extension) -> None:
        if ext.name == FRAMING:
            self._build_framing(ext)
            return
        if ext.name != NATIVE:
            super().build_extension(ext)
            return
        try:
            self._add_workspace(ext)
            if self.compiler.compiler_type == "unix":
                ext.extra_compile_args = [*ext.extra_compile_args, *STRICT_FP]
            super().build_extension(ext)
        except Exception as exc:  # optional: an install without it still works (Python engine)
            if os.environ.get("RTALLOC_REQUIRE_NATIVE"):  # CI: a failed build fails the install
                raise RuntimeError(f"the native engine failed to build: {exc}") from exc
            _warn(f"the native engine was not built ({exc}); engine='auto' will use Python")

    def _build_framing(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as exc:  # optional: firmware_bridge.framing then scans in Python
            if os.environ.get("RTALLOC_REQUIRE_NATIVE"):
                raise RuntimeError(f"the compiled MAVLink scan failed to build: {exc}") from exc
            _warn(f"the compiled MAVLink scan was not built ({exc}); the bridge scans in Python")

    def _add_workspace(self, ext: Extension) -> None:
        import numpy

        folder = Path(self.build_temp) / "osqp_workspace"
        workspace = _load_workspace_module()
        workspace.generate_workspace(folder)
        digest = workspace.source_digest(lambda name: (CSRC / name).read_text())
        ext.define_macros = [*ext.define_macros, ("RTALLOC_SOURCE_DIGEST", f'"{digest}"')]
        ext.sources = [
            *ext.sources,
            *sorted(str(p) for p in (folder / "src").glob("*.c")),
            str(folder / "workspace.c"),
        ]
        ext.include_dirs = [
            *ext.include_dirs,
            str(CSRC),
            str(folder),
            str(folder / "inc" / "public"),
            str(folder / "inc" / "private"),
            numpy.get_include(),
        ]


native = Extension(
    NATIVE,
    sources=[
        str((CSRC / name).relative_to(HERE))
        for name in (
            "rtalloc_sqp.c",
            "rtalloc_qp.c",
            "rtalloc_timing.c",
            "rtalloc_flight.c",
            "rtalloc_rtloop.c",
            "rtalloc_pyext.c",
        )
    ],
    libraries=["m", "pthread"] if os.name == "posix" else [],
    optional=True,
)

framing = Extension(FRAMING, sources=["firmware_bridge/csrc/framing_native.c"], optional=True)

setup(ext_modules=[native, framing], cmdclass={"build_ext": BuildNative})
