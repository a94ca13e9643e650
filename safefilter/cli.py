"""The ``safefilter`` command line.

``safefilter run CONFIG.yaml [--out DIR]``  run every trigger of the file and write results
``safefilter validate CONFIG.yaml``         check the file without running it
``safefilter list``                         built-in systems, triggers and QP solvers
``safefilter report RUN_DIR``               rebuild report.md / report.html from saved results
``safefilter bench [--quick] [--json FILE]`` benchmarks (ratios; see BENCHMARKS.md)

Bad input prints one line, ``error: <key path>: <what is wrong>``, and exits with 2.
"""

from __future__ import annotations

import signal
import sys


def _interrupted_early(signum, frame):  # Ctrl-C while this module is still importing
    sys.stderr.write("interrupted\n")
    raise SystemExit(130)


if __name__ != "__main__" and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
    signal.signal(signal.SIGINT, _interrupted_early)

import argparse  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from . import __version__  # noqa: E402
from .errors import SafeFilterError, SafeFilterWarning  # noqa: E402

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(EXIT_USAGE, f"error: {message}\n")


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def format_table(rows: list[list[Any]], header: list[str]) -> str:
    """A plain fixed-width table."""
    cells = [header] + [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _verdict(v: Any) -> str:
    """A three-valued verdict: ``yes``, ``NO``, or ``unknown`` (the run ended early)."""
    return "yes" if v is True else ("NO" if v is False else "unknown")


def _bound(r: dict[str, Any]) -> Any:
    """The MIET bound, starred where the run's audit found its hypotheses violated."""
    b = r.get("miet_bound")
    held = (
        (r.get("assumptions") or {}).get("held") if isinstance(r.get("assumptions"), dict) else None
    )
    sampled = r.get("sampled_data") if isinstance(r.get("sampled_data"), dict) else None
    if b is not None and (held is False or (sampled and sampled.get("admissible") is False)):
        return f"{_fmt(b)}*"
    return b


def runs_table(data: dict[str, Any]) -> str:
    """The summary table of a results.json.

    ``safe``: ``yes`` (the horizon was covered with h >= 0 on the continuous trajectory),
    ``NO`` (h < 0 was reached) or ``unknown`` (the run ended early first). A MIET bound with
    ``*`` is not guaranteed for that run: the audit found the theorem's hypotheses violated
    (``assumptions.first_violation`` in results.json says where).
    """
    rows = []
    starred = []
    for r in data["runs"]:
        ie = r.get("interevent") or {}
        bound = _bound(r)
        if isinstance(bound, str):
            fv = (r.get("assumptions") or {}).get("first_violation") or {}
            starred.append(
                f"* {r['label']}: the MIET bound is not guaranteed here"
                + (f" ({fv.get('what')} at t = {_fmt(fv.get('t'))})" if fv.get("what") else "")
            )
        rows.append(
            [
                r["label"],
                r.get("type"),
                r["status"],
                r["solves"],
                ie.get("min"),
                ie.get("mean"),
                bound,
                r.get("h_min"),
                _verdict(r.get("safe")),
                r.get("hold_error"),
            ]
        )
    header = [
        "trigger",
        "type",
        "status",
        "solves",
        "min dt",
        "mean dt",
        "MIET bound",
        "h_min",
        "safe",
        "hold err",
    ]
    table = format_table(rows, header)
    return table + ("\n" + "\n".join(starred) if starred else "")


def comparison_table(data: dict[str, Any]) -> str | None:
    comp = data.get("comparison")
    if not comp:
        return None
    rows = []
    for c in comp:
        g = c.get("periodic_guaranteed") or {}
        t = c.get("periodic_tuned") or {}
        rows.append(
            [
                c["label"],
                c["solves"],
                g.get("period"),
                g.get("solves"),
                c.get("ratio_guaranteed"),
                t.get("period"),
                t.get("solves"),
                c.get("ratio_tuned"),
            ]
        )
    header = ["trigger", "solves", "T guar.", "solves", "ratio", "T tuned", "solves", "ratio"]
    return format_table(rows, header)


def _progress(enabled: bool):
    if not enabled:
        return None

    def show(done: int, total: int, label: str) -> None:
        width = 28
        filled = int(width * done / max(total, 1))
        bar = "#" * filled + "." * (width - filled)
        sys.stderr.write(f"\r[{bar}] {done}/{total} {label[:30]:<30}")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def cmd_run(args: argparse.Namespace) -> int:
    from .experiment.config import load_config
    from .experiment.runner import default_output, run_experiment

    cfg = load_config(args.config)
    out = Path(args.out) if args.out else default_output(cfg)
    show = _progress(sys.stderr.isatty() and not args.quiet)
    if cfg.sweep is not None:
        from .experiment.sweep import run_sweep

        args._sweep = True
        data = run_sweep(
            cfg,
            out,
            executor=args.executor or "process",
            workers=args.workers,
            scheduler=args.scheduler,
            progress=show,
        )
    else:
        data = run_experiment(cfg, out, progress=show)
    # files first, printing last: a closed stdout (| head) must not lose the report
    if not args.no_report:
        try:
            from .experiment.report import write_report
        except ImportError:
            write_report = None
        if write_report is not None:
            write_report(out)
    if not args.quiet:
        if "runs" in data and data["runs"]:
            print(runs_table(data))
        comp = comparison_table(data)
        if comp:
            print("\nagainst periodic resampling:")
            print(comp)
        if data.get("summary_table"):
            print(data["summary_table"])
    print(f"results: {out / 'results.json'}")
    bad = [r for r in data.get("runs", []) if r["status"] != "completed"]
    for r in bad:
        print(f"note: {r['label']} ended with status {r['status']}: {r['message']}")
    failed = data.get("failed_cases") or []
    if failed:
        # the finished cases are saved; rerunning the same command recomputes only these
        print(
            f"error: {len(failed)} sweep case(s) failed (first: case {failed[0].get('case')}: "
            f"{_one_line(str(failed[0].get('error')))}); rerun the same command to retry them",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return EXIT_OK


def cmd_validate(args: argparse.Namespace) -> int:
    from .experiment.build import build_experiment
    from .experiment.config import load_config

    cfg = load_config(args.config)
    sweep_note = None
    if cfg.sweep is not None:  # check every case (swept x0 and values), show the first one
        from .experiment.config import parse_config
        from .experiment.sweep import sweep_cases

        combos, cases, info = sweep_cases(cfg)
        built = build_experiment(parse_config(combos[0]))
        sweep_note = f"  sweep: {info['cases']} case(s); constants of the first case below"
    else:
        built = build_experiment(cfg)
    ctx = built.context
    print(
        f"{args.config}: ok ({cfg.name}: {built.system.nstates} states, {built.system.ninputs} inputs, "
        f"{len(built.barriers)} barrier(s), {len(built.triggers)} trigger(s))"
    )
    if sweep_note:
        print(sweep_note)
    for trig in built.triggers:
        bound = trig.miet(ctx)
        print(f"  {trig.label}: {trig.kind}, MIET bound {_fmt(bound)}")
    return EXIT_OK


def cmd_list(args: argparse.Namespace) -> int:
    from .qp import available_solvers
    from .scenario import describe_systems
    from .triggers import TRIGGER_TYPES

    print("built-in systems:")
    for name, desc in describe_systems().items():
        print(f"  {name:<26} {desc}")
    print("triggers:")
    for name, cls in TRIGGER_TYPES.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        print(f"  {name:<26} {doc}")
    print("QP solvers:")
    for name in available_solvers():
        print(f"  {name}")
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from .experiment.report import write_report

    paths = write_report(Path(args.run_dir))
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import format_summary, run_benchmarks, write_json

    data = run_benchmarks(
        quick=args.quick,
        sections=args.section,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print(format_summary(data))
    if args.json:
        write_json(data, args.json)
        print(f"figures: {args.json}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="safefilter",
        description="Event-triggered safety filters: run and compare trigger laws.",
    )
    p.add_argument("--version", action="version", version=f"safefilter {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    r = sub.add_parser("run", help="run an experiment file")
    r.add_argument("config")
    r.add_argument("--out", help="run folder (default: the file's output, or runs/<name>)")
    r.add_argument(
        "--executor", choices=["serial", "process", "dask"], help="for sweeps (default: process)"
    )
    r.add_argument("--workers", type=int, default=None, help="worker processes for sweeps")
    r.add_argument(
        "--scheduler", default=None, help="dask scheduler address (default: a local cluster)"
    )
    r.add_argument("--quiet", "-q", action="store_true", help="print only the results path")
    r.add_argument(
        "--no-report", action="store_true", help="skip report.md / report.html and figures"
    )
    r.set_defaults(func=cmd_run)
    v = sub.add_parser("validate", help="check an experiment file without running it")
    v.add_argument("config")
    v.set_defaults(func=cmd_validate)
    ls = sub.add_parser("list", help="built-in systems, triggers and QP solvers")
    ls.set_defaults(func=cmd_list)
    rep = sub.add_parser("report", help="rebuild the report of a run folder from its saved results")
    rep.add_argument("run_dir")
    rep.set_defaults(func=cmd_report)
    be = sub.add_parser("bench", help="benchmark QP backends, the simulator, memory and sweeps")
    be.add_argument("--quick", action="store_true", help="a fast smoke run (fewer repetitions)")
    be.add_argument("--json", metavar="FILE", help="write the figures to FILE")
    be.add_argument(
        "--section",
        action="append",
        choices=["qp", "sim", "memory", "sweep", "scaling"],
        help="run only this section (repeatable; default: all)",
    )
    be.set_defaults(func=cmd_bench)
    return p


def _interrupted(args: argparse.Namespace | None) -> int:
    """The one line printed on Ctrl-C; what is kept depends on the command."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not print a traceback
    command = getattr(args, "command", None)
    if command == "run" and getattr(args, "_sweep", False):
        text = "interrupted: finished sweep cases are kept; rerun the same command to resume"
    elif command == "run":
        text = (
            "interrupted: finished trigger runs are kept; rerun the same command to resume "
            "(results.json is written when every run is done)"
        )
    else:
        text = "interrupted"
    try:
        print(text, file=sys.stderr)
    except (OSError, ValueError):
        pass
    return EXIT_INTERRUPTED


def _quiet_stdout() -> None:
    """After a broken pipe: send what is left of stdout nowhere (no second error at exit)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status.

    Every path ends with one of the documented exit codes: 0 done, 1 failed sweep
    cases or an operating-system error, 2 bad input (one ``error:`` line), 130
    interrupted (one line). A closed stdout (``safefilter list | head -2``) ends the
    command quietly with 0.
    """
    args: argparse.Namespace | None = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_USAGE
        if not _import_heavy(args.command):
            print("interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        if getattr(args, "workers", None) is not None and args.workers < 1:
            print(
                f"error: --workers: must be a positive integer, got {args.workers}",
                file=sys.stderr,
            )
            return EXIT_USAGE
        return _dispatch(args)
    except KeyboardInterrupt:
        return _interrupted(args)
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK


#: the extension modules a command needs, imported up front (see _import_heavy)
_HEAVY = ("numpy", "scipy.integrate", "scipy.optimize", "pydantic", "yaml", "sympy")


def _import_heavy(command: str) -> bool:
    """Import the compiled dependencies with Ctrl-C deferred; False when one came.

    A KeyboardInterrupt raised inside the import of an extension module (pydantic-core,
    numpy) can abort the interpreter with a native panic instead of an exception; so the
    signal is only recorded while they load, and acted on (one line, exit 130) after.
    """
    pending: list[int] = []

    def defer(signum, frame):
        pending.append(signum)

    previous = signal.signal(signal.SIGINT, defer)
    try:
        if command in ("run", "validate", "report", "bench", "list"):
            import importlib

            for name in _HEAVY:
                importlib.import_module(name)
    finally:
        if previous is _interrupted_early or previous is None:
            previous = signal.default_int_handler  # KeyboardInterrupt from here on
        signal.signal(signal.SIGINT, previous)
    return not pending


def _dispatch(args: argparse.Namespace) -> int:
    saved_format = warnings.formatwarning
    with warnings.catch_warnings():
        if getattr(args, "quiet", False):
            warnings.simplefilter("ignore", SafeFilterWarning)
        warnings.formatwarning = lambda msg, cat, *a, **k: f"warning: {_one_line(str(msg))}\n"
        try:
            return args.func(args)
        except SafeFilterError as exc:
            print(f"error: {_one_line(str(exc))}", file=sys.stderr)
            return EXIT_USAGE
        except (KeyboardInterrupt, BrokenPipeError):
            raise
        except (OSError, MemoryError, RecursionError) as exc:
            print(f"error: {type(exc).__name__}: {_one_line(str(exc))}", file=sys.stderr)
            return EXIT_FAILED
        finally:
            warnings.formatwarning = saved_format


def _one_line(text: str) -> str:
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
