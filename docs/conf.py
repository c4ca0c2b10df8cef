"""Sphinx configuration of the canarm-hil documentation site.

Build it with ``python -m sphinx -W --keep-going -b html docs site`` (tests/test_docs.py does, into a
temporary directory). The pages are Markdown (MyST), so they read the same on GitHub.
"""

import sys
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE / "_ext"))  # scenario_reference: the scenario reference, built from hil.config.scenario
sys.path.insert(0, str(HERE.parent))  # the project itself, for sphinx-click and scenario_reference

project = "canarm-hil"
author = "the canarm-hil authors"
copyright = "the canarm-hil authors"
try:
    release = metadata.version("canarm-hil")
except metadata.PackageNotFoundError:  # pragma: no cover - building from a tree that is not installed
    release = "unknown"

extensions = [
    "myst_parser",  # Markdown pages
    "sphinx_click",  # the CLI reference, from hil.cli's click commands
    "sphinxcontrib.mermaid",  # ```mermaid diagrams, as GitHub renders them
    "scenario_reference",  # the scenario reference, from hil.config.scenario's dataclasses
]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext"]

myst_heading_anchors = 3  # GitHub-style #anchors for headings down to ###, so links work on both
myst_fence_as_directive = ["mermaid"]  # a ```mermaid fence is a diagram on the site as on GitHub
myst_enable_extensions = ["colon_fence"]

html_theme = "furo"
html_title = "canarm-hil"
html_static_path: list[str] = []
version = release


def _literal_stars(app, ctx, lines):
    """Click help is plain text, sphinx-click reads it as reStructuredText: a rule such as
    ``error:*:0.01`` must not open an emphasis."""
    lines[:] = [line if line.lstrip().startswith("..") else line.replace("*", r"\*") for line in lines]


def setup(app):
    for event in ("sphinx-click-process-options", "sphinx-click-process-description",
                  "sphinx-click-process-arguments", "sphinx-click-process-epilog"):
        app.connect(event, _literal_stars)
