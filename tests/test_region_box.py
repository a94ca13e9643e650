"""The box-shaped region trigger, ``Region(r, shape="box")``: tightening, exits, MIET, YAML.

The box ``{x : |x - x_i|_inf <= r}`` is watched coordinate by coordinate, its rows are
tightened by ``iota(r sqrt(n))`` (the corners are ``r sqrt(n)`` from ``x_i``), and its MIET
bound is ``r / F`` (see safefilter.region).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

import safefilter as sf
from safefilter.cli import main
from safefilter.errors import ConfigError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config
from safefilter.region import Region, TransformedFilter
from safefilter.triggers import TriggerContext, make_trigger

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SHIPPED = CONFIGS / "single_integrator_region.yaml"


def _scenario(name: str, **params):
    sc = sf.builtin_scenario(name, **params)
    k = sf.CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    kw = dict(barriers=sc.barriers, issf=sc.issf, region=sc.extra["in_region"])
    return sc, k, kw


def _exit_residuals(run, r: float, norm) -> np.ndarray:
    """``norm(x_{i+1} - x_i) - r`` at every event after the first (none is scheduled here)."""
    X = np.asarray(run.event_states, dtype=float)
    return np.array([norm(b - a) - r for a, b in zip(X[:-1], X[1:])])


def _inf(v):
    return float(np.max(np.abs(v)))


def _two(v):
    return float(np.linalg.norm(v))


def _assert_guaranteed_run(run, r: float, F: float) -> None:
    """Safe over the horizon, every interval above the reported bound, audit held, box kept."""
    assert run.status == "completed" and run.safe is True
    assert run.h_min >= 0
    assert run.miet_bound == pytest.approx(r / F, rel=1e-12)  # r / F, not r / F_inf
    assert run.interevent_times.min() >= run.miet_bound * (1 - 1e-9)
    a = run.assumptions
    assert a["held"] is True and a["first_violation"] is None
    assert {"speed", "issf", "box", "inputs"} <= set(a["checked"]) and "ball" not in a["checked"]
    assert a["observed"]["box_e_max"] <= r * (1 + 1e-6)


# ----------------------------------------------------------------------------- the tightening


def test_box_tightening_is_iota_of_r_sqrt_n():
    for name, n in (("single_integrator", 2), ("unicycle", 3)):
        sc, k, _ = _scenario(name)
        assert sc.system.nstates == n
        ctx = TriggerContext(sc.system, sc.barriers, sc.issf)
        r = 0.03
        kt = Region(r, shape="box").wrap_controller(k, ctx)
        kb = Region(r).wrap_controller(k, ctx)
        assert isinstance(kt, TransformedFilter)
        iotas = [c[1] for c in sc.issf.per_barrier(len(sc.barriers))]
        np.testing.assert_allclose(kt.tightening, [float(i(r * math.sqrt(n))) for i in iotas])
        np.testing.assert_allclose(kb.tightening, [float(i(r)) for i in iotas])  # ball unchanged
        assert Region(r, shape="box").error_radius(n) == pytest.approx(r * math.sqrt(n))


def _wall(n: int, r: float, t_final: float = 3.0, shape: str = "box"):
    """``x' = u`` in R^n, ``|u_k| <= 1``, the wall ``h = c.x + 1``, ``c = (1, ..., 1) / sqrt(n)``.

    ``phi(x, u) = c.u + a h(x)`` changes by exactly ``a c.(x - y)``, so ``iota(s) = a s`` is
    tight, attained along the diagonal ``c``; the nominal drives along ``-c`` into the wall,
    so each hold leaves the box through its corner ``x_i - r (1, ..., 1)``, where
    ``|e|_2 = r sqrt(n)``: the worst case of the tightening.
    """
    a, d = 2.0, 0.1
    c = np.ones(n) / math.sqrt(n)
    system = sf.ControlAffineSystem(
        lambda x: np.zeros(n), lambda x: np.eye(n), n, n, u_min=-np.ones(n), u_max=np.ones(n)
    )
    wall = sf.Barrier(lambda x: float(c @ x) + 1.0, lambda x: c.copy(), n, name="wall")
    k = sf.CBFQPFilter(system, wall, nominal=lambda x: -np.ones(n), alpha=sf.Linear(a), margin=d)
    issf = sf.ISSfConstants(alpha=sf.Linear(a), iota=sf.Linear(a), d=d, F=math.sqrt(n))
    run = sf.simulate(
        system, k, Region(r, shape=shape), np.full(n, 0.5), t_final, barriers=wall, issf=issf
    )
    return run, wall, a, d


@pytest.mark.parametrize("n", [2, 3])
def test_cbf_condition_holds_over_each_whole_hold_on_a_tight_wall(n):
    """The conclusion of the proof along the run: ``h' + alpha(h) >= d`` at every stored point.

    Here ``iota`` is exact and every exit is through a corner, so a tightening by
    ``iota(r)`` (the ball's) leaves a deficit ``a r (sqrt(n) - 1)`` at each exit.
    """
    r = 0.05
    run, wall, a, d = _wall(n, r)
    assert run.status == "completed" and run.safe is True and run.solves > 10
    # the nominal input (-1, ..., -1) is held, projected on the diagonal: x' = s(t) (1, ..., 1)
    U = np.asarray(run.inputs)
    np.testing.assert_allclose(U - U[:, :1], 0.0, atol=1e-9)
    c = np.ones(n) / math.sqrt(n)
    # h' + a h - d at the stored points, with the input held there
    K = np.searchsorted(run.event_times, run.t, side="right") - 1
    slack = U[K] @ c + a * np.array([wall(x) for x in run.x]) - d
    assert slack.min() >= -1e-7
    # and at each exit (the next event state, still under the held input): the worst point
    X = np.asarray(run.event_states)
    at_exit = np.array([U[i] @ c + a * wall(X[i + 1]) - d for i in range(len(X) - 1)])
    assert at_exit.min() >= -1e-7
    assert np.sum(at_exit <= 1e-6) >= 5  # attained at the corners: nothing to spare here
    np.testing.assert_allclose(_exit_residuals(run, r, _inf), 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- runs


def test_box_on_the_shipped_region_scenario():
    built = build_experiment(load_config(SHIPPED))
    region, region_name = built.region
    kw = dict(barriers=built.barriers, issf=built.issf, region=region, region_name=region_name)
    F = built.issf.F
    for r in (0.02, 0.05, 0.1):
        box = sf.simulate(
            built.system, built.controller, Region(r, shape="box"), built.x0, built.t_final, **kw
        )
        _assert_guaranteed_run(box, r, F)
        assert box.path == "fast"  # the built-in single integrator is written as expressions
        # every event is an exit from the box: max_k |x_k - x_i,k| = r
        np.testing.assert_allclose(_exit_residuals(box, r, _inf), 0.0, atol=1e-9)
        # the ball's exits are on the ball, not on the box (diagonal motion: inside it)
        ball = sf.simulate(built.system, built.controller, Region(r), built.x0, built.t_final, **kw)
        np.testing.assert_allclose(_exit_residuals(ball, r, _two), 0.0, atol=1e-9)
        assert np.max(np.abs(_exit_residuals(ball, r, _inf))) > 1e-3
        # the box contains the ball: it holds longer and solves less, here
        assert box.solves < ball.solves
    # the straight leg to the goal is at |u_k| <= 1: the intervals reach r / F_inf = r
    assert box.interevent_times.min() == pytest.approx(0.1, rel=1e-9)


def test_box_on_held_out_geometries():
    """Another obstacle layout, and the unicycle (3 states, its own constants)."""
    layout = [1.5, -0.4, 0.6, 3.0, 0.6, 0.7, 4.6, -0.6, 0.5]
    for name, params, r in (
        ("single_integrator", {"obstacles": layout, "goal": [6.0, 0.5]}, 0.05),
        ("unicycle", {}, 0.01),
    ):
        sc, k, kw = _scenario(name, **params)
        run = sf.simulate(sc.system, k, Region(r, shape="box"), sc.x0, sc.t_final, **kw)
        _assert_guaranteed_run(run, r, sc.issf.F)
        np.testing.assert_allclose(_exit_residuals(run, r, _inf), 0.0, atol=1e-9)
        assert run.solves > 50  # the constraint was active: the obstacles were passed


def test_reported_miet_is_r_over_F_and_the_unicycle_gets_close_to_it():
    """``|x'|_inf <= 3`` on the unicycle (``omega_max = 3``, ``v = 1``): intervals
    ``>= r / 3``, above ``r / F = r / sqrt(10)`` but below ``r sqrt(3) / F`` (the corner
    distance over ``F``, not a valid bound)."""
    sc, k, kw = _scenario("unicycle")
    r = 0.005
    run = sf.simulate(sc.system, k, Region(r, shape="box"), sc.x0, sc.t_final, **kw)
    assert run.miet_bound == pytest.approx(r / sc.issf.F)
    m = run.interevent_times.min()
    assert m >= r / sc.issf.F
    assert m < r * math.sqrt(3) / sc.issf.F
    assert m == pytest.approx(r / 3.0, rel=1e-6)


@pytest.mark.parametrize("u_nom, r", [([1.0, 0.5], 0.1), ([-0.3, 0.2], 0.02), ([0.4, -0.4], 0.05)])
def test_box_exit_times_match_the_closed_form(u_nom, r):
    """``x' = u`` constant: the box is left after ``r / max_k |u_k|`` (the ball after ``r / |u|``)."""
    system = sf.ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    c = np.array([50.0, 50.0])
    bar = sf.Barrier(lambda x: (x - c) @ (x - c) - 1.0, lambda x: 2 * (x - c), 2, name="far")
    k = sf.CBFQPFilter(system, bar, nominal=lambda x: np.asarray(u_nom, float), margin=0.0)
    speed = float(np.linalg.norm(u_nom))
    issf = sf.ISSfConstants(iota=sf.Linear(2 * speed + 160.0), d=0.0, F=speed)
    run = sf.simulate(system, k, Region(r, shape="box"), [0.0, 0.0], 2.0, issf=issf, barriers=bar)
    exit_time = r / float(np.max(np.abs(u_nom)))
    assert run.status == "completed" and run.interevent_times.size >= 9
    np.testing.assert_allclose(run.interevent_times, exit_time, rtol=1e-9)
    assert run.miet_bound == pytest.approx(r / speed)
    assert run.assumptions["held"] is True


def test_audit_flags_a_state_outside_the_box_and_not_the_corner():
    from safefilter.simulate.audit import Audit

    sc, k, _ = _scenario("single_integrator")
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf, controller=k)
    mon = Region(0.05, shape="box").monitor(ctx)
    assert mon.nterms == 2 and mon.rate_bounds() == [sc.issf.F] * 2
    # moving away from the obstacles, so that only the region is in question
    ev_t, ev_x, ev_u = np.array([0.0]), np.array([[0.0, 0.0]]), np.array([[-0.6, -0.6]])
    # (-0.049, -0.049) is 0.069 from x_i: outside the ball, inside the box
    for far, held in ((0.049, True), (0.051, False)):
        audit = Audit(mon, sc.system)
        T = np.array([0.0, far / 0.6])
        X = np.array([[0.0, 0.0], [-far, -far]])
        audit.check_run(T, X, ev_t, ev_x, ev_u, ["solved"])
        res = audit.result()
        assert res["held"] is held and "box" in res["checked"]
        assert res["observed"]["box_e_max"] == pytest.approx(far)
        if not held:
            assert "box radius" in res["first_violation"]["what"]


# ----------------------------------------------------------------------------- kernels


def _expression_loop():
    """``p' = u``, ``|u_k| <= 1``, one disk, all as expressions: the fast path applies."""
    from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression

    names = ["p1", "p2"]
    system = sf.ControlAffineSystem(
        VectorExpression(["0", "0"], names),
        MatrixExpression([["1", "0"], ["0", "1"]], names),
        2,
        2,
        u_min=[-1.0, -1.0],
        u_max=[1.0, 1.0],
        state_names=tuple(names),
    )
    e = ScalarExpression("(p1 - 2)**2 + (p2 - 0.3)**2 - 0.64", names)
    bar = sf.Barrier(e, e.gradient, 2, name="h", batch=e.batch, validate=False)
    k = sf.CBFQPFilter(
        system, bar, nominal=lambda x: np.clip(np.array([6.0, 0.0]) - x, -1, 1), margin=0.2
    )
    # L_iota = 2 sqrt(2) + 2 D over [-1, 7] x [-3, 3] (D = 5.99): as the built-in's
    issf = sf.ISSfConstants(iota=sf.Linear(14.81), d=0.2, F=math.sqrt(2.0))
    return system, k, bar, issf


@pytest.mark.parametrize("shape", ["ball", "box"])
def test_generated_code_gives_the_numpy_kernels_events(shape):
    """The region terms are generated code on expression loops (``path == "fast"``), alone
    and in ``any_of``; the events are the numpy kernel's (and the compiled segment's)."""
    from safefilter.simulate import compiled

    system, k, bar, issf = _expression_loop()
    for trig in (Region(0.05, shape=shape), sf.AnyOf([sf.Strong(0.5), Region(0.05, shape=shape)])):
        kw = dict(barriers=bar, issf=issf)
        plain = sf.simulate(system, k, trig, [0.0, 0.0], 6.0, fast=False, **kw)
        fast = sf.simulate(system, k, trig, [0.0, 0.0], 6.0, **kw)
        assert (plain.path, fast.path) == ("plain", "fast")
        runs = [fast]
        if compiled.available()[0]:
            comp = sf.simulate(system, k, trig, [0.0, 0.0], 6.0, compiled=True, **kw)
            assert comp.path == "compiled"
            runs.append(comp)
        for run in runs:
            assert run.solves == plain.solves > 20 and run.qp_status == plain.qp_status
            np.testing.assert_allclose(run.event_times, plain.event_times, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(run.event_states, plain.event_states, atol=1e-9)
            assert run.safe is plain.safe is True
            assert run.assumptions["held"] is plain.assumptions["held"] is True
        if isinstance(trig, Region):
            norm = _inf if shape == "box" else _two
            np.testing.assert_allclose(_exit_residuals(fast, 0.05, norm), 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- configuration


def test_shape_round_trips_through_params_and_yaml(tmp_path):
    box = Region(0.05, shape="box", label="b")
    assert box.params() == {"label": "b", "type": "region", "radius": 0.05, "shape": "box"}
    assert make_trigger(box.params()).shape == "box"
    # the ball's record is unchanged (no shape key), and it rebuilds as a ball
    assert Region(0.05).params() == {"label": "region", "type": "region", "radius": 0.05}
    assert make_trigger(Region(0.05).params()).shape == "ball"
    cfg = yaml.safe_load(SHIPPED.read_text())
    cfg["triggers"] = [
        {"label": "box-0.05", "type": "region", "radius": 0.05, "shape": "box"},
        {"label": "ball-0.05", "type": "region", "radius": 0.05, "shape": "ball"},
        {"label": "default", "type": "region", "radius": 0.05},
        {
            "label": "any",
            "type": "any_of",
            "members": [{"type": "region", "radius": 0.1, "shape": "box"}],
        },
    ]
    cfg.pop("compare", None)
    path = tmp_path / "box.yaml"
    path.write_text(yaml.safe_dump(cfg))
    built = build_experiment(load_config(path))
    shapes = [getattr(t, "shape", None) for t in built.triggers]
    assert shapes == ["box", "ball", "ball", None]
    assert built.triggers[3].members[0].shape == "box"
    assert [t.params().get("shape") for t in built.triggers[:3]] == ["box", None, None]
    # the shipped file's triggers are balls, as before
    shipped = build_experiment(load_config(SHIPPED))
    assert [t.shape for t in shipped.triggers if isinstance(t, Region)] == ["ball"] * 3


@pytest.mark.parametrize("bad", ["cube", "Box", 3, None])
def test_bad_shape_is_rejected_naming_it(bad, tmp_path, capsys):
    if bad is None:  # in Python, shape=None is the default ball; a file must name one
        assert Region(0.05, shape=None).shape == "ball"
    else:
        with pytest.raises(ConfigError) as err:
            Region(0.05, shape=bad)
        assert err.value.key == "shape" and repr(bad) in str(err.value)
    with pytest.raises(ConfigError, match="shape"):
        make_trigger({"type": "region", "radius": 0.05, "shape": bad})
    path = tmp_path / "bad.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": "bad",
                "system": {"type": "single_integrator"},
                "triggers": [{"type": "region", "radius": 0.05, "shape": bad}],
            }
        )
    )
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "triggers[0].shape" in str(err.value) and repr(bad) in str(err.value)
    capsys.readouterr()
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().err.strip().splitlines()
    assert len(out) == 1 and "triggers[0].shape" in out[0] and repr(bad) in out[0]


@pytest.mark.parametrize(
    "code",
    [
        "import safefilter as sf; print(sf.Region(0.1, shape='box').shape)",
        "from safefilter.region import Region; print(Region(0.1, shape='box').shape)",
        "import safefilter.triggers as t; print(t.make_trigger("
        "{'type': 'region', 'radius': 0.1, 'shape': 'box'}).shape)",
    ],
)
def test_region_is_importable_first(code):
    """``sf.Region`` or ``safefilter.region`` as the first import (once a circular ImportError)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "box"


def test_second_positional_argument_is_the_label_as_for_every_trigger():
    """Region(r, label, max_interval) like the other triggers; shape is keyword-only."""
    reg = Region(0.05, "near", 0.5)
    assert (reg.label, reg.max_interval, reg.shape) == ("near", 0.5, "ball")
    assert sf.Periodic(0.1, "near").label == "near"  # the same convention
    for shape in ("box", "ball"):  # a shape where the label goes: said, not taken as a label
        with pytest.raises(ConfigError, match=f"shape={shape!r}"):
            Region(0.05, shape)
    assert Region(0.05, "box", shape="ball").label == "box"  # explicit: a label like any
