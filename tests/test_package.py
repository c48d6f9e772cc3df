"""The package's shape: no import cycles, a light ``import rtalloc``, one version, entry points."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import rtalloc

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rtalloc", "firmware_bridge")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _top_level_imports(path: Path) -> set[str]:
    """Modules imported at module level (not inside functions: those run later)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for n in tree.body:  # `if TYPE_CHECKING:` blocks are not run, so not looked into
        if isinstance(n, ast.Import):
            found.update(a.name for a in n.names)
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            found.add(n.module)
            found.update(f"{n.module}.{a.name}" for a in n.names)
    return found


def test_no_import_cycles() -> None:
    modules = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {
        m: {d for d in _top_level_imports(p) if d in modules and d != m} for m, p in modules.items()
    }
    # Only explicit imports are edges: the implicit import of a parent package's __init__ is
    # not one (Python gives a submodule the partly initialised package).
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                cycle = [*stack[stack.index(d) :], d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)


def test_import_rtalloc_is_light() -> None:
    code = (
        "import sys, rtalloc\n"
        "heavy = [m for m in ('qpsolvers', 'scipy.interpolate', 'matplotlib', 'pymavlink')"
        " if m in sys.modules]\n"
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_one_version_and_module_entry_point() -> None:
    from importlib.metadata import version

    assert version("rtalloc") == rtalloc.__version__
    out = subprocess.run(
        [sys.executable, "-m", "rtalloc", "allocate", "--tau", "1", "0", "0", "--method",
         "analytic"], capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "converged" in out.stdout


#: Which rooms each room of rtalloc may import (dependencies point one way).
ALLOWED = {
    "core": {"core"},
    "sim": {"core", "sim"},
    "rt": {"core", "sim", "rt"},
    "embedded": {"core", "embedded"},
}


def test_rooms_depend_one_way() -> None:
    for room, allowed in ALLOWED.items():
        for path in (ROOT / "rtalloc" / room).rglob("*.py"):
            for dep in _top_level_imports(path):
                parts = dep.split(".")
                if parts[0] == "rtalloc" and len(parts) > 1 and parts[1] in ALLOWED:
                    assert parts[1] in allowed, f"{path.relative_to(ROOT)} imports {dep}"
