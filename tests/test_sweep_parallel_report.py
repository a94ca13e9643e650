"""The parallel sweep's start-up work (issue 12, item 3): what it changes, what it must not.

- the process executor runs one call per case and trigger (:func:`run_case_part`), the
  longest estimated first, and joins the rows back into cases: the rows, case files,
  runs.csv and results.json are those of the serial run, float for float;
- the report of a process sweep is written by a helper forked at the start of the
  command (:class:`~safefilter.experiment.reporter.ReportHelper`): the report and its
  figures are byte for byte those written in-process, its warnings reach the command,
  and when the helper fails the command writes the report itself.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import textwrap
import threading
import warnings  # noqa: F401 - used by the scripts run in a fresh process
from pathlib import Path

import pytest

from safefilter.errors import SafeFilterWarning  # noqa: F401 - idem
from safefilter.experiment import sweep as sweep_mod
from safefilter.experiment.config import parse_config
from safefilter.experiment.reporter import ReportHelper
from safefilter.experiment.sweep import TIMING_COLUMNS, run_sweep, sweep_cases

TIMING = set(TIMING_COLUMNS)
ROOT = Path(__file__).resolve().parents[1]


def b_sweep(t_final: float = 0.6, values=(0.05, 0.3, 1.0), triggers=None) -> dict:
    cfg = {
        "name": "split-sweep",
        "system": {
            "type": "expression",
            "states": ["x1", "x2"],
            "inputs": ["u"],
            "f": ["x2", "-x1"],
            "g": [["x1"], ["x2"]],
        },
        "barrier": {"h": "1 - x1**2 - x2**2"},
        "controller": {"nominal": ["(1 - x1**2 - x2**2)/2"]},
        "issf": {
            "alpha": {"type": "linear", "gain": 1.0},
            "iota": {"type": "linear", "gain": 16.0},
            "d": 0.0,
            "F": 3.61,
        },
        "triggers": triggers
        or [
            {
                "label": "superset",
                "type": "superset",
                "sigma": 0.5,
                "b": 0.5,
                "beta": {"type": "linear", "gain": 1.0},
            },
            {"label": "periodic-miet", "type": "periodic", "period": "miet"},
        ],
        "simulation": {"x0": [0.5, 0.0], "t_final": t_final, "max_events": 20000},
        "sweep": {"values": {"triggers.superset.b": list(values)}},
    }
    return cfg


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING and k != "execution"}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def assert_same_folders(a: Path, b: Path, report: bool = False) -> None:
    assert _csv(a / "runs.csv") == _csv(b / "runs.csv")
    ja, jb = (json.loads((d / "results.json").read_text()) for d in (a, b))
    assert _strip(ja) == _strip(jb)
    names = sorted(p.name for p in (a / "cases").iterdir())
    assert names == sorted(p.name for p in (b / "cases").iterdir())
    for name in names:
        ca, cb = (json.loads((d / "cases" / name).read_text()) for d in (a, b))
        assert _strip(ca) == _strip(cb), name
    if report:
        for name in ("report.md", "report.html"):
            ta = (a / name).read_text().replace(str(a), "DIR")
            tb = (b / name).read_text().replace(str(b), "DIR")
            assert ta == tb, name
        figs = sorted(p.name for p in (a / "figures").iterdir())
        assert figs and figs == sorted(p.name for p in (b / "figures").iterdir())
        for name in figs:
            assert (a / "figures" / name).read_bytes() == (b / "figures" / name).read_bytes()


# ------------------------------------------------------------------ one call per trigger


def test_a_trigger_run_alone_gives_the_row_of_the_whole_case():
    combos, cases, _ = sweep_cases(parse_config(b_sweep()))
    for case in cases:
        config = sweep_mod._case_config(combos, case)
        whole = sweep_mod.run_case(config, dict(case))["rows"]
        parts = [
            sweep_mod.run_case_part(config, dict(case), j)["rows"][0] for j in range(len(whole))
        ]
        strip = [{k: v for k, v in r.items() if k not in TIMING} for r in whole]
        assert strip == [{k: v for k, v in r.items() if k not in TIMING} for r in parts]
    with pytest.raises(IndexError):
        sweep_mod.run_case_part(config, dict(case), 2)


def test_cost_estimates_put_the_longest_runs_first():
    trig = [
        {"label": "naive", "type": "naive", "sigma": 0.5},
        {"label": "periodic", "type": "periodic", "period": 0.01},
        {
            "label": "superset",
            "type": "superset",
            "sigma": 0.5,
            "b": 0.5,
            "beta": {"type": "linear", "gain": 1.0},
        },
    ]
    _, _, info = sweep_cases(parse_config(b_sweep(t_final=1.0, triggers=trig, values=[0.1, 1.0])))
    costs = info["part_costs"]
    assert len(costs) == 2 and all(len(c) == 3 for c in costs)
    for c in costs:
        assert c[0] == (math.inf, False)  # no MIET: unknown, so first
        assert c[1][0] == pytest.approx(1.0 / 0.01) and c[1][1]  # a periodic count is exact
        assert not c[2][1]  # a MIET bound gives an upper bound
    # the superset's bound grows with b: fewer events expected
    assert costs[0][2][0] > costs[1][2][0] > 0


def test_periodic_at_the_bound_runs_before_the_trigger_of_the_same_estimate(monkeypatch):
    order = []
    real = sweep_mod.run_tasks

    def spy(fn, tasks, **kw):
        tasks = list(tasks)
        order.extend(key for key, _ in tasks)
        return real(fn, iter(tasks), **kw)

    monkeypatch.setattr(sweep_mod, "run_tasks", spy)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        run_sweep(parse_config(b_sweep()), tmp, executor="process", workers=2)
    # b = 0.05, 0.3, 1.0: the longest case first, its periodic run (exact count) first
    assert order == [(0, 1), (0, 0), (1, 1), (1, 0), (2, 1), (2, 0)]


def test_joined_outcomes_are_whole_cases_in_trigger_order():
    outcomes = [
        ((1, 1), {"rows": [{"t": "1b"}]}, None),
        ((0, 0), {"rows": [{"t": "0a"}]}, None),
        ((1, 0), {"rows": [{"t": "1a"}]}, None),
        ((2, 1), None, "ValueError: second"),
        ((0, 1), {"rows": [{"t": "0b"}]}, None),
        ((2, 0), None, "ValueError: first"),
        ((3, 1), None, "ValueError: only the second"),
        ((3, 0), {"rows": [{"t": "3a"}]}, None),
    ]
    got = list(sweep_mod._joined(iter(outcomes), {0: 2, 1: 2, 2: 2, 3: 2}))
    assert got == [
        (1, {"case": 1, "rows": [{"t": "1a"}, {"t": "1b"}]}, None),
        (0, {"case": 0, "rows": [{"t": "0a"}, {"t": "0b"}]}, None),
        (2, None, "ValueError: first"),  # what run_case raises: the first failing trigger
        (3, None, "ValueError: only the second"),
    ]


def test_process_sweep_split_by_trigger_matches_serial(tmp_path: Path):
    cfg = parse_config(b_sweep())
    a = run_sweep(cfg, tmp_path / "serial", executor="serial")
    b = run_sweep(cfg, tmp_path / "process", executor="process", workers=2)
    assert b["execution"]["calls"] == "one call per case and trigger"
    assert "calls" not in a["execution"]
    assert_same_folders(tmp_path / "serial", tmp_path / "process")
    # chunks of several cases per call keep whole cases
    c = run_sweep(cfg, tmp_path / "chunks", executor="process", workers=2, chunk_size=2)
    assert "calls" not in c["execution"]
    assert_same_folders(tmp_path / "serial", tmp_path / "chunks")


def _in_fresh_process(body: str, tmp_path: Path) -> list[str]:
    """Run ``body`` in a new interpreter (no thread of other tests: workers and the report
    helper are forked there, and see its monkeypatches); its printed lines."""
    script = textwrap.dedent(
        f"""
        import sys, json, warnings, threading
        from pathlib import Path
        sys.path.insert(0, {str(ROOT)!r})
        sys.path.insert(0, {str(ROOT / "tests")!r})
        from test_sweep_parallel_report import *
        tmp = Path({str(tmp_path)!r})
        assert threading.active_count() == 1
        """
    ) + textwrap.dedent(body)
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout.splitlines()


def test_a_failing_trigger_fails_its_case_on_process_as_on_serial(tmp_path: Path):
    out = _in_fresh_process(
        """
        real = sweep_mod._row

        def flaky(built, trig, cols):
            if cols["triggers.superset.b"] == 0.3 and trig.label == "periodic-miet":
                raise RuntimeError("boom")
            return real(built, trig, cols)

        sweep_mod._row = flaky  # inherited by the forked workers
        cfg = parse_config(b_sweep())
        a = run_sweep(cfg, tmp / "serial", executor="serial")
        b = run_sweep(cfg, tmp / "process", executor="process", workers=2, start_method="fork")
        assert b["execution"]["calls"] == "one call per case and trigger"
        assert a["failed_cases"] == b["failed_cases"]
        assert [f["case"] for f in a["failed_cases"]] == [1]
        assert "RuntimeError: boom" in a["failed_cases"][0]["error"]
        assert_same_folders(tmp / "serial", tmp / "process")
        print("ok")
        """,
        tmp_path,
    )
    assert out[-1] == "ok"


# ------------------------------------------------------------------ the report helper


def test_cli_process_sweep_report_is_identical_to_serial(tmp_path: Path):
    out = _in_fresh_process(
        """
        import yaml
        from safefilter import cli
        path = tmp / "sweep.yaml"
        path.write_text(yaml.safe_dump(b_sweep()))
        used = []
        real = ReportHelper.write_report

        def spy(self, run_dir):
            used.append(str(run_dir))
            return real(self, run_dir)

        ReportHelper.write_report = spy
        for ex in ("serial", "process"):
            rc = cli.main(["run", str(path), "--executor", ex, "--out", str(tmp / ex), "-q"])
            assert rc == 0
        assert used == [str(tmp / "process")], used  # serial writes its report in-process
        assert_same_folders(tmp / "serial", tmp / "process", report=True)
        print("ok")
        """,
        tmp_path,
    )
    assert out[-1] == "ok"


def test_report_helper_falls_back_forwards_warnings_and_ends(tmp_path: Path):
    out = _in_fresh_process(
        """
        from safefilter.errors import ConfigError
        from safefilter.experiment import report as report_mod

        # a helper that died: the report is written in-process, the same files
        run_sweep(parse_config(b_sweep()), tmp / "ref", executor="serial")
        report_mod.write_report(tmp / "ref")
        run_sweep(parse_config(b_sweep()), tmp / "dead", executor="serial")
        helper = ReportHelper.start()
        assert helper is not None
        helper._proc.kill()
        helper._proc.join(5)
        paths = helper.write_report(tmp / "dead")
        assert [p.name for p in paths][-2:] == ["report.md", "report.html"]
        assert_same_folders(tmp / "ref", tmp / "dead", report=True)
        print("died: in-process")

        # the report's own error, from the in-process retry
        helper = ReportHelper.start()
        try:
            helper.write_report(tmp / "empty")
        except ConfigError:
            print("error: raised")
        assert not helper._proc.is_alive()

        # warnings of the helper's report are issued in the command
        real = report_mod.write_report

        def warns(run_dir):
            warnings.warn("figure x not drawn: test", SafeFilterWarning, stacklevel=1)
            return [Path(run_dir) / "report.md"]

        report_mod.write_report = warns  # before the fork: the helper's too
        helper = ReportHelper.start()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            paths = helper.write_report(tmp)
        assert paths == [tmp / "report.md"]
        assert [str(w.message) for w in caught] == ["figure x not drawn: test"]
        assert caught[0].category is SafeFilterWarning
        assert not helper._proc.is_alive()
        print("warnings: forwarded")
        report_mod.write_report = real

        # not needed: ended at once
        helper = ReportHelper.start()
        helper.close()
        assert not helper._proc.is_alive()
        helper.close()  # twice is fine
        print("unused: ended")
        """,
        tmp_path,
    )
    assert out == ["died: in-process", "error: raised", "warnings: forwarded", "unused: ended"]


def test_no_helper_off_the_main_thread():
    box = []
    t = threading.Thread(target=lambda: box.append(ReportHelper.start()))
    t.start()
    t.join()
    assert box == [None]
