"""Compile the native allocator into a per-user cache, once per source and OSQP version.

The library is ``rtalloc_sqp.c`` + ``rtalloc_qp.c`` + ``rtalloc_timing.c`` with an OSQP workspace
generated for the 4-variable box QP (:func:`osqp_workspace`), built by the system C compiler
(``$CC``, else ``cc``) with ``-O2``, together with ``rtalloc_pyext.c`` (the hot call as a CPython
extension type) when Python's and numpy's headers are there: one shared object that is both an
extension module and a plain C library, so ctypes and the extension share one OSQP workspace.
It lands in ``<cache>/native/<key>/_rtalloc_native<EXT_SUFFIX>`` (or ``librtalloc_native.so``
without the headers), where the key hashes the C sources, the OSQP, numpy and Python versions,
the OSQP settings, the precision and the compiler's version line, so a change of any of them
builds a new library and never loads a stale one. The cache is ``$RTALLOC_CACHE_DIR``, else
``$XDG_CACHE_HOME/rtalloc``, else ``~/.cache/rtalloc``.

Concurrent first uses (several processes, e.g. campaign workers) take an exclusive ``flock`` on
``<key>.lock``; the one that builds writes into a private temporary folder and renames the
finished library into place, so no process ever sees a half-written file.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from importlib import resources
from pathlib import Path

from rtalloc.core.qp.osqp_solver import OSQPSettings

#: The C sources of the native library (``rtalloc/core/csrc``).
NATIVE_SOURCES = ("rtalloc_embedded.h", "rtalloc_sqp.c", "rtalloc_qp.c", "rtalloc_timing.c")
EXTENSION_SOURCE = "rtalloc_pyext.c"
LIBRARY_NAME = "librtalloc_native.so"
EXTENSION_NAME = "_rtalloc_native" + (sysconfig.get_config_var("EXT_SUFFIX") or ".so")


class NativeUnavailableError(RuntimeError):
    """The native engine cannot be built or loaded here (no C compiler, a failed build)."""


def cache_dir() -> Path:
    """Root of rtalloc's per-user cache."""
    env = os.environ.get("RTALLOC_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "rtalloc"


def source_text(name: str) -> str:
    return resources.files("rtalloc.core").joinpath("csrc").joinpath(name).read_text()


def osqp_workspace(folder: Path, osqp_settings: OSQPSettings, single_precision: bool) -> None:
    """OSQP's generated workspace (embedded mode 2, P's values updatable, A = I) for the SQP's
    4-variable box QP, with the Python back end's settings (no time limit: no clock)."""
    import numpy as np
    import osqp
    import scipy.sparse as sp

    n = 4
    P0 = sp.csc_matrix(np.triu(np.ones((n, n))) + n * np.eye(n))
    A = sp.identity(n, format="csc")
    solver = osqp.OSQP()
    kwargs = osqp_settings.as_kwargs()
    kwargs.pop("time_limit", None)
    solver.setup(P0, np.zeros(n), A, -np.ones(n), np.ones(n), verbose=False, **kwargs)
    solver.codegen(
        str(folder),
        parameters="matrices",
        extension_name=None,
        force_rewrite=True,
        use_float=single_precision,
    )


def compiler() -> str:
    """The C compiler to use; :class:`NativeUnavailableError` if there is none."""
    cc = os.environ.get("CC", "cc")
    path = shutil.which(cc)
    if path is None:
        raise NativeUnavailableError(
            f"no C compiler ({cc!r} is not on PATH): install one (e.g. gcc) or use engine='python'"
        )
    return path


def _compiler_version(cc: str) -> str:
    proc = subprocess.run([cc, "--version"], capture_output=True, text=True)
    return proc.stdout.splitlines()[0] if proc.stdout else cc


def cache_key(single_precision: bool, osqp_settings: OSQPSettings, cc: str) -> str:
    import numpy
    import osqp

    h = hashlib.sha256()
    h.update(f"python {sys.version} numpy {numpy.__version__}".encode())
    for name in (*NATIVE_SOURCES, EXTENSION_SOURCE):
        h.update(name.encode())
        h.update(source_text(name).encode())
    h.update(f"osqp {osqp.__version__} {osqp_settings!r} float={single_precision}".encode())
    h.update(_compiler_version(cc).encode())
    return h.hexdigest()[:20]


def library_path(single_precision: bool = False, osqp_settings: OSQPSettings | None = None) -> Path:
    """The compiled native library, built on first use (see the module docstring)."""
    osqp_settings = osqp_settings or OSQPSettings()
    cc = compiler()
    key = cache_key(single_precision, osqp_settings, cc)
    root = cache_dir() / "native"
    folder = root / key
    found = _built(folder)
    if found is not None:
        return found
    root.mkdir(parents=True, exist_ok=True)
    with open(root / f"{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        found = _built(folder)  # another process may have built it while we waited
        if found is None:
            found = _build(folder, cc, single_precision, osqp_settings)
    return found


def _built(folder: Path) -> Path | None:
    for name in (EXTENSION_NAME, LIBRARY_NAME):
        if (folder / name).exists():
            return folder / name
    return None


def is_extension(path: Path) -> bool:
    """True when the built library is also the CPython extension module."""
    return path.name == EXTENSION_NAME


def _build(folder: Path, cc: str, single_precision: bool, osqp_settings: OSQPSettings) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        work = Path(tmp)
        osqp_workspace(work / "osqp", osqp_settings, single_precision)
        for name in (*NATIVE_SOURCES, EXTENSION_SOURCE):
            (work / name).write_text(source_text(name))
        sources = sorted(str(p) for p in (work / "osqp" / "src").glob("*.c"))
        sources += [str(work / "osqp" / "workspace.c")]
        sources += [str(work / n) for n in NATIVE_SOURCES if n.endswith(".c")]
        includes = ["-I", str(work), "-I", str(work / "osqp")]
        includes += ["-I", str(work / "osqp" / "inc" / "public")]
        includes += ["-I", str(work / "osqp" / "inc" / "private")]
        defines = ["-DRTALLOC_SINGLE_PRECISION"] if single_precision else []
        base = [cc, "-O2", "-fPIC", "-shared", *defines, *includes]
        errors = []
        if not single_precision:  # the extension passes doubles
            import numpy

            py_inc = ["-I", sysconfig.get_paths()["include"], "-I", numpy.get_include()]
            out = work / EXTENSION_NAME
            cmd = [*base, *py_inc, *sources, str(work / EXTENSION_SOURCE), "-o", str(out), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode == 0:
                os.replace(out, folder / EXTENSION_NAME)
                return folder / EXTENSION_NAME
            errors.append(proc.stderr)  # e.g. no Python headers: the plain library will do
        out = work / LIBRARY_NAME
        cmd = [*base, *sources, "-o", str(out), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise NativeUnavailableError(
                f"building the native allocator failed ({' '.join(cmd[:3])} ...):\n"
                + "\n".join([*errors, proc.stderr])
            )
        os.replace(out, folder / LIBRARY_NAME)
        return folder / LIBRARY_NAME
