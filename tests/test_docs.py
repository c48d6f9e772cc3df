"""The documentation site: built with warnings as errors and every cross-reference checked, its
doctests run, its figure script run on a short flight, and proof that a broken reference or a
wrong doctest output fails the build. Python only (Sphinx in a subprocess)."""

from __future__ import annotations

import datetime
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import firmware_bridge.budget
import firmware_bridge.preflight
import rtalloc
from firmware_bridge.cli import build_parser as bridge_parser
from firmware_bridge.config import BridgeConfig
from rtalloc.cli import build_parser as rtalloc_parser

# The Sphinx builds take a core each: one worker runs them all (--dist loadgroup), so they never
# crowd out the wall-clock flights of the end-to-end tests.
pytestmark = pytest.mark.xdist_group("docs")

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _sphinx(src: Path, out: Path, builder: str = "html") -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "sphinx",
            "-E",
            "-W",
            "--keep-going",
            "-n",
            "-q",
            "-b",
            builder,
            str(src),
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("html")
    done = _sphinx(DOCS, out)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def test_the_site_builds_clean_and_offline(site: Path) -> None:
    index = (site / "index.html").read_text()
    assert f"rtalloc {rtalloc.__version__}" in index
    assert (site / "_static/mathjax/tex-svg.js").stat().st_size > 1_000_000  # MathJax, local
    method = (site / "method.html").read_text()
    assert "mathjax/tex-svg.js" in method and "https://cdn" not in method
    assert "\\tag{1}" in method or "(1)" in method
    for png in ("fig3_trajectory.png", "fig9_control_efforts.png"):
        assert (site / "_images" / png).exists()


def test_every_public_python_name_is_in_the_reference(site: Path) -> None:
    python = (site / "reference/python.html").read_text()
    for name in rtalloc.__all__:
        if name != "__version__":
            assert f'id="rtalloc.{name}"' in python, name
    for module in (firmware_bridge.budget, firmware_bridge.preflight):
        for name in module.__all__:
            assert f'id="{module.__name__}.{name}"' in python, name


def test_every_c_function_type_and_status_is_in_the_reference(site: Path) -> None:
    header = (ROOT / "rtalloc/core/csrc/rtalloc_embedded.h").read_text()
    c_page = (site / "reference/c.html").read_text()
    functions = re.findall(r"^\w[\w *]*?\b(rtalloc_\w+)\(", header, re.MULTILINE)
    types = re.findall(r"^} (rtalloc_\w+);", header, re.MULTILINE)
    statuses = re.findall(r"^\s+(RTALLOC_STATUS_\w+) =", header, re.MULTILINE)
    assert len(functions) >= 12 and len(types) == 4 and len(statuses) == 9
    for name in functions + types + statuses:
        assert name in c_page, name


def test_every_cli_option_and_config_key_is_in_the_reference(site: Path) -> None:
    cli = (site / "reference/cli.html").read_text()
    for parser in (rtalloc_parser(), bridge_parser()):
        subs = next(a for a in parser._actions if hasattr(a, "choices") and a.choices)
        for name, sub in subs.choices.items():
            assert f"{parser.prog} {name}" in cli, name
            for action in sub._actions:
                for opt in action.option_strings:
                    assert opt in cli, (name, opt)
    config = (site / "reference/config.html").read_text()
    for field in BridgeConfig.__dataclass_fields__:
        assert f"<code class=\"docutils literal notranslate\"><span class=\"pre\">{field}</span>" \
            in config, field  # fmt: skip


def test_the_doctests_pass(tmp_path: Path) -> None:
    done = _sphinx(DOCS, tmp_path, "doctest")
    assert done.returncode == 0, done.stdout + done.stderr
    report = (tmp_path / "output.txt").read_text()
    assert "0 failures in tests" in report and re.search(r"\b(1\d|[2-9]\d) tests\b", report)


def _broken_copy(tmp: Path, page: str) -> Path:
    """The site's configuration (conf.py and its extension: the same -W -n rules) around one
    page: the build takes seconds, and it is the configuration that is under test."""
    src = tmp / "docs"
    src.mkdir(parents=True)
    shutil.copy2(DOCS / "conf.py", src / "conf.py")
    shutil.copytree(DOCS / "_ext", src / "_ext")
    (src / "_static").mkdir()
    (src / "index.md").write_text(page)
    return src


def test_a_broken_cross_reference_fails_the_build(tmp_path: Path) -> None:
    sound = "# Fine\n\n```{eval-rst}\n.. autofunction:: rtalloc.load_waypoints\n```\n\n"
    good = _broken_copy(tmp_path / "good", sound + "See {py:func}`rtalloc.load_waypoints`.\n")
    done = _sphinx(good, tmp_path / "good-out")
    assert done.returncode == 0, done.stderr  # the same set-up builds a sound page
    src = _broken_copy(tmp_path / "bad", "# Broken\n\nSee {py:func}`rtalloc.no_such_function`.\n")
    done = _sphinx(src, tmp_path / "out")
    assert done.returncode != 0
    assert "rtalloc.no_such_function" in done.stderr


def test_a_wrong_doctest_output_fails(tmp_path: Path) -> None:
    page = "# Broken\n\n```{doctest}\n>>> 1 + 1\n3\n```\n"
    done = _sphinx(_broken_copy(tmp_path, page), tmp_path / "out", "doctest")
    assert done.returncode != 0
    assert "1 failure" in (tmp_path / "out" / "output.txt").read_text()


def test_the_figure_script_makes_every_figure_the_docs_show(tmp_path: Path) -> None:
    script = ROOT / "scripts/make-doc-figures.sh"
    env = {"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        ["bash", str(script), str(tmp_path), "2"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    shown = re.findall(r"figures/(fig\w+\.png)", (DOCS / "getting-started.md").read_text())
    assert len(shown) == 7
    for png in shown:
        assert (tmp_path / png).stat().st_size > 10_000, png


def test_the_version_is_the_same_everywhere(capsys) -> None:
    from firmware_bridge.cli import main as bridge_main
    from rtalloc.cli import main as rtalloc_main

    assert rtalloc_main(["--version"]) == 0
    assert bridge_main(["--version"]) == 0
    out = capsys.readouterr().out.split()
    assert out == ["rtalloc", rtalloc.__version__, "firmware-bridge", rtalloc.__version__]
    header = (ROOT / "rtalloc/core/csrc/rtalloc_embedded.h").read_text()
    assert f'#define RTALLOC_VERSION "{rtalloc.__version__}"' in header
    assert f"## {rtalloc.__version__}" in (DOCS / "changelog.md").read_text()


def test_the_readme_is_a_front_page_whose_commands_and_links_hold() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    ci = (ROOT / ".ci/run").read_text().strip().splitlines()[-1]
    assert ci in readme  # the test command is exactly what CI runs
    for link in re.findall(r"\]\(([^)#]+)\)", readme):
        assert (ROOT / link).exists(), link


#: The short commands the docs show, run here exactly as shown (``.venv/bin/`` is this
#: interpreter's folder).
SHORT_COMMANDS = (
    ".venv/bin/rtalloc allocate --tau 6 0 0",
    ".venv/bin/rtalloc simulate --duration 2 --no-figures --quiet --out sim-2s",
)


def _shown_commands() -> list[tuple[str, str, bool]]:
    """(page, command line, marked long-running or needing hardware) for every shell block."""
    out = []
    for page in [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]:
        if "_build" in page.parts:
            continue
        for block in re.findall(r"```(?:sh|bash|console)\n(.*?)```", page.read_text(), re.S):
            marked = False
            for line in block.splitlines():
                text = line.strip()
                if text.startswith(("# long run", "# needs")):
                    marked = True
                elif text and not text.startswith("#"):
                    long = marked or "# long run" in text or "# needs" in text
                    out.append((page.name, text, long))
    return out


def test_every_shell_command_shown_is_run_here_or_marked_long(tmp_path: Path) -> None:
    shown = _shown_commands()
    assert len(shown) >= 15
    unmarked = [(page, cmd) for page, cmd, long in shown if not long]
    assert sorted(cmd for _, cmd in unmarked) == sorted(SHORT_COMMANDS), unmarked
    bin_dir = Path(sys.executable).parent
    for cmd in SHORT_COMMANDS:
        argv = cmd.replace(".venv/bin/", f"{bin_dir}/").split()
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert done.returncode == 0, (cmd, done.stdout[-2000:], done.stderr[-2000:])
    assert (tmp_path / "sim-2s" / "metrics.json").exists()


#: Tables that are not measurements (indexes, lists of what was tried, inputs).
NOT_MEASURED = ("| benchmark | command |", "| attack or fault |", "| spec | manoeuvre |",
                "| scenario | methods |", "| page | what is there |")  # fmt: skip
MEASURED = re.compile(r"^Measured (\d{4}-\d{2}-\d{2}) \(commit `([0-9a-f]{7,40})`\)\.$")


def _tables(text: str) -> list[tuple[int, str]]:
    """``(line index after the table, header)`` of each pipe table."""
    lines, out, i = text.splitlines(), [], 0
    while i < len(lines) - 2:
        if lines[i].startswith("|") and re.fullmatch(r"\|[-:| ]+\|", lines[i + 1].strip()):
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            out.append((j, lines[i]))
            i = j
        else:
            i += 1
    return out


def test_every_benchmark_table_says_when_it_was_measured() -> None:
    """Under every table of measured figures, in the guides, the performance and reliability
    pages and the README: "Measured DATE (commit `HASH`)." with a real date."""
    pages = [DOCS / "performance.md", DOCS / "reliability.md", ROOT / "README.md",
             *sorted((DOCS / "guides").glob("*.md"))]  # fmt: skip
    checked = 0
    for page in pages:
        lines = page.read_text().splitlines()
        for end, header in _tables(page.read_text()):
            if header.startswith(NOT_MEASURED):
                continue
            after = next((ln for ln in lines[end : end + 3] if ln.strip()), "")
            m = MEASURED.match(after)
            assert m, f"{page.name}: the table '{header[:60]}' does not say when it was measured"
            assert datetime.date.fromisoformat(m.group(1)) <= datetime.date.today(), after
            checked += 1
    assert checked >= 20
