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


def _imports(nodes: list[ast.stmt]) -> set[str]:
    found: set[str] = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            found.update(a.name for a in n.names)
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            found.add(n.module)
            found.update(f"{n.module}.{a.name}" for a in n.names)
    return found


def _is_type_checking(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _top_level_imports(path: Path) -> set[str]:
    """Modules imported at module level, ``if TYPE_CHECKING:`` blocks included: a cycle among
    type-level imports is still a cycle of the design (not inside functions: those run later
    and are a room's own business)."""
    tree = ast.parse(path.read_text())
    nodes = list(tree.body)
    for n in tree.body:
        if _is_type_checking(n):
            assert isinstance(n, ast.If)
            nodes.extend(n.body)
    return _imports(nodes)


def _all_imports(path: Path) -> set[str]:
    """Every import anywhere in the module (functions too): what a room depends on."""
    return _imports([n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.stmt)])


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


#: Which rooms each room may import, in any import (dependencies point one way). A room is a
#: sub-package (``rtalloc.core``, ``firmware_bridge.sitl``) or a package's own top-level
#: modules (``firmware_bridge``); ``rtalloc.cli_args`` is the command lines' shared helpers.
ALLOWED = {
    "rtalloc.core": set(),
    "rtalloc.sim": {"rtalloc.core"},
    "rtalloc.rt": {"rtalloc.core", "rtalloc.sim"},
    "rtalloc.embedded": {"rtalloc.core", "rtalloc.sim"},  # processor in the loop flies sim
    "rtalloc.campaign": {"rtalloc.core", "rtalloc.sim"},
    "firmware_bridge.sitl": {"firmware_bridge", "rtalloc.core", "rtalloc.sim", "rtalloc.rt"},
    # The daemon's modules; only its CLI starts the SITL peer (firmware-bridge sitl).
    "firmware_bridge": {"rtalloc.core", "rtalloc.sim", "rtalloc.rt", "rtalloc.cli_args"},
}
#: Modules that wire rooms together (command lines, package front doors).
WIRING = {"rtalloc", "rtalloc.cli", "rtalloc.__main__", "rtalloc.cli_args", "firmware_bridge.cli",
          "firmware_bridge.__main__"}  # fmt: skip


def _room(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    sub = ".".join(parts[:2])
    return sub if sub in ALLOWED else (module if module in WIRING else parts[0])


def test_every_room_depends_one_way() -> None:
    seen = set()
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            module = _module_name(path)
            room = _room(module)
            if room in WIRING or room is None:
                continue
            seen.add(room)
            for dep in _all_imports(path):
                dep_room = _room(dep)
                if dep_room is None or dep_room == room:
                    continue
                assert dep_room in ALLOWED[room], f"{path.relative_to(ROOT)} imports {dep}"
    assert seen == set(ALLOWED)  # every room was checked
