"""The gymnasium safety wrapper and the Pendulum-v1 example, run headless."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safefilter as sf
from safefilter.errors import ConfigError
from safefilter.integrations.gymnasium import SafetyFilterWrapper

ROOT = Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location(
        "gym_pendulum", ROOT / "experiments" / "gym_pendulum.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_runs_headless_and_keeps_the_limit() -> None:
    ex = _example()
    rows = ex.run(episodes=3, steps=120, seed=0, policy="push")
    assert len(rows) == 3
    for row in rows:
        assert row["steps"] == 120
        assert 1 <= row["solves"] < row["steps"]  # event-triggered: fewer solves than steps
        assert row["max_abs_theta"] <= ex.THETA_MAX
        # pushed toward the limit, the pendulum settles at theta_max - d / (alpha k)
        settle = ex.THETA_MAX - ex.MARGIN / (ex.ALPHA * ex.K)
        assert abs(abs(row["final_theta"]) - settle) < 0.02
    rows = ex.run(episodes=2, steps=60, seed=1, policy="random")
    assert all(r["max_abs_theta"] <= ex.THETA_MAX and r["solves"] <= r["steps"] for r in rows)


def test_wrapper_clock_reset_and_info() -> None:
    ex = _example()
    env = ex.make_env("strong")
    assert env.dt == 0.05
    # MIET bound of the strong trigger sigma d / (L_iota F), far below the env step
    L = math.hypot(15.0, ex.K) + ex.ALPHA * math.sqrt(1 + ex.K**2)
    F = math.hypot(2 * ex.K * ex.THETA_MAX, 15 * math.sin(ex.THETA_MAX) + 6.0)
    assert env.miet_bound == pytest.approx(0.5 * ex.MARGIN / (L * F))
    assert env.covers_step is False
    with pytest.raises(ConfigError, match="reset"):
        env.step(np.array([0.0], dtype=np.float32))
    obs, info = env.reset(seed=0, options={"x_init": 0.05, "y_init": 0.05})
    assert info["safefilter"]["solves"] == 0 and len(info["safefilter"]["h"]) == 2
    times, events = [], 0
    for _ in range(10):
        obs, _r, _te, _tr, info = env.step(np.array([2.0], dtype=np.float32))
        times.append(info["safefilter"]["t"])
        events += info["safefilter"]["event"]
        assert env.action_space.contains(info["safefilter"]["applied"])
    np.testing.assert_allclose(times, 0.05 * np.arange(10))
    assert info["safefilter"]["solves"] == events >= 1 and info["safefilter"]["steps"] == 10
    env.reset(seed=1)
    assert env.solves == 0  # a new episode: the controller was reset
    obs, _r, _te, _tr, info = env.step(np.array([0.0], dtype=np.float32))
    assert info["safefilter"]["event"] and info["safefilter"]["solves"] == 1


def test_wrapper_validates_its_arguments() -> None:
    model = sf.ControlAffineSystem.from_expressions(
        ["omega", "15*sin(theta)"], [["0"], ["3"]], ["theta", "omega"], u_min=[-2], u_max=[2]
    )
    bar = sf.Barrier.high_order("0.3 - theta", model, 2, [1.0])
    env = gym.make("Pendulum-v1")
    with pytest.raises(ConfigError, match="dt must be a positive number"):
        SafetyFilterWrapper(env, model, bar, sf.Periodic(0.1), lambda o: o[:2], dt=-1.0)
    with pytest.raises(ConfigError, match="state_fn"):
        SafetyFilterWrapper(env, model, bar, sf.Periodic(0.1), None)
    plain = sf.Barrier.from_expression("0.3 - theta", ["theta", "omega"])
    with pytest.raises(sf.RelativeDegreeError, match="relative_degree: 2"):
        SafetyFilterWrapper(env, model, plain, sf.Periodic(0.1), lambda o: o[:2])


def test_sampled_example_reports_honestly_whether_the_step_is_covered() -> None:
    """The default trigger is the sampled-data strong trigger at the env step: events only at
    steps, and the report says the 0.05 s step is not admissible from every event state, while
    the largest admissible period from the initial state is far above the continuous MIET."""
    ex = _example()
    env = ex.make_env("sampled")
    assert env.controller.monitor.period == pytest.approx(env.dt)
    rows = ex.run(episodes=1, steps=80, seed=0, policy="push", trigger="sampled")
    row = rows[0]
    assert row["max_abs_theta"] <= ex.THETA_MAX
    sd = row["sampled"]
    assert sd["bound"].startswith("local") and sd["resets"] == row["solves"]
    assert row["covered"] is (sd["resets_not_admissible"] == 0)
    largest = ex.largest_sampled_period()
    cont = ex.make_env("strong")
    assert cont.miet_bound < largest < env.dt
