"""A griffe extension: the reST bits of safefilter's numpydoc docstrings, as Markdown.

The docstrings follow numpydoc, which mkdocstrings parses, but their prose uses a few
reStructuredText constructs that Markdown would show verbatim. Before rendering, this
extension rewrites, in every docstring of the package:

- roles, ``:class:`~safefilter.filter.CBFQPFilter```, ``:func:`load_results```, ``:meth:``,
  ``:attr:``, ``:data:``, ``:mod:``, ``:math:``, into code that links to the object's
  reference when the name resolves in the package (an *optional* cross-reference: a name
  that is not rendered anywhere stays plain code, without a warning);
- simple tables (``=====  =====`` borders) into Markdown tables;
- ``.. math::`` blocks into fenced code blocks.

Loaded by ``mkdocs.yml`` (``extensions: [docs/griffe_rst.py]``), relative to the repository
root, where ``mkdocs build`` runs.
"""

from __future__ import annotations

import html
import re
from typing import Any

import griffe

ROLE = re.compile(r":(class|func|meth|attr|data|mod|obj|exc|math):`([^`]+)`")
BORDER = re.compile(r"^(\s*)(=+)(\s+=+)+\s*$")


class RestToMarkdown(griffe.Extension):
    """Rewrite the reST roles, tables and math blocks of every docstring (see the module)."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        if pkg.name != "safefilter":
            return
        seen: set[int] = set()
        stack: list[griffe.Object] = [pkg]
        while stack:
            obj = stack.pop()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if obj.docstring is not None:
                obj.docstring.value = convert(obj.docstring.value, obj, loader)
            for member in obj.members.values():
                if not member.is_alias:
                    stack.append(member)  # type: ignore[arg-type]


def convert(text: str, obj: griffe.Object, loader: griffe.GriffeLoader) -> str:
    """The docstring ``text`` of ``obj`` with roles, simple tables and math blocks rewritten."""
    text = _math_blocks(text)
    text = _tables(text)
    return ROLE.sub(lambda m: _role(m.group(1), m.group(2), obj, loader), text)


def _lookup(path: str, loader: griffe.GriffeLoader) -> griffe.Object | griffe.Alias | None:
    try:
        return loader.modules_collection.get_member(path)
    except (KeyError, ValueError, AttributeError, griffe.AliasResolutionError):
        return None


def _role(kind: str, target: str, obj: griffe.Object, loader: griffe.GriffeLoader) -> str:
    target = target.strip()
    if kind == "math":
        return f"`{target}`"
    short = target.startswith("~")
    name = target.lstrip("~").removesuffix("()")
    shown = name.rsplit(".", 1)[-1] if short else name.lstrip(".")
    if kind in ("func", "meth"):
        shown += "()"
    found = _resolve(name, obj, loader)
    code = f"<code>{html.escape(shown)}</code>"
    if found is None:
        return code
    ids = [found.path]
    if found.is_alias:
        try:
            ids.insert(0, found.final_target.path)
        except griffe.AliasResolutionError:
            pass
    slug = f' slug="{html.escape(ids[1])}"' if len(ids) > 1 else ""
    return f'<autoref identifier="{html.escape(ids[0])}"{slug} optional>{code}</autoref>'


def _resolve(name: str, obj: griffe.Object, loader: griffe.GriffeLoader):
    module = obj.module.path if not obj.is_module else obj.path
    scopes = []
    cur: griffe.Object | None = obj
    while cur is not None:
        if cur.is_class or cur.is_module:
            scopes.append(cur.path)
        cur = cur.parent  # type: ignore[assignment]
    if name.startswith("."):
        candidates = [f"{module}{name}", f"{module.rsplit('.', 1)[0]}{name}"]
    else:
        candidates = [name] if "." in name else []
        candidates += [f"{s}.{name}" for s in scopes] + [f"safefilter.{name}"]
    for path in candidates:
        found = _lookup(path, loader)
        if found is not None:
            return found
    return None


def _math_blocks(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)\.\. math::\s*$", lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        i += 1
        body: list[str] = []
        while i < len(lines) and (not lines[i].strip() or lines[i].startswith(indent + " ")):
            body.append(lines[i])
            i += 1
        while body and not body[-1].strip():
            body.pop()
        while body and not body[0].strip():
            body.pop(0)
        width = min((len(b) - len(b.lstrip()) for b in body if b.strip()), default=0)
        out += [f"{indent}```text", *[indent + b[width:] for b in body], f"{indent}```", ""]
    return "\n".join(out)


def _tables(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = BORDER.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        border = lines[i]
        spans = [(s.start(), s.end()) for s in re.finditer(r"=+", border)]
        j = i + 1
        rows: list[list[str]] = []
        borders = 1
        while j < len(lines) and borders < 3:
            if BORDER.match(lines[j]):
                borders += 1
            elif lines[j].strip():
                rows.append(_cells(lines[j], spans))
            j += 1
        if borders < 3 or not rows:  # not a complete simple table: leave it alone
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        header, body = rows[0], rows[1:]
        out.append(indent + "| " + " | ".join(header) + " |")
        out.append(indent + "|" + "---|" * len(header))
        out += [indent + "| " + " | ".join(r) + " |" for r in body]
        i = j
    return "\n".join(out)


CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")


def escape_pipes(cell: str) -> str:
    """``|`` escaped outside code spans: inside one, Python-Markdown's tables do not split on
    it, and an escape would show as a backslash."""
    out, pos = [], 0
    for m in CODE_SPAN.finditer(cell):
        out += [cell[pos : m.start()].replace("|", "\\|"), m.group(0)]
        pos = m.end()
    return "".join([*out, cell[pos:].replace("|", "\\|")])


def _cells(line: str, spans: list[tuple[int, int]]) -> list[str]:
    cells = []
    for k, (start, _end) in enumerate(spans):
        stop = spans[k + 1][0] if k + 1 < len(spans) else len(line)
        cells.append(escape_pipes(line[start:stop].strip()))
    return cells
