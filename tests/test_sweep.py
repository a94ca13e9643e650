"""Tests of sweeps (safefilter.experiment.sweep) and their executors.

Numbers follow from Corollary 1 on the paper's counterexample: the superset trigger's
MIET bound is ``sigma d_b / (L_iota F)`` with ``d_b = -alpha(-b) = b`` for
``alpha(r) = r``, so it grows linearly in ``b``; periodic resampling at that bound
solves at ``0, tau, 2 tau, ... < t_final``. Executors must give identical rows apart
from the timing columns.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from safefilter.errors import ConfigError
from safefilter.experiment import sweep as sweep_mod
from safefilter.experiment.config import load_config, parse_config
from safefilter.experiment.executors import run_tasks
from safefilter.experiment.sweep import TIMING_COLUMNS, run_sweep, sweep_cases

ROOT = Path(__file__).resolve().parents[1]
SIGMA, L_IOTA, F = 0.5, 16.0, 3.61


def small_config(sweep: dict, t_final: float = 0.82, **extra) -> dict:
    cfg = {
        "name": "small-sweep",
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
            "iota": {"type": "linear", "gain": L_IOTA},
            "d": 0.0,
            "F": F,
        },
        "triggers": [
            {
                "label": "superset",
                "type": "superset",
                "sigma": SIGMA,
                "b": 0.5,
                "beta": {"type": "linear", "gain": 1.0},
            },
            {"label": "periodic", "type": "periodic", "period": 0.05},
        ],
        "simulation": {"x0": [0.5, 0.0], "t_final": t_final, "max_events": 20000},
        "sweep": sweep,
    }
    cfg.update(extra)
    return cfg


FOUR_CASES = {
    "x0": {"points": [[0.5, 0.0], [0.0, -0.7]]},
    "values": {"triggers.superset.b": [0.3, 0.6]},
}


def read_rows(path: Path, drop_timing: bool = True) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if drop_timing:
        for r in rows:
            for c in TIMING_COLUMNS:
                r.pop(c)
    return rows


def without_timing(data: dict) -> dict:
    return {k: data[k] for k in ("aggregate", "sweep", "failed_cases", "config")}


# ------------------------------------------------------------------ the mathematics


def test_paper_b_sweep_follows_corollary_1(tmp_path: Path):
    raw = load_config(ROOT / "configs" / "paper_superset_b_sweep.yaml").model_dump()
    raw["simulation"]["t_final"] = 1.5  # shorter horizon, same law
    t_final = 1.5
    data = run_sweep(parse_config(raw), tmp_path, executor="serial")
    bs = [0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0]
    assert data["sweep"]["cases"] == 7 and data["sweep"]["keys"] == ["triggers.superset.b"]
    sup = [a for a in data["aggregate"] if a["label"] == "superset"]
    per = [a for a in data["aggregate"] if a["label"] == "periodic-miet"]
    assert [a["triggers.superset.b"] for a in sup] == bs
    for a, p, b in zip(sup, per, bs, strict=True):
        tau = SIGMA * b / (L_IOTA * F)
        assert a["miet_bound"] == pytest.approx(tau, rel=1e-12)
        assert p["miet_bound"] == pytest.approx(tau, rel=1e-12)  # period: miet
        assert p["solves_min"] == p["solves_max"] == math.floor(t_final / tau) + 1
        assert a["miet_respected"] is True and a["interevent_min"] >= tau
        assert a["unsafe"] == 0 and a["not_completed"] == 0 and a["cases"] == 1
        assert a["h_min"] >= 0
    solves = [a["solves_mean"] for a in sup]
    assert all(
        s1 > s2 for s1, s2 in zip(solves, solves[1:], strict=False)
    )  # larger b, fewer solves
    # with beta = alpha the trigger fires at 16 |e| = sigma b: interevent time ~ b
    ie = [a["interevent_min"] for a in sup]
    assert all(i1 < i2 for i1, i2 in zip(ie, ie[1:], strict=False))
    assert data["runs"] == [] and "solves mean" in data["summary_table"]


def test_rows_columns_and_x0_points(tmp_path: Path):
    data = run_sweep(parse_config(small_config(FOUR_CASES)), tmp_path, executor="serial")
    rows = read_rows(tmp_path / "runs.csv", drop_timing=False)
    assert len(rows) == 4 * 2
    for col in (
        "case",
        "x0[0]",
        "x0[1]",
        "triggers.superset.b",
        "label",
        "type",
        "status",
        "solves",
        "h_min",
        "safe",
        "interevent_min",
        "interevent_mean",
        "miet_bound",
        "miet_respected",
        "hold_error",
        "t_end",
        "wall_time_s",
    ):
        assert col in rows[0]
    # cases = combos x initial states, combo-major, rows ordered by case then trigger
    assert [(r["case"], r["label"]) for r in rows[:4]] == [
        ("0", "superset"),
        ("0", "periodic"),
        ("1", "superset"),
        ("1", "periodic"),
    ]
    got = [
        (float(r["triggers.superset.b"]), float(r["x0[0]"]), float(r["x0[1]"])) for r in rows[::2]
    ]
    assert got == [(0.3, 0.5, 0.0), (0.3, 0.0, -0.7), (0.6, 0.5, 0.0), (0.6, 0.0, -0.7)]
    # periodic 0.05 on [0, 0.82): 17 solves in every case
    assert all(int(r["solves"]) == 17 for r in rows if r["label"] == "periodic")
    assert all(r["status"] == "completed" for r in rows)
    agg = data["aggregate"]
    assert len(agg) == 2 * 2 and all(a["cases"] == 2 for a in agg)
    assert data["resumed_cases"] == 0 and data["computed_cases"] == 4
    assert data["config"]["sweep"]["values"] == {"triggers.superset.b": [0.3, 0.6]}
    assert data["safefilter_version"]
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["aggregate"] == json.loads(json.dumps(agg))
    # runs.parquet is written whenever pyarrow imports (not: checked only if the file exists)
    if importlib.util.find_spec("pyarrow") is not None:
        import pyarrow.parquet as pq

        assert (tmp_path / "runs.parquet").is_file()
        table = pq.read_table(tmp_path / "runs.parquet")
        assert table.num_rows == 8 and table.column("solves").to_pylist()[1] == 17


def test_x0_uniform_is_seeded_and_grid_is_a_product():
    uni = parse_config(
        small_config(
            {"x0": {"uniform": {"low": [-0.5, -0.5], "high": [0.5, 0.5]}, "n": 5, "seed": 7}}
        )
    )
    _, cases, info = sweep_cases(uni)
    expected = np.random.default_rng(7).uniform([-0.5, -0.5], [0.5, 0.5], size=(5, 2))
    assert np.array_equal(np.array([c["x0"] for c in cases]), expected)
    assert info["x0_mode"] == "uniform" and info["x0_columns"] == ["x0[0]", "x0[1]"]
    grid = parse_config(
        small_config(
            {
                "x0": {"grid": [[0.1, 0.2, 0.3], [0.0, 0.4]]},
                "values": {"simulation.t_final": [0.5, 1.0]},
            }
        )
    )
    _, cases, info = sweep_cases(grid)
    assert info["cases"] == 2 * 3 * 2 and info["n_x0"] == 6 and info["n_combos"] == 2
    assert [c["x0"] for c in cases[:6]] == [
        [0.1, 0.0],
        [0.1, 0.4],
        [0.2, 0.0],
        [0.2, 0.4],
        [0.3, 0.0],
        [0.3, 0.4],
    ]
    assert [c["values"]["simulation.t_final"] for c in cases] == [0.5] * 6 + [1.0] * 6


def test_several_value_keys_form_a_product(tmp_path: Path):
    cfg = parse_config(
        small_config({"values": {"issf.iota.gain": [16, 20], "simulation.t_final": [0.32, 0.62]}})
    )
    data = run_sweep(cfg, tmp_path, executor="serial")
    assert data["sweep"]["cases"] == 4
    sup = [a for a in data["aggregate"] if a["label"] == "superset"]
    for a in sup:  # MIET = sigma b / (L_iota F): the swept gain enters the bound
        assert a["miet_bound"] == pytest.approx(SIGMA * 0.5 / (a["issf.iota.gain"] * F))
    per = [a for a in data["aggregate"] if a["label"] == "periodic"]
    assert [a["solves_max"] for a in per] == [7, 13, 7, 13]  # ceil(0.32/0.05), ceil(0.62/0.05)


# ------------------------------------------------------------------ errors up front


@pytest.mark.parametrize(
    "values, key, words",
    [
        ({"triggers.nope.b": [1.0]}, "sweep.values.triggers.nope.b", "no such key"),
        ({"triggers.superset.bb": [1.0]}, "sweep.values.triggers.superset.bb", "no such key"),
        ({"simulation.nothing": [1.0]}, "sweep.values.simulation.nothing", "no such key"),
        ({"barrier.h": [1.0]}, "sweep.values.barrier.h", "not a numeric key"),
        ({"triggers.superset.b": [0.5, -1.0]}, "sweep.values.triggers.superset.b", "positive"),
    ],
)
def test_bad_sweep_keys_fail_before_running(tmp_path: Path, values, key, words):
    cfg = parse_config(small_config({"values": values}))
    out = tmp_path / "never"
    with pytest.raises(ConfigError) as exc:
        run_sweep(cfg, out, executor="serial")
    assert exc.value.key == key and words in str(exc.value)
    assert not out.exists()


# ------------------------------------------------------------------ executors agree


def test_process_executor_matches_serial(tmp_path: Path):
    cfg = parse_config(small_config(FOUR_CASES))
    a = run_sweep(cfg, tmp_path / "serial", executor="serial")
    b = run_sweep(cfg, tmp_path / "process", executor="process", workers=2)
    assert read_rows(tmp_path / "serial" / "runs.csv") == read_rows(
        tmp_path / "process" / "runs.csv"
    )
    assert without_timing(a) == without_timing(b)
    assert a["summary_table"] == b["summary_table"]


def test_dask_local_cluster_matches_serial(tmp_path: Path):
    # dask[distributed] is a hard dependency (pyproject.toml): no skip when it is missing
    cfg = parse_config(small_config(FOUR_CASES))
    a = run_sweep(cfg, tmp_path / "serial", executor="serial")
    b = run_sweep(cfg, tmp_path / "dask", executor="dask", workers=2)
    assert read_rows(tmp_path / "serial" / "runs.csv") == read_rows(tmp_path / "dask" / "runs.csv")
    assert without_timing(a) == without_timing(b)
    assert b["execution"]["executor"] == "dask"


def test_dask_scheduler_address_matches_serial(tmp_path: Path):
    import distributed  # a hard dependency: a missing one is a failure, not a skip

    cfg = parse_config(small_config({"values": {"triggers.superset.b": [0.3, 0.6]}}))
    a = run_sweep(cfg, tmp_path / "serial", executor="serial")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        b = run_sweep(cfg, tmp_path / "dask", executor="dask", scheduler=cluster.scheduler_address)
        # the cluster given by address is not ours to close
        assert cluster.status.name == "running"
    assert read_rows(tmp_path / "serial" / "runs.csv") == read_rows(tmp_path / "dask" / "runs.csv")
    assert without_timing(a) == without_timing(b)


# ------------------------------------------------------------------ failures are data


def _dies_on_two(x: int) -> int:
    if x == 2:
        os._exit(3)  # the worker process dies, as with kill -9 or a segfault
    if x == 4:
        raise ValueError("bad case")
    return x * x


def test_process_executor_survives_a_dead_worker():
    tasks = [(i, (i,)) for i in range(6)]
    out = {k: (r, e) for k, r, e in run_tasks(_dies_on_two, tasks, executor="process", workers=2)}
    assert sorted(out) == list(range(6))
    assert {k: r for k, (r, e) in out.items() if e is None} == {0: 0, 1: 1, 3: 9, 5: 25}
    assert "died" in out[2][1]
    assert out[4][1] == "ValueError: bad case"


def test_failed_case_is_recorded_and_retried(tmp_path: Path, monkeypatch):
    cfg = parse_config(small_config(FOUR_CASES))
    run_sweep(cfg, tmp_path / "ref", executor="serial")
    real = sweep_mod.run_case

    def flaky(config, case):
        if case["case"] == 1:
            raise RuntimeError("worker crashed")
        return real(config, case)

    monkeypatch.setattr(sweep_mod, "run_case", flaky)
    out = tmp_path / "run"
    data = run_sweep(cfg, out, executor="serial")
    assert [f["case"] for f in data["failed_cases"]] == [1]
    assert data["failed_cases"][0]["error"] == "RuntimeError: worker crashed"
    assert data["computed_cases"] == 3
    assert sorted(int(r["case"]) for r in read_rows(out / "runs.csv")) == [0, 0, 2, 2, 3, 3]
    assert sum(a["failed"] for a in data["aggregate"] if a["label"] == "superset") == 1
    monkeypatch.setattr(sweep_mod, "run_case", real)
    again = run_sweep(cfg, out, executor="serial")
    assert again["failed_cases"] == [] and again["resumed_cases"] == 3
    assert again["computed_cases"] == 1
    assert read_rows(out / "runs.csv") == read_rows(tmp_path / "ref" / "runs.csv")


def test_changed_config_recomputes_stale_cases(tmp_path: Path):
    first = small_config(FOUR_CASES)
    run_sweep(parse_config(first), tmp_path, executor="serial")
    again = run_sweep(parse_config(first), tmp_path, executor="serial")
    assert (again["resumed_cases"], again["computed_cases"]) == (4, 0)
    changed = small_config(FOUR_CASES, t_final=0.4)
    data = run_sweep(parse_config(changed), tmp_path, executor="serial")
    assert (data["resumed_cases"], data["computed_cases"]) == (0, 4)
    rows = read_rows(tmp_path / "runs.csv")
    assert {float(r["t_end"]) for r in rows} == {0.4}
    # fewer cases now: the files of the old cases beyond the new count are removed
    fewer = small_config({"values": {"triggers.superset.b": [0.3]}}, t_final=0.4)
    run_sweep(parse_config(fewer), tmp_path, executor="serial")
    assert sorted(p.name for p in (tmp_path / "cases").iterdir()) == ["case_00000.json"]


def test_compare_is_ignored_with_a_note(tmp_path: Path):
    cfg = parse_config(
        small_config(
            {"values": {"triggers.superset.b": [0.5]}}, compare={"periodic": {"guaranteed": True}}
        )
    )
    data = run_sweep(cfg, tmp_path, executor="serial")
    assert "comparison" not in data
    assert any(n.startswith("compare: ignored for sweeps") for n in data["notes"])


def test_cli_exits_1_when_cases_failed_and_0_after_the_retry(tmp_path: Path, monkeypatch, capsys):
    """A sweep with failed cases keeps the rest, says so on one line, exits 1; a rerun fixes it."""
    import yaml

    from safefilter.cli import main

    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(small_config(FOUR_CASES)))
    real = sweep_mod.run_case

    def flaky(config, case):
        if case["case"] == 2:
            raise RuntimeError("worker crashed")
        return real(config, case)

    monkeypatch.setattr(sweep_mod, "run_case", flaky)
    out = tmp_path / "run"
    args = ["run", str(path), "--executor", "serial", "--out", str(out), "--no-report", "-q"]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: 1 sweep case(s) failed (first: case 2")
    monkeypatch.setattr(sweep_mod, "run_case", real)
    assert main(args) == 0
