"""Start-up imports of a run (issue 12, item 3): loading less changes no float.

lambdify's numpy functions get their globals from sympy's ``from numpy import *``, which
with numpy 2 imports ``numpy.f2py``, ``numpy.testing``, ``numpy.ma`` and more (45-130 ms
of a command's start-up); :func:`safefilter.expressions._numpy_namespace` binds the same
names to the same objects without them.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from safefilter import expressions as ex
    if sys.argv[1] == "sympy":  # sympy makes its namespace its own way
        ex._numpy_namespace = lambda: None
    texts = ["sin(x1)*x2**2 + atan2(x1, x2) - cos(x2)/(1 + x1**2)",
             "min(x1, x2) + max(x1, 0.5) + abs(x2) + sign(x1)",
             "sqrt(x1**2 + 1) + exp(-x2) + log(2 + x1**2) + pi + e + tanh(x1)",
             "x1**3 - 2.5*x2**5 + asin(x1/10) + acos(x2/10) + atan(x1) + sinh(x2/3)"]
    v = ex.VectorExpression(texts, ["x1", "x2"])
    h = ex.ScalarExpression(texts[0] + " + " + texts[2], ["x1", "x2"])
    X = np.random.default_rng(7).normal(size=(64, 2))
    X[0] = [0.0, 0.0]
    parts = [v.batch(X), h.batch(X), h.gradient_batch(X), v.jacobian(X[3]), h.gradient(X[5])]
    lazy = [m for m in ("numpy.f2py", "numpy.testing", "numpy.ma") if m in sys.modules]
    print(",".join(lazy))
    print(b"".join(np.ascontiguousarray(p).tobytes() for p in parts).hex())
    """
)


def _run(mode: str) -> tuple[str, bytes]:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr
    lazy, values = out.stdout.splitlines()
    return lazy, bytes.fromhex(values)


def test_numpy_functions_give_the_floats_of_sympys_own_namespace():
    lazy_ours, ours = _run("ours")
    lazy_sympy, theirs = _run("sympy")
    assert len(ours) > 1000 and ours == theirs
    assert lazy_ours == ""  # none of them imported
    assert lazy_sympy == "numpy.f2py,numpy.testing,numpy.ma"  # what the star import costs


def test_lambdify_namespace_is_the_star_imports_objects():
    from safefilter import expressions as ex

    ex.VectorExpression(["sin(x1) + x2"], ["x1", "x2"]).batch(np.zeros((2, 2)))
    lam = importlib.import_module("sympy.utilities.lambdify")
    ns, default, translations, _ = lam.MODULES["numpy"]
    ref = dict(default)
    exec("import numpy; from numpy import *; from numpy.linalg import *", {}, ref)  # noqa: S102
    for name, target in translations.items():
        ref[name] = ref[target]
    ref.setdefault("Abs", abs)
    assert set(ns) <= set(ref)
    assert all(ns[k] is ref[k] for k in ns)
    # what is left out is only submodules (not loaded when the namespace was made)
    assert all(isinstance(ref[k], types.ModuleType) for k in set(ref) - set(ns))


def test_validate_does_not_import_numpy_ma():
    """``safefilter validate`` of a file with an asymmetric beta (the trigger's check that
    beta dominates alpha) loads no numpy.ma (np.unique does: ~20 ms of start-up)."""
    script = textwrap.dedent(
        """
        import sys
        from safefilter.cli import main
        try:
            main(["validate", sys.argv[1]])
        except SystemExit as exc:
            assert not exc.code, exc.code
        print("numpy.ma" in sys.modules)
        """
    )
    cfg = ROOT / "configs" / "paper_asymmetric_beta.yaml"
    out = subprocess.run(
        [sys.executable, "-c", script, str(cfg)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
