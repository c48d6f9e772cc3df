"""The C library as firmware engineers build it: CMake, CTest, strict warnings, sanitizers, the
float and double builds, the installed package (``find_package(rtalloc)``), the version.

Each build is an ``rtalloc codegen`` folder (``generate(build=False)``) configured and built by
CMake here, and its C unit tests (``rtalloc_test.c``) run by CTest.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_tools

import rtalloc
from rtalloc.embedded import cortexm
from rtalloc.embedded.codegen import generate
from rtalloc.embedded.tools import run_tool

pytestmark = needs_tools(
    shutil.which("cmake") is not None and shutil.which("gcc") is not None, "cmake and gcc"
)


def build(folder: Path, single: bool, *options: str) -> Path:
    """Generate, configure with the tests on and ``options``, build; returns the build dir."""
    generate(folder, single_precision=single, build=False)
    out = folder / "build"
    precision = f"-DRTALLOC_SINGLE_PRECISION={'ON' if single else 'OFF'}"
    run_tool(["cmake", "-S", str(folder), "-B", str(out), "-DRTALLOC_BUILD_TESTS=ON",
              precision, *options], timeout=120)  # fmt: skip
    run_tool(["cmake", "--build", str(out), "-j", "2"], timeout=600)
    return out


#: The groups of rtalloc_test.c, each a CTest test.
C_GROUPS = ("random_fixed_yaw", "random_free_yaw", "invalid_input", "limits", "deadline",
            "baked_entry_point")  # fmt: skip


def ctest(build_dir: Path) -> str:
    proc = subprocess.run(["ctest", "--output-on-failure"], cwd=build_dir, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    log = (build_dir / "Testing" / "Temporary" / "LastTest.log").read_text()
    runs = re.findall(r"\) (\w+): checks (\d+) failures (\d+)", log)
    assert sorted(g for g, _, _ in runs) == sorted(C_GROUPS), log  # each group ran once
    assert all(int(f) == 0 and int(c) > 0 for _, c, f in runs), log
    assert sum(int(c) for _, c, _ in runs) > 50_000, log
    return log


@pytest.fixture(scope="module")
def builds(tmp_path_factory) -> dict[str, Path]:
    """The float build with strict warnings as errors, and the double build."""
    root = tmp_path_factory.mktemp("clib")
    return {
        "float": build(root / "float", True, "-DRTALLOC_STRICT_WARNINGS=ON"),
        "double": build(root / "double", False, "-DRTALLOC_STRICT_WARNINGS=ON"),
    }


@pytest.mark.parametrize("precision", ["float", "double"])
def test_c_unit_tests_pass_under_ctest(builds: dict[str, Path], precision: str) -> None:
    log = ctest(builds[precision])
    assert f"({precision})" in log
    # Every status of the 2 x 10,000 random commands is a known one, and most converged.
    converged = re.findall(r"random commands \((?:fixed|free) yaw\): converged (\d+)", log)
    assert len(converged) == 2, log  # a changed line must fail here, not check nothing
    assert all(int(n) > 9000 for n in converged), converged


def test_ctest_lists_each_group_as_its_own_test(builds: dict[str, Path]) -> None:
    """A firmware team sees which group failed: one CTest test per group, labelled."""
    out = subprocess.run(["ctest", "-N"], cwd=builds["double"], capture_output=True, text=True,
                         timeout=60, check=True).stdout  # fmt: skip
    for group in [*C_GROUPS, "fixed_sequence"]:
        assert f"rtalloc_{group}" in out, out
    assert f"Total Tests: {len(C_GROUPS) + 1}" in out
    slow = subprocess.run(["ctest", "-N", "-L", "slow"], cwd=builds["double"], text=True,
                          capture_output=True, timeout=60, check=True).stdout  # fmt: skip
    assert "Total Tests: 2" in slow


def test_float_build_tracks_the_double_build(builds: dict[str, Path]) -> None:
    """The fixed sequence (a flown circle, then saturating steps) in both precisions: the
    same answers to float accuracy (1e-3 rad and 1e-3 N)."""
    out = {}
    for precision, b in builds.items():
        text = subprocess.run([str(b / "rtalloc_test"), "--dump"], capture_output=True,
                              text=True, timeout=60, check=True).stdout  # fmt: skip
        out[precision] = np.array([[float(v) for v in line.split()] for line in text.splitlines()])
    f, d = out["float"], out["double"]
    assert f.shape == d.shape == (400, 5)
    assert np.all(np.isfinite(f))
    assert np.max(np.abs(f[:, 1:] - d[:, 1:])) < 1e-3


def test_sanitized_build_is_clean(tmp_path: Path) -> None:
    """AddressSanitizer and UBSan on every source (OSQP's generated code included), the tests
    as above: any out-of-bounds access, overflow or undefined behaviour aborts the run."""
    ctest(build(tmp_path / "asan", False, "-DRTALLOC_SANITIZE=ON", "-DCMAKE_BUILD_TYPE=Debug"))


def test_installed_package_is_found_by_cmake(tmp_path: Path) -> None:
    """``cmake --install`` then the firmware example (examples/firmware), a separate project:
    find_package(rtalloc), link rtalloc::rtalloc, run its allocation task."""
    b = build(tmp_path / "lib", True)
    prefix = tmp_path / "prefix"
    run_tool(["cmake", "--install", str(b), "--prefix", str(prefix)], timeout=120)
    app = Path(__file__).resolve().parent.parent / "examples" / "firmware"
    out_dir = tmp_path / "app"
    run_tool(["cmake", "-S", str(app), "-B", str(out_dir), f"-DCMAKE_PREFIX_PATH={prefix}"],
             timeout=120)  # fmt: skip
    run_tool(["cmake", "--build", str(out_dir)], timeout=120)
    out = subprocess.run([str(out_dir / "allocation_task")], capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    m = re.search(r"rtalloc (\S+): 1000 samples, converged (\d+), capped (\d+), fallbacks "
                  r"(\d+), non-finite (\d+)", out.stdout)  # fmt: skip
    assert m is not None, out.stdout
    assert m[1] == rtalloc.__version__ and int(m[2]) > 900 and m[4] == "0" and m[5] == "0"


def test_header_version_is_the_package_version() -> None:
    header = (Path(rtalloc.__file__).parent / "core" / "csrc" / "rtalloc_embedded.h").read_text()
    m = re.search(r'#define RTALLOC_VERSION "([^"]+)"', header)
    parts = [re.search(rf"#define RTALLOC_VERSION_{k} (\d+)", header) for k in
             ("MAJOR", "MINOR", "PATCH")]  # fmt: skip
    assert m is not None and m[1] == rtalloc.__version__
    assert ".".join(p[1] for p in parts if p) == rtalloc.__version__


@needs_tools(cortexm.tools_available(), "the cross tools")
def test_float_unit_tests_pass_on_the_cortex_m4f(tmp_path: Path) -> None:
    """The same C unit tests, float build, cross-compiled and run on QEMU's Cortex-M4F (the
    target's own float library: newlib's sinf, atan2f...)."""
    elf = cortexm.build_tests(tmp_path, "cortex-m4f", single_precision=True)
    code, out = cortexm.run_tests(elf, "cortex-m4f")
    m = re.search(r"rtalloc \S+ \(float\) all: checks (\d+) failures (\d+)", out)
    assert m is not None, out
    assert int(m[1]) > 100_000 and int(m[2]) == 0 and code == 0, out
