"""Reproduce Figures 1 and 2 of Taylor, Ong, Cortes, Ames (2021) and the comparison report.

Runs ``configs/paper_counterexample.yaml`` (the counterexample of Lemma 1, naive trigger
against the superset trigger of Corollary 1, plus periodic resampling at the superset
trigger's MIET bound) through the library API, with the periodic comparison switched on
(guaranteed period = MIET bound, tuned period by bisection), then writes the report:

    OUT/results.json, OUT/trajectories/*.npz
    OUT/report.md, OUT/report.html            the comparison report
    OUT/figures/fig1_events.png               the paper's Fig. 1
    OUT/figures/fig2_phase_h_interevent.png   the paper's Fig. 2 (all interevent times)
    OUT/figures/paper_fig2_first999.png       Fig. 2 with the first 999 interevent times,
                                              as in the paper

Usage (from the repository root)::

    python experiments/reproduce_paper.py [--out DIR] [--config FILE] [--no-compare]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from safefilter.experiment.config import load_config_mapping, parse_config
from safefilter.experiment.figures import load_results, load_trajectories, plot_figure2
from safefilter.experiment.report import write_report
from safefilter.experiment.runner import run_experiment

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "configs" / "paper_counterexample.yaml"
DEFAULT_OUT = ROOT / "experiments" / "output" / "paper"

#: The periodic comparison added when the file has none: guaranteed period (the MIET
#: bound) and the tuned period, bisected on [1 ms, 2 s] to 2 %.
COMPARE = {"periodic": {"guaranteed": True, "tuned": {"low": 0.001, "high": 2.0, "rtol": 0.02}}}


def main(argv: list[str] | None = None) -> int:
    """Run the paper's experiment and write its report; returns the exit code."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"run folder ({DEFAULT_OUT})")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="experiment file")
    p.add_argument(
        "--no-compare", action="store_true", help="skip the periodic comparison (faster)"
    )
    p.add_argument(
        "--first", type=int, default=999, help="interevent times in the paper-style Fig. 2"
    )
    args = p.parse_args(argv)

    data = load_config_mapping(args.config)
    if not args.no_compare and data.get("compare") is None:
        data["compare"] = COMPARE
    data.pop("output", None)
    cfg = parse_config(data, source=str(args.config))

    t0 = time.perf_counter()
    print(f"running {args.config.name} into {args.out} ...", flush=True)
    results = run_experiment(cfg, args.out)
    print(f"  simulated in {time.perf_counter() - t0:.1f} s")
    paths = write_report(args.out)

    # the paper's Fig. 2 shows the first 999 interevent times of each trigger
    saved = load_results(args.out)
    fig, _ = plot_figure2(saved, load_trajectories(args.out, saved), first=args.first)
    extra = args.out / "figures" / f"paper_fig2_first{args.first}.png"
    fig.savefig(extra, dpi=150)
    paths.insert(len(paths) - 2, extra)

    print()
    header = f"{'trigger':<16}{'status':<12}{'solves':>8}{'min dt [s]':>13}{'MIET [s]':>11}"
    print(header + f"{'h_min':>11}  safe")
    for r in results["runs"]:
        ie = r.get("interevent") or {}
        mb = r.get("miet_bound")
        print(
            f"{r['label']:<16}{r['status']:<12}{r['solves']:>8}"
            f"{ie.get('min', float('nan')):>13.3e}"
            f"{(mb if isinstance(mb, float) else float('nan')):>11.3e}"
            f"{r['h_min']:>11.3e}  {'yes' if r['safe'] else 'NO'}"
        )
    for c in results.get("comparison") or []:
        g, t = c.get("periodic_guaranteed"), c.get("periodic_tuned")
        line = f"{c['label']}: {c['solves']} solves"
        if g:
            line += f"; periodic at the MIET bound {g['period']:.4g} s: {g['solves']} solves"
            line += f" (ratio {c['ratio_guaranteed']:.3g})"
        if t and t.get("period"):
            line += f"; tuned periodic {t['period']:.4g} s: {t['solves']} solves"
            line += f" (ratio {c['ratio_tuned']:.3g}, this scenario only)"
        print(line)
    print()
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
