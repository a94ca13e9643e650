"""``safefilter bench --quick --json`` runs and writes well-formed JSON (no timing is asserted)."""

from __future__ import annotations

import json

from safefilter.bench import SECTIONS
from safefilter.cli import main


def test_bench_quick_writes_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    assert data["quick"] is True
    assert set(SECTIONS) <= set(data)
    for s in data["qp"]["streams"].values():
        assert {"per_solve_us", "max_abs_diff_vs_daqp", "auto_over_floor", "floor"} <= set(s)
        assert {"auto", "daqp", "daqp-direct", "cvxpy", "cvxpy-rebuilt"} <= set(s["per_solve_us"])
    assert data["qp"]["filter_solve"]
    for s in data["sim"].values():
        if isinstance(s, dict):
            assert {"events", "events_per_s", "baseline_over_fast", "plain_over_fast"} <= set(s)
            assert s["event_time_rel_err_fast_vs_baseline"] < 1e-8
    assert {"fast", "plain"} <= set(data["memory"])
    assert data["memory"]["fast"]["peak_traced_MB"] > 0
    # the sweep module is part of the package: its section must run, not be skipped, and the
    # quick bench's two executors must both finish with identical results
    sweep = data["sweep"]
    assert "skipped" not in sweep, sweep
    assert set(sweep["seconds"]) == {"serial", "process"}, sweep
    assert sweep["process_identical"] is True
    assert {"events", "barriers", "events_profile"} <= set(data["scaling"])
    assert "| comparison | ratio |" in capsys.readouterr().out
