"""Regenerate the reports of the shipped configs shown on the documentation site.

    python docs/reports/build_reports.py            # every config below
    python docs/reports/build_reports.py acc        # one

Runs ``safefilter run configs/<name>.yaml`` in a temporary folder and copies its
``report.md`` and ``figures/`` to ``docs/reports/<name>/`` (results and trajectories are
not kept). About 30 s for all five. The paper's report (``docs/paper/``) is made by
``experiments/reproduce_paper.py --out docs/paper`` instead.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = [
    "acc",
    "unicycle",
    "double_integrator",
    "inverted_pendulum",
    "single_integrator_obstacles",
]


def build(name: str) -> Path:
    dest = ROOT / "docs" / "reports" / name
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "safefilter.cli",
            "run",
            str(ROOT / "configs" / f"{name}.yaml"),
        ]
        subprocess.run([*cmd, "--out", name], cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        run = Path(tmp) / name
        shutil.rmtree(dest, ignore_errors=True)
        (dest / "figures").mkdir(parents=True)
        shutil.copy2(run / "report.md", dest / "report.md")
        for png in sorted((run / "figures").glob("*.png")):
            shutil.copy2(png, dest / "figures" / png.name)
    return dest


if __name__ == "__main__":
    for name in sys.argv[1:] or CONFIGS:
        print(build(name))
