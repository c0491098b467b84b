"""Sphinx configuration of sb3-ersac's documentation site.

Build (warnings are errors, as in scripts/test.sh):
    .venv/bin/python -m sphinx -W --keep-going -b html docs docs/_build/html
The pages stay Markdown (MyST). The raw run data under docs/results/ is linked to, never built or copied.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # autodoc imports the checkout's sb3_ersac (installed or not)

import sb3_ersac  # noqa: E402

project = "sb3-ersac"
author = "sb3-ersac contributors"
copyright = "2026, sb3-ersac contributors"
release = version = sb3_ersac.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinxarg.ext",
]
source_suffix = {".md": "markdown"}
root_doc = "index"
# docs/results/ holds the study's raw runs and report files: pages link to them, the build skips them.
exclude_patterns = ["_build", "results/**", "Thumbs.db", ".DS_Store"]

myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3  # `[text](page.md#a-heading)` links, as GitHub renders them

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}

html_theme = "furo"
html_title = f"sb3-ersac {release}"
html_static_path = ["_static"]
html_css_files = ["study-tables.css"]  # the report's tables, one mean ± std per cell on a line


# -- Links into docs/results/ -------------------------------------------------------------------------
# The pages link to the study's raw runs and report files (folders, .md, .csv, .png) in docs/results/.
# Those are not pages of the site and are not copied into it: each such link points at the file in the
# source tree, relative to the built HTML (docs/_build/html/... -> docs/results/...), or under
# RESULTS_URL when the site is published apart from a checkout.
RESULTS_URL: str | None = None
RESULTS = ROOT / "docs" / "results"


def _results_uri(app, docname: str, target: str) -> str | None:
    """The URI of ``target`` (a link on page ``docname``) if it lies in docs/results/, else None."""
    if "://" in target or target.startswith(("#", "mailto:")):
        return None
    path, _, anchor = target.partition("#")
    if path.removesuffix(".md") in app.env.found_docs:  # a page of the site, e.g. results.md itself
        return None
    # MyST hands on a file link relative to the page, a page link relative to docs/ and without ".md"
    candidates = [(Path(app.srcdir) / docname).parent / path, Path(app.srcdir) / path]
    candidates += [candidate.with_name(candidate.name + ".md") for candidate in candidates]
    found = [candidate.resolve() for candidate in candidates if candidate.exists()]
    inside = [candidate for candidate in found if candidate == RESULTS or RESULTS in candidate.parents]
    if not inside:
        return None
    relative = inside[0].relative_to(RESULTS).as_posix() + ("/" if path.endswith("/") else "")
    if RESULTS_URL:
        base = RESULTS_URL.rstrip("/")
    else:
        up = "../" * docname.count("/")
        base = up + Path(os.path.relpath(RESULTS, app.outdir)).as_posix()
    return f"{base}/{relative}" + (f"#{anchor}" if anchor else "")


def _link_results_in_place(app, doctree) -> None:
    from docutils import nodes
    from sphinx import addnodes

    for node in list(doctree.findall(lambda n: isinstance(n, (addnodes.pending_xref, addnodes.download_reference)))):
        uri = _results_uri(app, app.env.docname, node.get("reftarget", ""))
        if uri is not None:
            node.replace_self(nodes.reference("", "", *node.children, refuri=uri, internal=False))


def setup(app):
    # before Sphinx collects downloads (which would copy the files) and before MyST resolves references
    app.connect("doctree-read", _link_results_in_place, priority=100)
