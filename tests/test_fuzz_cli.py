"""Fuzz families of hostile input for the CLI, the report builder and the run folder (issue 10).

Each family generates probes from a seeded ``random.Random`` (the seed and the probe
index are in every failure message, so a failure replays exactly), runs them through
``safefilter.cli.main`` in this process, and asserts for each:

* the exit status is one of the documented ones (0 done, 1 failed cases, 2 bad input;
  130 is only for Ctrl-C and never expected here);
* at most one ``error:`` line on stderr, and no ``Traceback`` anywhere;
* no exception escapes ``main`` and no probe runs longer than its time limit (a hang
  is an error: the probe is stopped by a timer and reported);
* no file appears outside the probe's own working directory (``output:`` may not
  escape it, also through a symbolic link);
* after a successful run, every record of ``results.json`` points at its own
  trajectory (same ``run_id``, as many event times as solves, distinct files).

The default sizes keep the whole module near one minute on one core. The nightly
size (about ten times as many probes) runs with ``pytest -m fuzz``; the factor can
be raised further with ``SAFEFILTER_FUZZ_SCALE=N``.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import random
import signal
import string
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from safefilter import cli

ROOT = Path(__file__).resolve().parents[1]
PAPER_TEXT = (ROOT / "configs" / "paper_counterexample.yaml").read_text()
PAPER = yaml.safe_load(PAPER_TEXT)
SCALE = int(os.environ.get("SAFEFILTER_FUZZ_SCALE", "10"))
#: Seconds a single probe may take before it counts as a hang.
PROBE_LIMIT = 30.0


class ProbeHang(BaseException):
    """Raised by the timer inside a probe that runs too long (not caught by the CLI)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "setitimer"
    ):
        yield
        return

    def fire(signum, frame):
        raise ProbeHang(f"probe still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def snapshot(root: Path) -> set[str]:
    return {
        os.path.relpath(os.path.join(d, f), root)
        for d, dirs, files in os.walk(root, followlinks=False)
        for f in files + [x for x in dirs if os.path.islink(os.path.join(d, x))]
    }


def call(argv: list[str], cwd: Path, limit: float = PROBE_LIMIT) -> tuple[int, str, str]:
    """``main(argv)`` in ``cwd`` with stdout/stderr captured and a time limit."""
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    os.chdir(cwd)
    try:
        with (
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
            time_limit(limit),
            _warnings_to(err),
        ):
            rc = cli.main(argv)
    finally:
        os.chdir(here)
    return rc, out.getvalue(), err.getvalue()


@contextlib.contextmanager
def _warnings_to(stream: io.StringIO):
    import warnings

    saved = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        stream.write(warnings.formatwarning(message, category, filename, lineno, line))

    warnings.showwarning = show
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            yield
    finally:
        warnings.showwarning = saved


def check_outcome(tag: str, rc: int, out: str, err: str, allowed=(0, 1, 2)) -> list[str]:
    problems = []
    if rc not in allowed:
        problems.append(f"{tag}: exit status {rc}")
    if err.count("error:") > 1:
        problems.append(f"{tag}: {err.count('error:')} error lines: {err[:300]!r}")
    if "Traceback" in out + err:
        problems.append(f"{tag}: traceback: {(out + err)[:400]!r}")
    if rc == 2 and not err.strip().splitlines()[-1:][0].startswith("error:"):
        problems.append(f"{tag}: exit 2 without an error line: {err[:300]!r}")
    return problems


def consistent(out_dir: Path) -> list[str]:
    """Results and trajectories of a run folder agree."""
    path = out_dir / "results.json"
    if not path.is_file():
        return []
    data = json.loads(path.read_text())
    files = [r.get("trajectory") for r in data.get("runs", [])]
    problems = []
    if len({f.casefold() for f in files if f}) != len([f for f in files if f]):
        problems.append(f"{out_dir}: two runs share a trajectory file: {files}")
    for r in data.get("runs", []):
        with np.load(out_dir / r["trajectory"], allow_pickle=False) as npz:
            if str(npz["run_id"]) != r["run_id"]:
                problems.append(f"{out_dir}: {r['label']}: trajectory of another run")
            if npz["event_times"].size != r["solves"]:
                problems.append(f"{out_dir}: {r['label']}: solves differ from the trajectory")
    return problems


# ----------------------------------------------------------------------------- generators
def hostile_scalar(rng: random.Random) -> str:
    """A YAML scalar (as text) chosen to trip the loader, the models or the numerics."""
    choices: list[Callable[[], str]] = [
        lambda: f"{rng.randint(1900, 2100)}-{rng.randint(0, 99):02d}-{rng.randint(0, 99):02d}",
        lambda: f"2001-01-01 {rng.randint(0, 99)}:{rng.randint(0, 99)}:00",
        lambda: f"!!timestamp {rng.choice(['xyz', '2001-99-99', '1-1-1', ''])}",
        lambda: f"!!int {rng.choice(['abc', '0x', '1.5', '--1', '0b2', ''])}",
        lambda: f"!!bool {rng.choice(['maybe', '2', 'nope', ''])}",
        lambda: f"!!float {rng.choice(['abc', '1,5', 'e'])}",
        lambda: f"!!null {rng.choice(['x', '0'])}",
        lambda: "!!binary " + rng.choice(["'@@@'", "'AAAA'", "'='"]),
        lambda: rng.choice(["", "-"]) + "9" * rng.choice([20, 4300, 4301, 5001, 20000]),
        lambda: "0x" + "f" * rng.choice([10, 5000]),
        lambda: rng.choice([".nan", ".inf", "-.inf", "1e309", "-1e309", "1e-320", "0", "-0.0"]),
        lambda: rng.choice(["1e3", "1E-5", "'1e3'", "'6.769'", "\"3\"", "1_000", "0o17"]),
        lambda: rng.choice(["yes", "no", "on", "off", "~", "null", "[]", "{}", "[1, 2]"]),
        lambda: repr("".join(rng.choice(string.printable[:94]) for _ in range(rng.randint(0, 30)))),
        lambda: f"{rng.uniform(-1e3, 1e3)!r}",
        lambda: f"{rng.choice(['', '-'])}{rng.randint(1, 9)}.5e{rng.randint(-330, 330)}",
        lambda: rng.choice(["!!python/object/apply:os.system ['echo hi']", "!!set {a, b}",
                            "!!omap [a: 1]", "!!pairs [a: 1]", "!custom 1", "&a 1", "*nope"]),
    ]  # fmt: skip
    return rng.choice(choices)()


#: Lines of the paper file whose value a probe replaces (``key: value`` at some indent).
SCALAR_KEYS = [
    "t_final",
    "max_events",
    "sigma",
    "b",
    "gain",
    "d",
    "F",
    "period",
    "x0",
    "name",
    "output",
    "label",
    "h",
    "type",
]


def scalar_probe(rng: random.Random) -> str:
    """The paper file with the value of one key (one occurrence) replaced."""
    lines = PAPER_TEXT.replace("\ncompare:", "\n_compare:").splitlines()
    lines = [ln for ln in lines if not ln.startswith("_compare") and not ln.startswith("    ")]
    lines = [ln for ln in lines if not ln.lstrip().startswith(("guaranteed", "tuned", "periodic:"))]
    key = rng.choice(SCALAR_KEYS)
    value = hostile_scalar(rng)
    hits = [i for i, ln in enumerate(lines) if ln.strip().startswith(f"{key}:")]
    if hits:
        i = rng.choice(hits)
        indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
        lines[i] = f"{indent}{key}: {value}"
    else:  # flow-style keys (inside triggers): replace the value inside the braces
        text = "\n".join(lines)
        marker = f"{key}: "
        j = text.find(marker)
        if j >= 0:
            end = min(x for x in (text.find(",", j), text.find("}", j)) if x >= 0)
            text = text[: j + len(marker)] + value + text[end:]
        return text + "\n"
    return "\n".join(lines) + "\n"


def numeric_probe(rng: random.Random) -> dict[str, Any]:
    """A valid file with one numerically hostile simulation or system setting."""
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data.pop("output")
    data["simulation"]["t_final"] = rng.choice([0.2, 0.5, 1e3, 1e6])
    kind = rng.choice(["max_step", "stiff", "tol", "max_steps", "sweep", "period", "events"])
    sim = data["simulation"]
    if kind == "max_step":
        sim["max_step"] = rng.choice([1e-300, 1e-30, 1e-12, 1e-9, 1e-6, 0.0, -1.0, 1e-3])
    elif kind == "stiff":
        rate = rng.choice(["1e9", "1e12", "1e7", "3e8", "1e15"])
        data["system"]["f"] = [f"-{rate}*x1", "-x1"]
    elif kind == "tol":
        sim[rng.choice(["rtol", "atol"])] = rng.choice([float("nan"), 0.0, 1e-300, 1.0, -1e-3])
    elif kind == "max_steps":
        sim["max_steps"] = rng.choice([0, 1, 99, 10**12, 2**63])
        sim["max_step"] = rng.choice([1e-6, 1e-3])
    elif kind == "sweep":
        n = rng.randint(2, 30)
        keys = ["triggers.naive.sigma", "triggers.superset.sigma", "triggers.superset.b",
                "issf.F", "issf.iota.gain", "simulation.t_final"]  # fmt: skip
        data["sweep"] = {
            "values": {k: [0.1 + 0.01 * i for i in range(n)] for k in rng.sample(keys, 6)}
        }
    elif kind == "period":
        data["triggers"][2] = {
            "label": "p",
            "type": "periodic",
            "period": 10 ** rng.uniform(-9, -5),
        }
        sim["t_final"] = 0.2
    else:
        sim["max_events"] = rng.choice([0, -1, 10**9, 2**40])
    return data


def label_probe(rng: random.Random) -> dict[str, Any]:
    """A short run whose labels collide once made file names."""
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data.pop("output")
    data["simulation"]["t_final"] = 0.2
    base = rng.choice(["a b", "run", "x.y", "P q", "t(1)"])
    variants = {base, base.replace(" ", "_"), base.upper(), base.replace(".", " "), base + " "}
    labels = rng.sample(sorted(variants), k=min(len(variants), rng.randint(2, 3)))
    data["triggers"] = [
        {"label": lab, "type": "periodic", "period": 0.02 * (i + 1)} for i, lab in enumerate(labels)
    ]
    return data


def damage(rng: random.Random, run_dir: Path) -> str:
    """Damage a finished run folder in one random way; return what was done."""
    trajs = sorted((run_dir / "trajectories").glob("*.npz"))
    results = run_dir / "results.json"
    kind = rng.choice(["truncate", "empty", "junk", "npy", "swap", "json-type", "json-cut"])
    if kind in ("truncate", "empty", "junk", "npy", "swap") and trajs:
        p = rng.choice(trajs)
        raw = p.read_bytes()
        if kind == "truncate":
            p.write_bytes(raw[: rng.randint(0, len(raw) - 1)])
        elif kind == "empty":
            p.write_bytes(b"")
        elif kind == "junk":
            p.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randint(1, 2000))))
        elif kind == "npy":
            buf = io.BytesIO()
            np.save(buf, np.arange(rng.randint(0, 10)))
            p.write_bytes(buf.getvalue())
        else:
            other = rng.choice(trajs)
            other_raw = other.read_bytes()
            p.write_bytes(other_raw)
        return f"{kind} {p.name}"
    data = json.loads(results.read_text())
    if kind == "json-cut":
        text = results.read_text()
        results.write_text(text[: rng.randint(0, len(text))])
        return kind
    junk = rng.choice([-1, 0, 3.5, "x", None, True, [], {}, [1, "a"], {"a": [1]}])
    paths: list[list[Any]] = [[k] for k in data]
    for i, r in enumerate(data.get("runs", [])):
        paths += [["runs", i, k] for k in r]
    for k in data.get("scenario", {}):
        paths.append(["scenario", k])
    path = rng.choice(paths)
    cur = data
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = junk
    results.write_text(json.dumps(data))
    return f"{'.'.join(map(str, path))} = {junk!r}"


# ----------------------------------------------------------------------------- families
def run_family(
    name: str, n: int, probe: Callable[[random.Random, int, Path], list[str]], tmp_path: Path
) -> None:
    problems: list[str] = []
    for i in range(n):
        rng = random.Random(f"{name}-{i}")
        work = tmp_path / f"{name}-{i}"
        (work / "cwd").mkdir(parents=True)
        top = set(os.listdir(tmp_path))
        before = snapshot(work)
        try:
            problems += [f"[{name} #{i}] {p}" for p in probe(rng, i, work / "cwd")]
        except ProbeHang as exc:
            problems.append(f"[{name} #{i}] hang: {exc}")
        new = {p for p in snapshot(work) - before if not p.startswith("cwd")}
        new |= set(os.listdir(tmp_path)) - top
        outside = work / "outside"
        if outside.is_dir():
            new |= {f"outside/{p}" for p in os.listdir(outside)}
        if new:
            problems.append(f"[{name} #{i}] files outside the working directory: {sorted(new)}")
    assert not problems, "\n".join(problems[:20])


def yaml_probe(rng: random.Random, i: int, cwd: Path) -> list[str]:
    text = scalar_probe(rng)
    cfg = cwd / "exp.yaml"
    cfg.write_text(text)
    rc, out, err = call(["validate", str(cfg)], cwd)
    problems = check_outcome("validate", rc, out, err, allowed=(0, 2))
    if problems:
        problems.append(f"file:\n{text}")
    return problems


def numeric_validate_probe(rng: random.Random, i: int, cwd: Path) -> list[str]:
    data = numeric_probe(rng)
    cfg = cwd / "exp.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    rc, out, err = call(["validate", str(cfg)], cwd, limit=40)
    return check_outcome(f"validate {data['simulation']}", rc, out, err, allowed=(0, 2))


def run_probe(rng: random.Random, i: int, cwd: Path) -> list[str]:
    data = label_probe(rng) if rng.random() < 0.7 else numeric_probe(rng)
    if "sweep" in data or data["simulation"].get("t_final", 0) > 1:
        data["simulation"]["t_final"] = 0.2
        data.pop("sweep", None)
    data["output"] = rng.choice(["runs/a", "out", "deep/er/run"])
    cfg = cwd / "exp.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    argv = ["run", str(cfg), "-q", "--no-report"]
    rc, out, err = call(argv, cwd)
    problems = check_outcome("run", rc, out, err)
    if rc == 0:
        problems += consistent(cwd / data["output"])
        rc, out, err = call(argv, cwd)  # the rerun resumes and stays consistent
        problems += check_outcome("rerun", rc, out, err)
        problems += consistent(cwd / data["output"])
    return problems


def path_probe(rng: random.Random, i: int, cwd: Path) -> list[str]:
    outside = cwd.parent / "outside"
    outside.mkdir(exist_ok=True)
    (cwd / "esc").symlink_to(outside, target_is_directory=True)
    (cwd / "inner").mkdir()
    (cwd / "in").symlink_to(cwd / "inner", target_is_directory=True)
    output = rng.choice(
        ["esc/run1", "esc", "in/../esc/x", "./esc/a/b", "in/x/../../esc/y", "a/../esc/z",
         "in/run", "../x", "/tmp/x", "~/x"]
    )  # fmt: skip
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data["output"] = output
    data["simulation"]["t_final"] = 0.1
    cfg = cwd / "exp.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    rc, out, err = call(["run", str(cfg), "-q", "--no-report"], cwd)
    problems = check_outcome(f"run output={output}", rc, out, err)
    if any(outside.iterdir()):
        problems.append(f"output={output}: wrote {sorted(os.listdir(outside))} outside")
    return problems


def report_probe_factory(base: Path) -> Callable[[random.Random, int, Path], list[str]]:
    import shutil

    def probe(rng: random.Random, i: int, cwd: Path) -> list[str]:
        run_dir = cwd / "run"
        shutil.copytree(base, run_dir)
        what = damage(rng, run_dir)
        rc, out, err = call(["report", str(run_dir)], cwd)
        return check_outcome(f"report after {what}", rc, out, err, allowed=(0, 2))

    return probe


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = copy.deepcopy(PAPER)
    data.pop("output")
    data["simulation"]["t_final"] = 0.2
    data["compare"] = {"periodic": {"guaranteed": True}}
    cwd = tmp_path_factory.mktemp("base")
    cfg = cwd / "exp.yaml"
    cfg.write_text(yaml.safe_dump(data))
    rc, out, err = call(["run", str(cfg), "--out", str(cwd / "run"), "-q", "--no-report"], cwd)
    assert rc == 0, err
    return cwd / "run"


# sizes: (default, nightly)
SIZES = {"yaml": 2000, "numeric": 500, "run": 60, "path": 60, "report": 20}


@pytest.mark.parametrize("family", list(SIZES))
def test_fuzz_family(family: str, tmp_path: Path, finished_run: Path) -> None:
    probes = {
        "yaml": yaml_probe,
        "numeric": numeric_validate_probe,
        "run": run_probe,
        "path": path_probe,
        "report": report_probe_factory(finished_run),
    }
    run_family(family, SIZES[family], probes[family], tmp_path)


@pytest.mark.fuzz
@pytest.mark.parametrize("family", list(SIZES))
def test_fuzz_family_nightly(family: str, tmp_path: Path, finished_run: Path) -> None:
    probes = {
        "yaml": yaml_probe,
        "numeric": numeric_validate_probe,
        "run": run_probe,
        "path": path_probe,
        "report": report_probe_factory(finished_run),
    }
    run_family(f"nightly-{family}", SIZES[family] * SCALE, probes[family], tmp_path)
