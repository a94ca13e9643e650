"""Tests of safefilter.experiment.compare: periodic baselines at the MIET bound and tuned.

The paper's counterexample has a closed-form flow under a held input: with
``h = 1 - |x|^2``, ``dh f = 0`` and ``dh g u = -2 |x|^2 u = -2 (1 - h) u``; the nominal
input ``u_i = h_i / 2`` held from ``t_i`` gives ``h' = -(1 - h) h_i``, so

    h(t_i + s) = 1 - (1 - h_i) exp(h_i s),

monotone on each hold interval. Periodic resampling with period ``T`` is then the
scalar map ``h_{i+1} = 1 - (1 - h_i) exp(h_i T)`` and its minimum over a run is the
minimum over the events and the end point: an independent check of every probe of
the bisection.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from safefilter.experiment import compare as compare_mod
from safefilter.experiment.build import build_experiment
from safefilter.experiment.compare import TUNED_NOTE, run_comparison
from safefilter.experiment.config import parse_config
from safefilter.experiment.runner import run_experiment

SIGMA, B, L_IOTA, F = 0.5, 0.5, 16.0, 3.61
X0 = (0.5, 0.0)


def cex_config(
    t_final: float = 6.769,
    *,
    naive: bool = False,
    tuned: dict | bool | None = None,
    guaranteed: bool = True,
) -> dict:
    triggers = [
        {
            "label": "superset",
            "type": "superset",
            "sigma": SIGMA,
            "b": B,
            "beta": {"type": "linear", "gain": 1.0},
        },
        {"label": "periodic-fixed", "type": "periodic", "period": 0.05},
    ]
    if naive:
        triggers.insert(0, {"label": "naive", "type": "naive", "sigma": SIGMA})
    periodic: dict = {"guaranteed": guaranteed}
    if tuned is not None:
        periodic["tuned"] = tuned
    return {
        "name": "cex-compare",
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
        "triggers": triggers,
        "simulation": {"x0": list(X0), "t_final": t_final, "max_events": 20000},
        "compare": {"periodic": periodic},
    }


def map_h_min(period: float, t_final: float, x0=X0) -> float:
    """Minimum of h under periodic resampling, from the closed-form map."""
    h = 1.0 - x0[0] ** 2 - x0[1] ** 2
    lowest = h
    t = 0.0
    while True:
        step = min(period, t_final - t)
        h = 1.0 - (1.0 - h) * math.exp(h * step)
        lowest = min(lowest, h)
        t += period
        if t >= t_final * (1 - 1e-15):
            return lowest


def test_guaranteed_periodic_is_at_the_miet_bound():
    data = run_experiment(parse_config(cex_config(tuned=False)), write=False)
    (entry,) = data["comparison"]  # the periodic trigger of the file is not compared
    tau = SIGMA * B / (L_IOTA * F)  # Corollary 1: sigma d_b / (L_iota F), d_b = -alpha(-b) = b
    assert entry["label"] == "superset"
    assert entry["miet_bound"] == pytest.approx(tau, rel=1e-12)
    g = entry["periodic_guaranteed"]
    assert g["period"] == pytest.approx(tau, rel=1e-12)
    # scheduled events at 0, tau, 2 tau, ... < t_final
    assert g["solves"] == math.floor(6.769 / tau) + 1 == 1564
    assert g["status"] == "completed" and g["safe"] is True
    assert g["h_min"] == pytest.approx(map_h_min(tau, 6.769), abs=1e-9)
    assert g["hold_error"] > 0
    run = next(r for r in data["runs"] if r["label"] == "superset")
    assert entry["solves"] == run["solves"]
    assert entry["hold_error"] == run["hold_error"]
    assert entry["ratio_guaranteed"] == run["solves"] / 1564
    assert entry["periodic_tuned"] is None and "not requested" in entry["tuned_reason"]
    assert "C_b" in entry["safety"] and "original h >= 0" in entry["safety"]


def test_tuned_period_matches_the_closed_form_map():
    t_final = 6.769
    tuned_spec = {"low": 0.001, "high": 2.0, "rtol": 0.02}
    data = run_experiment(parse_config(cex_config(tuned=tuned_spec)), write=False)
    (entry,) = data["comparison"]
    t = entry["periodic_tuned"]
    assert t["bracket"] == [0.001, 2.0] and t["rtol"] == 0.02 and t["note"] == TUNED_NOTE
    assert "this scenario only" in t["note"] and "monotone" in t["note"]
    assert t["at_bracket_edge"] is False
    # every probe's h_min agrees with the closed-form map, and so does its verdict
    assert len(t["probes"]) == t["iterations"] + 2
    for p in t["probes"]:
        exact = map_h_min(p["period"], t_final)
        assert p["h_min"] == pytest.approx(exact, abs=1e-8)
        if abs(exact) > 1e-7:
            assert p["safe"] is (exact >= 0)
    # the chosen period is safe, the next larger probe unsafe, within rtol
    assert t["safe"] is True and map_h_min(t["period"], t_final) >= -1e-9
    assert map_h_min(t["unsafe_above"], t_final) < -1e-6
    assert t["unsafe_above"] / t["period"] - 1 <= 0.02
    # the map h -> 1 - (1 - h) e^{hT} has slope 1 - T at 0: safe for T <= 1, and any T a
    # little above 1 overshoots once h is small, so T* sits just around 1 here
    assert 0.97 < t["period"] <= 1.05
    n_solves = math.ceil(t_final / t["period"])
    assert t["solves"] == n_solves
    assert t["hold_error"] is not None and t["hold_error"] > 0
    assert entry["ratio_tuned"] == entry["solves"] / t["solves"]


def test_tuned_unsafe_even_at_low():
    assert map_h_min(1.2, 6.769) < -1e-3  # independent check of the premise
    data = run_experiment(
        parse_config(cex_config(tuned={"low": 1.2, "high": 2.0}, guaranteed=False)), write=False
    )
    (entry,) = data["comparison"]
    assert entry["periodic_tuned"] is None
    assert entry["tuned_reason"].startswith("unsafe even at low")
    assert entry["tuned_search"]["probes"][0]["period"] == 1.2
    assert len(entry["tuned_search"]["probes"]) == 1
    assert entry["ratio_tuned"] is None
    assert entry["periodic_guaranteed"] is None
    assert "not requested" in entry["guaranteed_reason"]


def test_tuned_high_already_safe_is_flagged_at_the_edge():
    data = run_experiment(
        parse_config(cex_config(tuned={"low": 0.1, "high": 0.5}, guaranteed=False)), write=False
    )
    t = data["comparison"][0]["periodic_tuned"]
    assert t["period"] == 0.5 and t["at_bracket_edge"] is True and t["iterations"] == 0
    assert t["solves"] == math.ceil(6.769 / 0.5) == 14
    assert t["h_min"] == pytest.approx(map_h_min(0.5, 6.769), abs=1e-9)


def test_naive_has_no_guaranteed_period_and_tuned_is_searched_once(monkeypatch):
    cfg = parse_config(cex_config(1.0, naive=True, tuned={"low": 0.01, "high": 2.0}))
    built = build_experiment(cfg)
    from safefilter.experiment.runner import run_trigger

    runs = [run_trigger(built, trig)[1] for trig in built.triggers]
    calls: list[float] = []
    real = compare_mod.run_trigger

    def counting(b, trig, *args, **kwargs):
        calls.append(trig.period)
        return real(b, trig, *args, **kwargs)

    monkeypatch.setattr(compare_mod, "run_trigger", counting)
    comp = run_comparison(built, runs)
    assert [c["label"] for c in comp] == ["naive", "superset"]
    naive, sup = comp
    assert naive["periodic_guaranteed"] is None and naive["ratio_guaranteed"] is None
    assert "no MIET bound" in naive["guaranteed_reason"]
    assert naive["miet_bound"] is None
    assert sup["periodic_guaranteed"]["period"] == pytest.approx(SIGMA * B / (L_IOTA * F))
    # one guaranteed run + the bisection probes + the final tuned run, for both triggers
    t = sup["periodic_tuned"]
    assert naive["periodic_tuned"] == t
    assert len(calls) == 1 + len(t["probes"]) + 1
    assert naive["ratio_tuned"] == naive["solves"] / t["solves"]
    assert sup["ratio_tuned"] == sup["solves"] / t["solves"]


def test_results_json_has_the_comparison(tmp_path: Path):
    run_experiment(parse_config(cex_config(2.0, tuned={"low": 0.05, "high": 2.0})), tmp_path)
    data = json.loads((tmp_path / "results.json").read_text())
    (entry,) = data["comparison"]
    for key in (
        "label",
        "solves",
        "hold_error",
        "h_min",
        "safe",
        "miet_bound",
        "periodic_guaranteed",
        "periodic_tuned",
        "ratio_guaranteed",
        "ratio_tuned",
    ):
        assert key in entry
    for key in ("period", "solves", "h_min", "safe", "hold_error", "status"):
        assert key in entry["periodic_guaranteed"]
    for key in (
        "period",
        "solves",
        "h_min",
        "safe",
        "hold_error",
        "status",
        "bracket",
        "rtol",
        "iterations",
        "note",
    ):
        assert key in entry["periodic_tuned"]
