"""mkdocs hook: the YAML reference page is generated from the pydantic models.

``docs/reference/yaml.md`` holds the marker ``<!-- yaml-reference -->``; this hook replaces
it by :func:`safefilter.experiment.yaml_reference.render_markdown` at build time, so the
page always matches what ``safefilter validate`` accepts.
"""

from __future__ import annotations

MARKER = "<!-- yaml-reference -->"


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 - the mkdocs hook signature
    if MARKER not in markdown:
        return markdown
    from safefilter.experiment.yaml_reference import render_markdown

    return markdown.replace(MARKER, render_markdown(heading_level=2))
