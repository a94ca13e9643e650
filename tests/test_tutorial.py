"""The tutorial's code runs: every ```python block of every page, in order, as a reader would.

Each page runs in a fresh folder holding a copy of ``configs/`` (the pages refer to the
shipped files by relative path), its blocks sharing one namespace. A ```python block
followed directly by a ```text block shows its output: what the block prints must be that
text (up to spacing at line ends). ``assert`` lines in a block are part of what the page
claims.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs" / "tutorial").glob("*.md"))
FENCE = re.compile(r"^```(\w*)\n(.*?)^```[ \t]*\n", re.S | re.M)


def blocks(page: Path) -> list[tuple[str, str | None]]:
    """``(code, shown output or None)`` of every ```python block of a page, in order.

    ```bash, ```yaml and ```text blocks are not run; a ```text block right after a
    ```python one (nothing but blank lines between) is that block's output.
    """
    text = page.read_text(encoding="utf-8")
    fences = list(FENCE.finditer(text))
    out: list[tuple[str, str | None]] = []
    for k, m in enumerate(fences):
        if m.group(1) != "python":
            continue
        shown = None
        if k + 1 < len(fences):
            nxt = fences[k + 1]
            if nxt.group(1) == "text" and not text[m.end() : nxt.start()].strip():
                shown = nxt.group(2)
        out.append((m.group(2), shown))
    return out


def python_blocks(page: Path) -> list[str]:
    return [code for code, _ in blocks(page)]


def _lines(text: str) -> list[str]:
    return [line.rstrip() for line in text.strip("\n").splitlines()]


def test_every_page_has_code():
    assert PAGES, "no tutorial pages found"
    for page in PAGES:
        assert python_blocks(page), f"{page.name} has no python block"


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_tutorial_page_runs(
    page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
):
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"tutorial_{page.stem.replace('-', '_')}"}
    for i, (block, shown) in enumerate(blocks(page)):
        where = f"{page.name} [python block {i + 1}]"
        capsys.readouterr()
        exec(compile(block, where, "exec"), namespace)  # our own documentation, not user input
        printed = capsys.readouterr().out
        if shown is not None:
            assert _lines(printed) == _lines(shown), f"{where} prints something else"
