"""Hostile experiment files, end to end through the CLI (issue 6).

Every case runs ``python -m safefilter.cli validate|run FILE`` in a subprocess with a
timeout, in a scratch working directory, and checks: exit code 2, exactly one line
on stderr starting with ``error: ``, no traceback, and that nothing ran (the marker
file that the payload would create does not exist) and nothing was written outside
the run folder.

Output policy (``safefilter.experiment.config.check_output_path``): the file's
``output:`` must be a relative path that stays inside the working directory; an
absolute path, ``~`` or a ``..`` that climbs out is refused. ``--out`` on the command
line is the user's own choice and is not restricted.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from safefilter.cli import main

TIMEOUT = 60

SYSTEM = """\
system:
  type: expression
  states: [x1, x2]
  inputs: [u]
  f: {f}
  g: {g}
barrier:
  h: {h}
controller:
  nominal: {nominal}
issf: {{alpha: {{type: linear, gain: 1}}, iota: {{type: linear, gain: 16}}, d: 0, F: 3.61}}
triggers:
  - {{label: {label}, type: superset, sigma: 0.5, b: 0.5}}
simulation: {{x0: [0.5, 0.0], t_final: 0.2}}
"""

GOOD = {
    "f": '["x2", "-x1"]',
    "g": '[["x1"], ["x2"]]',
    "h": '"1 - x1**2 - x2**2"',
    "nominal": '["(1 - x1**2 - x2**2)/2"]',
    "label": "superset",
}


def experiment(marker: Path, **parts: str) -> str:
    """The paper's system with some parts replaced (``{marker}`` is substituted)."""
    fields = {k: v.replace("{marker}", str(marker)) for k, v in {**GOOD, **parts}.items()}
    return "name: hostile\n" + SYSTEM.format(**fields)


def cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """The CLI in a fresh interpreter, bounded by :data:`TIMEOUT` seconds."""
    return subprocess.run(
        [sys.executable, "-m", "safefilter.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )


def in_process(
    args: list[str], cwd: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> subprocess.CompletedProcess[str]:
    """``safefilter.cli.main`` in this process (fast), shaped like a subprocess result."""
    monkeypatch.chdir(cwd)
    capsys.readouterr()
    rc = main(args)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, out.out, out.err)


def check_refused(proc: subprocess.CompletedProcess[str], fragment: str = "") -> str:
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout
    assert fragment in lines[0], lines[0]
    return lines[0]


PAYLOAD = "__import__('os').system('touch {marker}')"

EXPRESSION_CASES = {
    "f-import": {"f": f'["{PAYLOAD}", "-x1"]'},
    "g-import": {"g": f'[["{PAYLOAD}"], ["x2"]]'},
    "h-import": {"h": f'"{PAYLOAD}"'},
    "nominal-import": {"nominal": f'["{PAYLOAD}"]'},
    "h-class-walk": {"h": '"().__class__.__bases__[0].__subclasses__()"'},
    "h-dunder": {"h": '"x1.__class__"'},
    "h-huge-power": {"h": '"9**9**9"'},
    "h-huge-power-paren": {"h": '"(9**9)**(9**9)"'},
    "h-lambda": {"h": "\"(lambda: __import__('os').system('touch {marker}'))()\""},
    "h-eval": {"h": "\"eval('1')\""},
    "h-exec": {"h": "\"exec('import os')\""},
    "h-open": {"h": "\"open('{marker}', 'w')\""},
    "h-comprehension": {"h": '"[x for x in (1,)]"'},
    "h-fstring": {"h": "\"f'{{1}}'\""},
    "h-subscript": {"h": '"x1[0]"'},
    "h-walrus": {"h": '"(y := 1)"'},
    "h-sympy-name": {"h": "\"Symbol('x')\""},
    "h-sympify": {"h": "\"sympify('x1')\""},
    "nominal-semicolon": {"nominal": "[\"x1; __import__('os').system('touch {marker}')\"]"},
    "h-very-long": {"h": '"' + "+".join(["x1"] * 3000) + '"'},
}


#: Cases run in a subprocess (the others in-process through ``main``, to keep the suite quick).
SUBPROCESS = {"f-import", "g-import", "h-import", "nominal-import", "h-class-walk", "h-huge-power"}


@pytest.mark.parametrize("case", sorted(EXPRESSION_CASES))
def test_expressions_run_no_code(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(experiment(marker, **EXPRESSION_CASES[case]))
    args = ["validate", str(cfg)]
    proc = (
        cli(args, tmp_path)
        if case in SUBPROCESS
        else in_process(args, tmp_path, monkeypatch, capsys)
    )
    check_refused(proc)
    assert not marker.exists()


@pytest.mark.parametrize("case", ["f-import", "h-import", "nominal-import"])
def test_run_refuses_before_running(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(experiment(marker, **EXPRESSION_CASES[case]))
    args = ["run", str(cfg), "--out", "out", "--no-report"]
    proc = (
        cli(args, tmp_path)
        if case == "f-import"
        else in_process(args, tmp_path, monkeypatch, capsys)
    )
    check_refused(proc)
    assert not marker.exists()
    assert not (tmp_path / "out").exists()


YAML_CASES = {
    "python-object-apply": "name: !!python/object/apply:os.system ['touch {marker}']\n",
    "python-name": "name: !!python/name:os.system\n",
    "python-module": "name: !!python/module:os\n",
    "python-object-new": "name: !!python/object/new:os.system ['touch {marker}']\n",
    "local-tag": "name: !shell 'touch {marker}'\n",
    "nested-tag": "name: x\nsystem: {type: !!python/object/apply:os.system ['touch {marker}']}\n",
    "billion-laughs": (
        'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
        "b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
        "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
        "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\n"
        "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n"
        "f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n"
        "g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\n"
        "h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\n"
        "i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]\n"
    ),
    "recursive-alias": "a: &a [*a]\n",
    "deep-lists": "name: " + "[" * 20000 + "]" * 20000 + "\n",
    "deep-maps": "name: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n",
    "deep-block-maps": "".join("  " * i + "a:\n" for i in range(3000)) + "  " * 3000 + "1\n",
    "many-keys": "".join(f"k{i}: {i}\n" for i in range(50000)),
    "nul-bytes": "name: \x00\x01\x02",
}


YAML_SUBPROCESS = {"python-object-apply", "billion-laughs", "deep-lists", "deep-block-maps"}


@pytest.mark.parametrize("case", sorted(YAML_CASES))
def test_hostile_yaml(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(YAML_CASES[case].replace("{marker}", str(marker)))
    args = ["validate", str(cfg)]
    proc = (
        cli(args, tmp_path)
        if case in YAML_SUBPROCESS
        else in_process(args, tmp_path, monkeypatch, capsys)
    )
    check_refused(proc)
    assert not marker.exists()


def test_ten_megabyte_file(tmp_path: Path) -> None:
    cfg = tmp_path / "big.yaml"
    with cfg.open("w") as fh:
        fh.write("name: big\ndescription: '")
        fh.write("x" * (10 * 1024 * 1024))
        fh.write("'\n")
    check_refused(cli(["validate", str(cfg)], tmp_path), "too large")


@pytest.mark.parametrize(
    "label",
    ["<script>alert(1)</script>", "a; rm -rf /", "$(touch {marker})", "`id`", "a&b|c>d", "../../x"],
)
def test_labels_with_metacharacters_are_refused(
    label: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    cfg = tmp_path / "exp.yaml"
    text = experiment(marker, label=yaml.safe_dump(label.replace("{marker}", str(marker))).strip())
    text = text.replace("...\n", "")
    cfg.write_text(text)
    check_refused(
        in_process(["validate", str(cfg)], tmp_path, monkeypatch, capsys), "triggers[0].label"
    )
    assert not marker.exists()


@pytest.mark.parametrize(
    "output",
    ["../escaped-safefilter-test", "../../etc", "/tmp/escaped-safefilter-test", "~/escaped"],
)
def test_output_may_not_escape_the_working_directory(
    output: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    cfg = work / "exp.yaml"
    cfg.write_text(experiment(tmp_path / "pwned") + f"output: {output}\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    args = ["run", str(cfg), "--no-report"]
    if output.startswith("../.."):
        proc = cli(args, work)
    else:
        proc = in_process(args, work, monkeypatch, capsys)
    check_refused(proc, "output: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert sorted(p.name for p in work.iterdir()) == ["exp.yaml"]


def test_output_inside_the_working_directory_is_used(tmp_path: Path) -> None:
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(experiment(tmp_path / "pwned") + "output: runs/here\n")
    proc = cli(["run", str(cfg), "--no-report", "--quiet"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "runs" / "here" / "results.json").is_file()


@pytest.mark.parametrize(
    "solver",
    ["qpsolvers:__import__", "qpsolvers:os.system", "__import__('os')", "../../daqp", "qpsolvers:"],
)
def test_solver_names_are_names(
    solver: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    cfg = tmp_path / "exp.yaml"
    text = experiment(marker).replace(
        "controller:\n",
        f"controller:\n  filter: {{solver: {yaml.safe_dump(solver).splitlines()[0]}}}\n",
    )
    cfg.write_text(text)
    args = ["validate", str(cfg)]
    if solver == "qpsolvers:__import__":
        proc = cli(args, tmp_path)
    else:
        proc = in_process(args, tmp_path, monkeypatch, capsys)
    check_refused(proc, "controller.filter.solver: ")
    assert not marker.exists()


def test_solver_options_cannot_name_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "exp.yaml"
    text = experiment(tmp_path / "pwned").replace(
        "controller:\n",
        "controller:\n  filter: {solver: fallback, solver_options: {chain: os.system}}\n",
    )
    cfg.write_text(text)
    check_refused(
        in_process(["validate", str(cfg)], tmp_path, monkeypatch, capsys), "controller.filter"
    )


def test_system_type_is_not_imported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "exp.yaml"
    text = experiment(tmp_path / "pwned").replace("type: expression", "type: os.path")
    cfg.write_text(text)
    check_refused(in_process(["validate", str(cfg)], tmp_path, monkeypatch, capsys), "system.type")
