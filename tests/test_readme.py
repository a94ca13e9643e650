"""The README's library example runs and says what it claims."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_library_example(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # our own docs, not user input
    out = capsys.readouterr().out.split()
    assert out[0] == "completed"
    assert out[2:] == ["True", "True"]
    # the runtime example continues the first one
    exec(compile(blocks[1], "README.md", "exec"), namespace)
    out = capsys.readouterr().out.split()
    solves = int(out[0])
    etc = namespace["etc"]
    assert solves == etc.solves and 1 < solves < 5000  # events, not every step
    assert min(b - a for a, b in zip(etc.event_times, etc.event_times[1:])) >= etc.miet_bound
    assert namespace["disk"](namespace["x"]) >= 0  # still outside the obstacle


def test_readme_verdict_example(capsys):
    text = README.read_text()
    section = text[text.index("## What a verdict means") :]
    block = re.findall(r"```python\n(.*?)```", section, re.S)[0]
    exec(compile(block, "README.md", "exec"), {})  # our own docs, not user input
    printed = capsys.readouterr().out.strip()
    assert printed == "False -0.01 1.9 0.2"
    assert "prints `False -0.01 1.9 0.2`" in section
