"""Asymmetric class-K functions: beta >= alpha on all of R with beta != alpha (Assumption 4)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

import safefilter as sf
from safefilter.class_k import Asymmetric, Cubic, Linear, OddPower, make_class_k
from safefilter.errors import ConfigError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config, parse_config
from safefilter.triggers import check_beta_dominates

ROOT = Path(__file__).resolve().parents[1]


def test_values_inverse_lipschitz_and_to_dict() -> None:
    a = make_class_k({"type": "linear", "gain": 2.0, "gain_negative": 0.5})
    assert isinstance(a, Asymmetric)
    assert a(3.0) == 6.0 and a(-3.0) == -1.5 and a(0.0) == 0.0
    np.testing.assert_array_equal(a(np.array([-2.0, 0.0, 1.0])), [-1.0, 0.0, 2.0])
    assert a.inverse(6.0) == 3.0 and a.inverse(-1.5) == -3.0
    assert a.lipschitz(-5.0, -1.0) == 0.5 and a.lipschitz(-1.0, 1.0) == 2.0
    assert a.lipschitz(-math.inf, math.inf) == 2.0
    assert a.to_dict() == {"type": "linear", "gain": 2.0, "gain_negative": 0.5}
    assert make_class_k(a.to_dict()) == a

    c = make_class_k({"type": "cubic", "gain": 1.0, "gain_negative": 3.0})
    assert c(2.0) == 8.0 and c(-2.0) == -24.0
    assert c.lipschitz(-1.0, 2.0) == 12.0  # max(3 * 1^2 * 1, 3 * 2^2 * 1)
    assert c.lipschitz(-2.0, 1.0) == 36.0
    assert c.inverse(-24.0) == pytest.approx(-2.0)
    assert make_class_k(c.to_dict()) == c

    p = make_class_k({"type": "power", "gain": 1.0, "power": 2.5, "gain_negative": 2.0})
    assert p(4.0) == pytest.approx(32.0) and p(-4.0) == pytest.approx(-64.0)
    assert p.to_dict() == {"type": "power", "gain": 1.0, "power": 2.5, "gain_negative": 2.0}
    mixed = Asymmetric(Linear(2.0), Cubic(1.0))  # different families: a nested form
    assert make_class_k(mixed.to_dict()) == mixed and len({mixed, a, c}) == 3
    assert mixed(-2.0) == -8.0 and mixed.lipschitz(-2.0, 1.0) == 12.0
    # equal gains give the plain (odd) function
    assert make_class_k({"type": "linear", "gain": 2.0, "gain_negative": 2.0}) == Linear(2.0)
    # strictly increasing through 0
    r = np.linspace(-3, 3, 601)
    for fn in (a, c, p):
        assert np.all(np.diff(fn(r)) > 0)


def test_bad_gain_negative_named() -> None:
    with pytest.raises(ConfigError, match="gain_negative") as info:
        make_class_k({"type": "linear", "gain": 1.0, "gain_negative": -1.0}, where="beta")
    assert info.value.key == "beta.gain_negative"
    with pytest.raises(ConfigError, match="gain_negative must be a positive number"):
        parse_config(
            {
                **load_config(ROOT / "configs" / "paper_asymmetric_beta.yaml").model_dump(
                    exclude_none=True
                ),
                "triggers": [
                    {"type": "strong", "sigma": 0.5, "beta": {"gain": 2.0, "gain_negative": 0}}
                ],
            }
        )


def test_beta_dominates_with_beta_not_alpha() -> None:
    alpha = Linear(1.0)
    check_beta_dominates(Asymmetric(Linear(2.0), Linear(1.0)), alpha, "beta")
    check_beta_dominates(
        Asymmetric(Linear(2.0), Linear(0.5)), alpha, "beta"
    )  # |beta| smaller below
    for bad in (Linear(2.0), Asymmetric(Linear(2.0), Linear(1.5)), Cubic(1.0)):
        with pytest.raises(ConfigError, match="Assumption 4"):
            check_beta_dominates(bad, alpha, "beta")
    # the superset alpha_b of a cubic alpha (Theorem 2) against an asymmetric cubic beta
    alpha_b, _ = sf.superset_constants(Cubic(1.0), 0.5)
    check_beta_dominates(Asymmetric(Cubic(1.0), Cubic(1.0)), Cubic(1.0), "beta")
    with pytest.raises(ConfigError):
        check_beta_dominates(Asymmetric(OddPower(2.0, 3.0), Cubic(1.0)), alpha_b, "beta")


def _first_event_closed_form(c: float, b: float, sigma: float = 0.5) -> float:
    # x(t) = exp(h_i t / 2) R(t) x_i (proof of Lemma 1), x_i = (0.5, 0), h_i = 0.75;
    # superset trigger with alpha = r: iota(|e|) = 16 |e| = beta(h(x) + b) - (h(x) + b) + sigma b
    xi = np.array([0.5, 0.0])
    hi = 0.75

    def x(t: float) -> np.ndarray:
        R = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
        return math.exp(hi * t / 2) * R @ xi

    def trig(t: float) -> float:
        hb = 1 - x(t) @ x(t) + b
        beta = c * hb if hb >= 0 else hb
        return beta - hb + sigma * b - 16 * np.linalg.norm(xi - x(t))

    return brentq(trig, 1e-9, 1.0, xtol=1e-15)


@pytest.mark.parametrize("fast", [False, True])
def test_asymmetric_superset_first_event_matches_closed_form(fast: bool) -> None:
    built = build_experiment(load_config(ROOT / "configs" / "paper_asymmetric_beta.yaml"))
    for trig in built.triggers[1:3]:
        c = trig.beta.positive.gain
        run = sf.simulate(
            built.system,
            built.controller,
            trig,
            [0.5, 0.0],
            1.0,
            barriers=built.barriers,
            issf=built.issf,
            fast=fast,
        )
        assert run.path == ("fast" if fast else "plain")
        t1 = _first_event_closed_form(c, 0.5)
        assert run.event_times[1] == pytest.approx(t1, rel=1e-8)
        assert run.h_min >= 0
    # the first interevent time the paper's Fig. 2 shows
    assert _first_event_closed_form(1.2047, 0.5) == pytest.approx(0.0583, abs=5e-5)


def test_shipped_asymmetric_config_builds_and_orders_the_triggers() -> None:
    built = build_experiment(load_config(ROOT / "configs" / "paper_asymmetric_beta.yaml"))
    beta = {t.label: t.beta for t in built.triggers if t.kind == "superset"}
    assert beta["superset-fig2"].to_dict() == {
        "type": "linear",
        "gain": 1.2047,
        "gain_negative": 1.0,
    }
    solves = {}
    for trig in built.triggers[:3]:
        run = sf.simulate(
            built.system,
            built.controller,
            trig,
            built.x0,
            2.0,
            barriers=built.barriers,
            issf=built.issf,
        )
        assert run.h_min >= 0 and run.interevent_times.min() >= run.miet_bound
        solves[trig.label] = run.solves
    assert solves["superset"] > solves["superset-fig2"] > solves["superset-beta2"]
