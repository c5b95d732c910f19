"""Sphinx configuration of duav's documentation (``python3 -m testbed docs`` builds it)."""

from __future__ import annotations

import os
import sys
from importlib import metadata
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path[:0] = [str(DOCS / "_ext"), str(ROOT)]
# the build runs the project's own commands (`duav ...`): the interpreter building the docs is the one whose `duav`
# they run, whether or not its venv is activated
os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

project = "duav"
author = "the duav authors"
copyright = "the duav authors, MIT licence"
release = metadata.version("duav")
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinxarg.ext",
    "sphinxcontrib.programoutput",
    "duav_docs",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "figures/*.json"]
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
nitpicky = False
suppress_warnings: list[str] = []

html_theme = "furo"
html_title = f"duav {release}"
html_static_path = ["_static"]
html_css_files = ["duav.css"]

autodoc_typehints = "description"
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}

programoutput_use_ansi = False
# MathJax 3 from the sphinx-mathjax-offline package, copied into the site by duav_docs (the package's own extension
# does the same copy but does not declare itself safe for a parallel build): the equations render without a network
mathjax_path = "mathjax/tex-chtml.js"

# the help texts name flags (--channel): no typographic dashes or quotes
smartquotes = False
