"""Start-up cost of a run: what a sweep imports (issue 12, item 3).

A short sweep is dominated by its imports (each worker of a spawned pool, and the
command itself, pays them), so the simulator must not pull in ``scipy.integrate``
(~0.35 s) for the few constants it takes from it.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_dormand_prince_tableau_is_scipys_bit_for_bit():
    from scipy.integrate import RK45

    from safefilter import codegen

    for name in ("C", "A", "B", "E", "P"):
        ours, theirs = getattr(codegen, name), getattr(RK45, name)
        assert ours.dtype == theirs.dtype and ours.shape == theirs.shape, name
        assert ours.tobytes() == theirs.tobytes(), name
    assert codegen.NSTAGES == RK45.n_stages
    assert np.array_equal(codegen.C, RK45.C)


def test_a_sweep_from_the_command_line_does_not_import_scipy_integrate(tmp_path: Path):
    script = textwrap.dedent(
        f"""
        import sys
        from safefilter.cli import main
        rc = main(["run", {str(ROOT / "configs" / "paper_superset_b_sweep.yaml")!r},
                   "--executor", "serial", "--out", {str(tmp_path / "o")!r},
                   "--no-report", "-q"])
        assert rc == 0, rc
        print(sorted(m for m in sys.modules if m.startswith("scipy.integrate")))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"
