"""mkdocs hooks: pages generated from the code at build time.

- ``<!-- yaml-reference -->`` (``docs/reference/yaml.md``) becomes
  :func:`safefilter.experiment.yaml_reference.render_markdown`: the key, type, default and
  description of every key of an experiment file, walked from the pydantic models, so the
  page always matches what ``safefilter validate`` accepts;
- ``<!-- cli-reference -->`` (``docs/reference/cli.md``) becomes the ``--help`` of the
  command line and of each of its commands, from the argparse parser itself.
"""

from __future__ import annotations

import argparse
import os

YAML_MARKER = "<!-- yaml-reference -->"
CLI_MARKER = "<!-- cli-reference -->"


def cli_reference() -> str:
    """The help of ``safefilter`` and of every command, as Markdown."""
    from safefilter.cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "80"  # argparse wraps to the terminal's width: make it fixed
    try:
        parser = build_parser()
        parser.prog = "safefilter"
        out = ["```text", parser.format_help().rstrip(), "```", ""]
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    sub.prog = f"safefilter {name}"
                    out += [f"## safefilter {name}", "", "```text", sub.format_help().rstrip()]
                    out += ["```", ""]
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    return "\n".join(out)


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 - the mkdocs hook signature
    if YAML_MARKER in markdown:
        from safefilter.experiment.yaml_reference import render_markdown

        markdown = markdown.replace(YAML_MARKER, render_markdown(heading_level=2))
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_reference())
    return markdown
