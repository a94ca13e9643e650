"""The ``safefilter`` command line.

``safefilter run CONFIG.yaml [--out DIR]``  run every trigger of the file and write results
``safefilter validate CONFIG.yaml``         check the file without running it
``safefilter list [SYSTEM]``                built-in systems, triggers and QP solvers; or one
                                            built-in's parameters, defaults and constants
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
import os  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from . import __version__  # noqa: E402
from .errors import SafeFilterError, SafeFilterWarning  # noqa: E402
from .experiment.tables import (  # noqa: E402, F401  (re-exported: cli.format_table, ...)
    HOLD_ERROR_NOTE,
    _bound,
    _fmt,
    _verdict,
    comparison_table,
    format_table,
    pareto_summary,
    resume_note,
    runs_table,
)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(EXIT_USAGE, f"error: {message}\n")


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
    helper = None
    if not args.no_report and args.executor in (None, "process"):
        # a sweep on process workers: a helper forked now, before the heavy imports,
        # imports and warms up matplotlib on the idle core and writes the report later
        from .experiment.reporter import ReportHelper

        helper = ReportHelper.start()
    try:
        return _run(args, helper)
    finally:
        if helper is not None:
            helper.close()


def _run(args: argparse.Namespace, helper: Any) -> int:
    from .experiment.config import load_config
    from .experiment.runner import default_output, run_experiment

    cfg = load_config(args.config)
    if helper is not None and cfg.sweep is None:
        helper.close()  # not a sweep: the report is written here, as before
        helper = None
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
            chunk_size=args.chunk_size,
            start_method=args.start_method,
        )
    else:
        data = run_experiment(cfg, out, progress=show)
    # files first, printing last: a closed stdout (| head) must not lose the report
    if not args.no_report:
        if helper is not None:
            helper.write_report(out)  # in this process when the helper fails
        else:
            try:
                from .experiment.report import write_report
            except ImportError:
                write_report = None
            if write_report is not None:
                write_report(out)
    if not args.quiet:
        note = resume_note(data, out)
        if note:
            print(note)
        if "runs" in data and data["runs"]:
            print(runs_table(data))
        comp = comparison_table(data)
        if comp:
            print("\nagainst periodic resampling:")
            print(comp)
        if isinstance(data.get("pareto"), dict):
            print("\npareto: " + pareto_summary(data["pareto"]))
        if data.get("summary_table"):
            print(data["summary_table"])
        if data.get("kind") == "sweep":
            print(execution_line(data.get("execution") or {}))
        if data.get("runs"):
            print(f"\n{HOLD_ERROR_NOTE}")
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


def execution_line(execution: dict[str, Any]) -> str:
    """``executor: process, 2 worker(s), start method fork (why), 1 case(s) per call``."""
    ex = execution.get("executor") or "?"
    if ex == "serial":
        return "executor: serial (in this process)"
    if ex == "dask":
        where = f"dask at {execution['scheduler']}" if execution.get("scheduler") else "dask"
        head = f"executor: {where}, {execution.get('workers')} worker thread(s)"
    else:
        head = f"executor: {ex}, {execution.get('workers')} worker(s)"
        if execution.get("start_method"):
            head += f", start method {execution['start_method']}"
            if execution.get("start_reason"):
                head += f" ({execution['start_reason']})"
    if execution.get("calls"):
        head += f", {execution['calls']}"
    elif execution.get("chunk_size"):
        head += f", {execution['chunk_size']} case(s) per call"
    return head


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


#: What each trigger type does, in words (the ``list`` command; no equation labels).
TRIGGER_DESCRIPTIONS = {
    "periodic": "resample every `period` seconds, no monitoring; safe when the period is at "
    "most a MIET bound",
    "naive": "fire when iota(|e|) = sigma |alpha(h(x))|; safe, but no minimum interevent time "
    "(Lemma 1)",
    "strong": "fire when iota(|e|) = beta(h) - alpha(h) + sigma d; safe with MIET "
    "tau = sigma d / (L_iota F) (Theorem 1)",
    "superset": "the strong trigger for h_b = h + b; keeps h >= -b with a MIET (Theorem 2, "
    "Corollary 1)",
    "direct": "fire when the barrier derivative under the held input reaches "
    "-beta(h) + (1 - sigma) d; never before strong, MIET from its Lipschitz constant",
    "self": "self-triggered: the next solve is scheduled from bounds at the event state, "
    "no monitoring; every interval >= the MIET bound",
    "any_of": "fire when any member fires; keeps the smallest MIET bound of its members",
    "region": "tightened QP valid on a ball (or, shape box, a box) of radius r around the "
    "event state; fire when the state leaves it; MIET r / F",
    "drift": "fire when the held input is epsilon away from what the filter gives now "
    "(performance, no safety guarantee alone)",
}


def trigger_description(name: str, cls: Any = None) -> str:
    """A readable one-line description of a trigger type (no equation labels, no markup)."""
    if name in TRIGGER_DESCRIPTIONS:
        return TRIGGER_DESCRIPTIONS[name]
    import re

    doc = (getattr(cls, "__doc__", None) or "").strip().splitlines()
    text = doc[0] if doc else ""
    text = re.sub(r"\s*\(eqs?\.[^)]*\)", "", text)  # (eq. ``label``): a LaTeX label
    return text.replace("``", "").replace("`", "")


def cmd_list(args: argparse.Namespace) -> int:
    from .qp import available_solvers
    from .scenario import describe_system, describe_systems
    from .triggers import TRIGGER_TYPES

    if getattr(args, "system", None):
        print(describe_system(args.system))
        return EXIT_OK
    print("built-in systems:")
    for name, desc in describe_systems().items():
        print(f"  {name:<26} {desc}")
    print("  (safefilter list SYSTEM: its parameters, defaults and constants)")
    print("triggers:")
    for name, cls in TRIGGER_TYPES.items():
        print(f"  {name:<26} {trigger_description(name, cls)}")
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


_EPILOGS = {
    "main": """examples:
  safefilter run configs/paper_counterexample.yaml       the paper experiment
  safefilter validate configs/acc.yaml                   check a file, print the MIET bounds
  safefilter list                                        built-in systems, triggers, solvers
  safefilter list double_integrator                      one built-in: parameters, constants
  safefilter report runs/acc                             rebuild report.md / report.html
  safefilter COMMAND --help                              examples of each command

exit status: 0 done, 1 failed sweep cases, 2 bad input (one 'error:' line), 130 interrupted""",
    "run": """examples:
  safefilter run configs/acc.yaml                        results in runs/acc/
  safefilter run configs/acc.yaml --out /tmp/acc -q      elsewhere, print only the path
  safefilter run configs/paper_superset_b_sweep.yaml --executor process --workers 2
  safefilter run sweep.yaml --executor dask --scheduler tcp://10.0.0.5:8786

A run folder gets results.json, trajectories/, figures/, report.md and report.html.
Rerunning the same command resumes: finished trigger runs (or sweep cases) are reused
and the first line says so ("resumed 7 of 7 cases from DIR").
"hold err" in the tables is the integral of |u_held(t) - k(x(t))|^2 dt over the run.""",
    "validate": """examples:
  safefilter validate configs/acc.yaml
  -> configs/acc.yaml: ok (acc: 2 states, 1 inputs, 1 barrier(s), 6 trigger(s))
       strong: strong, MIET bound 0.009972 ...

Bad input prints one line, error: <key path>: <what is wrong>, and exits with 2.""",
    "list": """examples:
  safefilter list                       built-in systems, trigger types, QP solvers
  safefilter list double_integrator     parameters (system.params) with defaults, the default
                                        scenario and its ISSf constants with their sources""",
    "report": """examples:
  safefilter report runs/acc            rewrite runs/acc/report.md, report.html, figures/

Nothing is simulated: the report is built from results.json and trajectories/.""",
    "bench": """examples:
  safefilter bench --quick                      a fast smoke run
  safefilter bench --section qp --json b.json   one section, figures to b.json

See BENCHMARKS.md for what each section measures.""",
}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="safefilter",
        description="Event-triggered safety filters: run and compare trigger laws.",
        epilog=_EPILOGS["main"],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"safefilter {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    def add(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name,
            help=help,
            description=help[:1].upper() + help[1:] + ".",
            epilog=_EPILOGS[name],
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    r = add("run", "run an experiment file")
    r.add_argument("config", help="the experiment file (YAML)")
    r.add_argument("--out", help="run folder (default: the file's output, or runs/<name>)")
    r.add_argument(
        "--executor", choices=["serial", "process", "dask"], help="for sweeps (default: process)"
    )
    r.add_argument("--workers", type=int, default=None, help="worker processes for sweeps")
    r.add_argument(
        "--scheduler", default=None, help="dask scheduler address (default: a local cluster)"
    )
    r.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="sweep cases per worker call (default: 1 on process, ~4 calls per worker on dask)",
    )
    r.add_argument(
        "--start-method",
        choices=["auto", "fork", "forkserver", "spawn"],
        default=None,
        help="how process workers start (default auto: fork, or forkserver once threads run)",
    )
    r.add_argument("--quiet", "-q", action="store_true", help="print only the results path")
    r.add_argument(
        "--no-report", action="store_true", help="skip report.md / report.html and figures"
    )
    r.set_defaults(func=cmd_run)
    v = add("validate", "check an experiment file without running it")
    v.add_argument("config", help="the experiment file (YAML)")
    v.set_defaults(func=cmd_validate)
    ls = add("list", "built-in systems, triggers and QP solvers, or one built-in system")
    ls.add_argument(
        "system",
        nargs="?",
        default=None,
        help="a built-in system: show its parameters, defaults and constants",
    )
    ls.set_defaults(func=cmd_list)
    rep = add("report", "rebuild the report of a run folder from its saved results")
    rep.add_argument("run_dir", help="a run folder (with results.json)")
    rep.set_defaults(func=cmd_report)
    be = add("bench", "benchmark QP backends, the simulator, memory and sweeps")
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
        for flag in ("workers", "chunk_size"):
            value = getattr(args, flag, None)
            if value is not None and value < 1:
                name = "--" + flag.replace("_", "-")
                print(f"error: {name}: must be a positive integer, got {value}", file=sys.stderr)
                return EXIT_USAGE
        out = getattr(args, "out", None)
        if out is not None and not out.strip():  # (an empty --out is not the default folder)
            print(f"error: --out: must be a folder path, got {out!r}", file=sys.stderr)
            return EXIT_USAGE
        return _dispatch(args)
    except KeyboardInterrupt:
        return _interrupted(args)
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK


#: the extension modules a command needs, imported up front (see _import_heavy); not
#: sympy (pure Python, and imported only where an expression is built without the disk
#: cache of :mod:`safefilter.exprcache`: a repeat run does not import it at all)
_HEAVY = ("numpy", "pydantic", "yaml")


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
