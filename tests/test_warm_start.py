"""The expressions' disk cache (issue 12, item 3): a warm build is the cold build, no sympy.

:mod:`safefilter.exprcache` keeps what is printed from the expression trees (lambdified
sources, ``python_lines``, tree digests) under ``SAFEFILTER_CACHE_DIR/expr``. Checked here:
a build read from the cache equals the cold build field by field and value by value; a
changed text, constant, name or version misses it; a corrupt, truncated or tampered file
is ignored with a warning and rebuilt, and never runs code; a warm build in a fresh
process does not import sympy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "paper_superset_b_sweep.yaml"

TEXTS = [
    "sin(x1)*x2**2 + atan2(x1, x2) - cos(x2)/(1 + x1**2)",
    "min(x1, x2) + max(x1, 0.5) + abs(x2) + sign(x1)",
    "sqrt(x1**2 + 1) + exp(-x2) + log(2 + x1**2) + pi + e + tanh(x1)",
    "x1**3 - 2.5*x2**5 + asin(x1/10) + acos(x2/10) + atan(x1) + sinh(x2/3) + cosh(x1/4)",
]
NAMES = ["x1", "x2"]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache directory, and this process's memos of warm objects cleared."""
    monkeypatch.setenv("SAFEFILTER_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("SAFEFILTER_EXPR_CACHE", raising=False)
    forget()
    yield tmp_path / "expr"
    forget()


def forget() -> None:
    """Drop this process's warm objects and lines (the next build reads the disk)."""
    from safefilter import expressions as ex

    for memo in ("_WARM", "_LINES"):
        getattr(ex, memo, {}).clear()
    try:
        from safefilter import exprcache
    except ImportError:  # (an older tree: the tests then fail on what they check)
        return
    exprcache.salt.cache_clear()


def files(root: Path) -> list[Path]:
    return sorted(root.rglob("*.json")) if root.exists() else []


def is_warm(obj) -> bool:
    return obj._value._sources is not None


def build_all():
    from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression

    h = ScalarExpression(" + ".join(f"({t})" for t in TEXTS[:3]), NAMES)
    v = VectorExpression(TEXTS + ["0", 1, 2.5], NAMES)
    g = MatrixExpression([["x1", "0"], ["1", "cos(x2)"]], NAMES)
    return h, v, g


POINTS = np.random.default_rng(3).normal(size=(50, 2))
POINTS[0] = [0.0, 0.0]  # (sign, atan2(0, 0) through numpy's fallback)


def values(h, v, g) -> bytes:
    parts = [h.batch(POINTS), h.gradient_batch(POINTS), v.batch(POINTS), g.batch(POINTS)]
    with np.errstate(all="ignore"):
        for x in POINTS[:12]:
            parts += [np.array([h(x)]), h.gradient(x), v(x), g(x)]
    return b"".join(np.ascontiguousarray(p, dtype=float).tobytes() for p in parts)


def test_a_warm_build_equals_the_cold_build_field_by_field(cache):
    from safefilter.expressions import python_lines

    cold = build_all()
    assert not any(is_warm(o) for o in cold)
    assert len(files(cache)) == 3
    forget()
    warm = build_all()
    assert all(is_warm(o) for o in warm)
    ch, cv, cg = cold
    wh, wv, wg = warm
    # the numbers, bit for bit
    assert values(*cold) == values(*warm)
    # the functions: the same source text, the same objects bound to its globals
    for c, w in ((ch._value, wh._value), (ch._gradient, wh._gradient), (cv._value, wv._value)):
        for attr in ("_np", "_math"):
            fc, fw = getattr(c, attr), getattr(w, attr)
            assert fc.__code__.co_code == fw.__code__.co_code
            assert fc.__code__.co_consts == fw.__code__.co_consts
            for name in fc.__code__.co_names:
                assert fw.__globals__[name] is (
                    fc.__globals__[name] if name in fc.__globals__ else __builtins__[name]
                )
        assert (c._const is None) == (w._const is None)
    # the references, and the trees built from them on demand
    for rc, rw in zip(
        (ch.ref, *ch.gradient_refs, *cv.refs, *(r for row in cg.refs for r in row)),
        (wh.ref, *wh.gradient_refs, *wv.refs, *(r for row in wg.refs for r in row)),
        strict=True,
    ):
        assert (rc.id, rc.zero, rc.one) == (rw.id, rw.zero, rw.one)
    assert wh.free_names == ch.free_names == ("x1", "x2")
    assert wh.expr == ch.expr and wh.gradient_exprs == ch.gradient_exprs
    assert wv.exprs == cv.exprs and wg.exprs == cg.exprs and wh.symbols == ch.symbols
    assert [wv.refs[k].zero for k in range(7)] == [False] * 4 + [True, False, False]
    assert wv.refs[5].one and wg.refs[1][0].one and wg.refs[0][1].zero
    # the generated lines: from the cache (refs) equal to those printed from the trees
    args, outs = ["y0", "y1"], [f"o{i}" for i in range(wv.size)]
    from_trees = python_lines(cv.exprs, cv.symbols, args, outs, prefix="_q")
    assert python_lines(cv.refs, NAMES, args, outs, prefix="_q") == from_trees
    forget()
    assert python_lines(wv.refs, NAMES, args, outs, prefix="_q") == from_trees
    # (attributes the rest of the library reads)
    for c, w in zip(cold, warm, strict=True):
        assert (c.names, c.n, repr(c)) == (w.names, w.n, repr(w))
    assert (cv.texts, cv.size, cg.shape, cg.texts) == (wv.texts, wv.size, wg.shape, wg.texts)


def test_the_fast_path_kernels_are_the_same_source(cache):
    from safefilter.codegen import _kernels, float_function, qp_rows
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config

    def make():
        built = build_experiment(load_config(CONFIG))
        trig = built.triggers[0]
        mon = trig.monitor(built.context)
        gen = _kernels(built.system, mon, built.barriers)
        nominal = built.controller.nominal.source
        fn = float_function(nominal.refs, nominal.names)
        rows = qp_rows(built.system, built.barriers, [built.issf.alpha], 0.0)
        return gen.source, fn(0.3, -0.2), rows.source, rows(0.3, -0.2)

    cold = make()
    n = len(files(cache))
    forget()
    warm = make()
    assert cold == warm and n == len(files(cache)) and n >= 6


@pytest.mark.parametrize(
    "change",
    ["text", "constant", "names", "version", "off"],
)
def test_a_changed_input_misses_the_cache(cache, monkeypatch, change):
    import safefilter
    from safefilter import exprcache
    from safefilter.expressions import ScalarExpression

    first = ScalarExpression("1 - x1**2 - x2**2", NAMES)
    assert not is_warm(first) and len(files(cache)) == 1
    forget()
    text, names = "1 - x1**2 - x2**2", NAMES
    if change == "text":
        text = "1 - x1**2 - x2**3"
    elif change == "constant":
        text = "1.5 - x1**2 - x2**2"
    elif change == "names":
        names = ["x2", "x1"]
    elif change == "version":
        monkeypatch.setattr(safefilter, "__version__", safefilter.__version__ + ".post1")
        exprcache.salt.cache_clear()
    else:
        monkeypatch.setenv("SAFEFILTER_EXPR_CACHE", "0")
    again = ScalarExpression(text, names)
    assert not is_warm(again)
    assert len(files(cache)) == (1 if change == "off" else 2)
    if change == "names":  # (the same text over swapped states: its own values)
        assert again(np.array([0.5, 0.1])) == first(np.array([0.1, 0.5]))
    # the unchanged one is still read from the cache
    monkeypatch.delenv("SAFEFILTER_EXPR_CACHE", raising=False)
    monkeypatch.setattr(safefilter, "__version__", safefilter.__version__.removesuffix(".post1"))
    exprcache.salt.cache_clear()
    forget()
    assert is_warm(ScalarExpression("1 - x1**2 - x2**2", NAMES))


def _one_entry(cache: Path) -> tuple[Path, dict]:
    (path,) = files(cache)
    return path, json.loads(path.read_text())


def _tamper(data: dict, how: str) -> str | None:
    fn = data["value"]["math"]
    if how == "truncated":
        return None
    if how == "attribute":
        fn["src"] = fn["src"].replace("return (", "return (_sfx0.__class__, ")
    elif how == "import":
        fn["src"] = "import os\n" + fn["src"]
    elif how == "call":
        fn["src"] = fn["src"].replace("return (", "return (open('x'), ")
    elif how == "binding":
        fn["names"]["sin"] = ["os", "system"]
    elif how == "builtin":
        fn["names"]["sin"] = ["builtins", "eval"]
    elif how == "string":
        fn["src"] = fn["src"].replace("return (", "return ('rm -rf', ")
    elif how == "key":
        data["key"] = "0" * 64
    elif how == "refs":
        data["refs"][0] = ["zz", True]
    elif how == "const":
        data["value"]["const"] = ["1"]
    elif how == "format":
        data["format"] = 999
    return json.dumps(data)


@pytest.mark.parametrize(
    "how",
    [
        "truncated",
        "attribute",
        "import",
        "call",
        "binding",
        "builtin",
        "string",
        "key",
        "refs",
        "const",
        "format",
    ],
)
def test_a_corrupt_or_tampered_file_is_ignored_with_a_warning_and_rebuilt(cache, how):
    from safefilter.errors import SafeFilterWarning
    from safefilter.expressions import ScalarExpression

    text = "sin(x1) - x2**2"
    cold = ScalarExpression(text, NAMES)
    expected = values(cold, cold, cold)
    path, data = _one_entry(cache)
    good = path.read_text()
    tampered = _tamper(data, how)
    path.write_text(good[: len(good) // 2] if tampered is None else tampered)
    forget()
    with pytest.warns(SafeFilterWarning, match="ignoring the expression cache file"):
        again = ScalarExpression(text, NAMES)
    assert not is_warm(again)
    assert values(again, again, again) == expected
    # rewritten: the next build reads it, quietly
    assert json.loads(path.read_text()) == json.loads(good)
    forget()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert is_warm(ScalarExpression(text, NAMES))


def test_tampered_lines_are_refused(cache):
    from safefilter.errors import SafeFilterWarning
    from safefilter.expressions import ScalarExpression, python_lines

    h = ScalarExpression("sin(x1) - x2**2", NAMES)
    lines = python_lines([h.ref, *h.gradient_refs], NAMES, ["a", "b"], ["o", "p", "q"])
    (path,) = [p for p in files(cache) if json.loads(p.read_text())["kind"] == "lines"]
    good = json.loads(path.read_text())
    for bad in (
        ["o = __import__('os')", "p = 1.0", "q = 2.0"],
        [*good["lines"][:-1], "q = a.real"],
        [*good["lines"][:-1], "q = open"],
        ["zz = 1.0", *good["lines"]],
        [*good["lines"][:-1], "q = 1.0\nimport os"],
    ):
        path.write_text(json.dumps({**good, "lines": bad}))
        forget()
        with pytest.warns(SafeFilterWarning, match="ignoring the expression cache file"):
            got = python_lines([h.ref, *h.gradient_refs], NAMES, ["a", "b"], ["o", "p", "q"])
        assert got == lines


WARM_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config
    from safefilter.experiment.execute import run_trigger
    built = build_experiment(load_config(sys.argv[1]))
    for trig in built.triggers:
        res, rec = run_trigger(built, trig, with_hold_error=False)
        rec = {k: v for k, v in rec.items() if "time_s" not in k}
        print(json.dumps(rec, sort_keys=True, default=repr))
    print("sympy" in sys.modules)
    """
)


def _env(cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["SAFEFILTER_CACHE_DIR"] = str(cache.parent)
    env.pop("SAFEFILTER_EXPR_CACHE", None)
    import safefilter  # (the tree under test, wherever it is imported from)

    tree = str(Path(safefilter.__file__).resolve().parents[1])
    env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_a_warm_build_and_simulation_does_not_import_sympy(cache):
    run = [sys.executable, "-c", WARM_SCRIPT, str(CONFIG)]
    first = subprocess.run(run, capture_output=True, text=True, env=_env(cache), timeout=300)
    assert first.returncode == 0, first.stderr
    second = subprocess.run(run, capture_output=True, text=True, env=_env(cache), timeout=300)
    assert second.returncode == 0, second.stderr
    *runs_cold, sympy_cold = first.stdout.splitlines()
    *runs_warm, sympy_warm = second.stdout.splitlines()
    assert sympy_cold == "True" and sympy_warm == "False"
    assert runs_cold == runs_warm and len(runs_warm) == 2


def test_a_warm_validate_does_not_import_sympy(cache):
    code = "import sys; from safefilter.cli import main; r = main(); print('sympy' in sys.modules)"
    run = [sys.executable, "-c", code, "validate", str(CONFIG)]
    outs = []
    for _ in range(2):
        out = subprocess.run(run, capture_output=True, text=True, env=_env(cache), timeout=300)
        assert out.returncode == 0, out.stderr
        outs.append(out.stdout.splitlines())
    assert outs[0][-1] == "True" and outs[1][-1] == "False"
    assert outs[0][:-1] == outs[1][:-1]


def _strip(obj):
    """results.json without what differs between any two runs (ids, times, executor)."""
    if isinstance(obj, dict):
        return {
            k: _strip(v)
            for k, v in obj.items()
            if "time" not in k and k not in ("run_id", "started", "finished", "execution")
        }
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def test_a_warm_sweep_from_the_command_line_does_not_import_sympy(cache, tmp_path):
    code = "import sys; from safefilter.cli import main; r = main(); print('sympy' in sys.modules)"
    outs = []
    for k in range(2):
        out_dir = tmp_path / f"out{k}"
        run = [sys.executable, "-c", code, "run", str(CONFIG), "--out", str(out_dir), "-q"]
        run += ["--no-report", "--executor", "serial"]  # (every case in this process)
        out = subprocess.run(run, capture_output=True, text=True, env=_env(cache), timeout=600)
        assert out.returncode == 0, out.stderr
        outs.append(out.stdout.splitlines()[-1])
    a = _strip(json.loads((tmp_path / "out0" / "results.json").read_text()))
    b = _strip(json.loads((tmp_path / "out1" / "results.json").read_text()))
    assert a == b
    assert outs == ["True", "False"]


def _snapshot(path: Path) -> tuple[list, list[bool]]:
    """What a build of a shipped file computes from its expressions, as comparable data,
    and which of its expression objects were read from the cache."""
    from safefilter.codegen import _kernels, controller_lines
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config
    from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression

    built = build_experiment(load_config(path))
    out: list = []
    warm: list[bool] = []
    X = np.random.default_rng(11).uniform(-0.9, 0.9, size=(20, built.system.nstates))
    for obj in (built.system.f, built.system.g, *(b.h for b in built.barriers)):
        if isinstance(obj, (VectorExpression, MatrixExpression, ScalarExpression)):
            warm.append(is_warm(obj))
            with np.errstate(all="ignore"):
                out.append(np.asarray(obj.batch(X)).tobytes())
                if isinstance(obj, ScalarExpression):
                    out.append(obj.gradient_batch(X).tobytes())
    for trig in built.triggers:
        try:
            mon = trig.monitor(built.context)
        except Exception as exc:  # noqa: BLE001 - (the same in both builds)
            out.append(repr(exc))
            continue
        gen = _kernels(built.system, mon, built.barriers)
        out.append(None if gen is None else gen.source)
        if gen is not None:
            out.append(controller_lines(built.controller, gen))
    return out, warm


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_every_shipped_file_builds_warm_as_cold(cache, name):
    cold, cold_warm = _snapshot(ROOT / "configs" / name)
    assert files(cache) and cold_warm and not any(cold_warm)
    forget()
    warm, warm_warm = _snapshot(ROOT / "configs" / name)
    assert warm == cold
    # the system's own expressions come from the cache (a high-order barrier's are built
    # from sympy trees, from_sympy: not cached)
    assert warm_warm[:2] == [True, True] and len(warm_warm) == len(cold_warm)
