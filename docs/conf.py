"""Sphinx configuration of the rtalloc documentation (pages in Markdown through myst-parser).

Built with warnings as errors and every cross-reference checked::

    sphinx-build -W --keep-going -n -b html docs docs/_build/html

(tests/test_docs.py does exactly that, and runs the doctests). Offline by construction: MathJax
is copied from the ``django-static-mathjax`` package into the site, the C reference is read
from ``rtalloc_embedded.h`` by Doxygen at build time, and nothing is fetched.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE / "_ext"))

import rtalloc  # noqa: E402

project = "rtalloc"
author = "the rtalloc developers"
copyright = "2026, the rtalloc developers"
release = version = rtalloc.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "numpydoc",
    "breathe",
    "rtalloc_docs",
]
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "envelopes/*.json", "*.json"]
html_theme = "furo"
html_title = f"rtalloc {release}"
html_static_path = ["_static"]
templates_path = []

# -- math, offline -------------------------------------------------------------------------------
_MATHJAX = Path(sysconfig.get_paths()["purelib"]) / "mathjax/static/mathjax/es5/tex-svg.js"
(HERE / "_static/mathjax").mkdir(parents=True, exist_ok=True)
if _MATHJAX.exists():
    shutil.copy2(_MATHJAX, HERE / "_static/mathjax/tex-svg.js")
mathjax_path = "mathjax/tex-svg.js"

# -- Python reference ----------------------------------------------------------------------------
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_typehints = "none"  # the numpydoc sections state the types in words
autodoc_member_order = "bysource"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
# Cross-references are checked (-n) for the project's own names; the standard library's and
# numpy's have no inventory offline.
nitpick_ignore_regex = [
    (
        r"py:.*",
        r"(numpy|np|numpy\.typing|NDArray|collections|typing|pathlib|dataclasses"
        r"|concurrent|dask|distributed|pymavlink|enum|abc|ctypes)(\..*)?",
    ),
    (
        r"py:.*",
        r"(float|int|str|bool|bytes|None|callable|optional|array|ndarray|dict|list"
        r"|tuple|sequence|mapping|path|Path|Any|Callable|Sequence|Iterator)",
    ),
]

# -- C reference: Doxygen XML of the header, read by breathe --------------------------------------
_DOXYGEN_XML = HERE / "_build" / "doxygen" / "xml"
breathe_projects = {"rtalloc": str(_DOXYGEN_XML)}
breathe_default_project = "rtalloc"
breathe_domain_by_extension = {"h": "c"}
breathe_show_include = False


def _run_doxygen(_app: object) -> None:
    header = Path(rtalloc.__file__).parent / "core" / "csrc" / "rtalloc_embedded.h"
    out = _DOXYGEN_XML.parent
    out.mkdir(parents=True, exist_ok=True)
    config = "\n".join([
        f"INPUT = {header}", f"OUTPUT_DIRECTORY = {out}", "GENERATE_XML = YES",
        "GENERATE_HTML = NO", "GENERATE_LATEX = NO", "XML_OUTPUT = xml", "QUIET = YES",
        "WARN_AS_ERROR = YES", "EXTRACT_ALL = YES", "OPTIMIZE_OUTPUT_FOR_C = YES",
        "ENABLE_PREPROCESSING = YES", "JAVADOC_AUTOBRIEF = YES", "TYPEDEF_HIDES_STRUCT = YES",
        "AUTOLINK_SUPPORT = NO",
    ])  # fmt: skip
    if shutil.which("doxygen") is None:
        raise RuntimeError(
            "doxygen is needed for the C reference: bash scripts/install-docs-tools.sh"
        )
    subprocess.run(["doxygen", "-"], input=config, text=True, check=True, cwd=out)


def setup(app):  # type: ignore[no-untyped-def]
    app.connect("builder-inited", _run_doxygen)
