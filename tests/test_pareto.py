"""The Pareto picture (compare.pareto), the CLI polish and the layout of the experiment package."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from safefilter.cli import main
from safefilter.errors import ConfigError
from safefilter.experiment.config import MAX_PARETO_RUNS, parse_config
from safefilter.experiment.pareto import (
    best_guaranteed,
    classify,
    dominance,
    reference_hold_error,
)
from safefilter.experiment.tables import HOLD_ERROR_NOTE, pareto_summary, resume_note

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "safefilter"


# --------------------------------------------------------------------------- hand-made points
def _g(label, solves, hold, **kw):
    base = {
        "label": label,
        "family": label.split()[0],
        "periodic": False,
        "solves": solves,
        "hold_error": hold,
        "safe": True,
        "miet_bound": 0.01,
        "miet_guaranteed": True,
        "assumptions_held": True,
        "sampled_admissible": None,
    }
    base.update(kw)
    base["guaranteed"], base["why"] = classify(base)
    return base


def _t(period, solves, hold, safe=True, bounds=(0.01,)):
    p = {
        "label": f"periodic T={period}",
        "family": "periodic",
        "periodic": True,
        "period": period,
        "solves": solves,
        "hold_error": hold,
        "safe": safe,
    }
    p["guaranteed"], p["why"] = classify(p, list(bounds))
    return p


def test_classify_never_calls_an_unknown_verdict_guaranteed() -> None:
    assert _g("strong", 10, 0.1)["guaranteed"] is True
    assert _g("strong", 10, 0.1, safe=None)["guaranteed"] is False
    assert _g("strong", 10, 0.1, safe=False)["guaranteed"] is False
    assert _g("strong", 10, 0.1, miet_guaranteed=False)["guaranteed"] is False
    assert _g("strong", 10, 0.1, assumptions_held=False)["guaranteed"] is False
    assert _g("strong", 10, 0.1, sampled_admissible=False)["guaranteed"] is False
    assert _g("naive", 10, 0.1, miet_bound=None, miet_guaranteed=False)["guaranteed"] is False
    # periodic: guaranteed only at (or below) a guaranteed MIET bound, and only when safe
    assert _t(0.01, 100, 0.0)["guaranteed"] is True
    assert _t(0.005, 200, 0.0)["guaranteed"] is True
    assert _t(0.02, 50, 0.0)["guaranteed"] is False
    assert _t(0.01, 100, 0.0, safe=None)["guaranteed"] is False
    assert _t(0.01, 100, 0.0, bounds=())["guaranteed"] is False


def test_dominance_on_hand_made_points() -> None:
    pts = [
        _g("strong sigma=0.5", 10, 0.1),
        _g("direct max_interval=1", 30, 0.01),
        _g("strong sigma=0.9", 5, 1.0, safe=None),  # unknown: not guaranteed, no row
        _t(0.05, 20, 0.2),  # more solves and more hold error than strong: dominated
        _t(0.1, 5, 0.05),  # fewer solves: not dominated
        _t(0.02, 20, 0.05),  # less hold error: not dominated by strong
        _t(0.03, 40, 0.5, safe=False),  # unsafe, worse on both: dominated by both
    ]
    dom = {d["label"]: d["dominates"] for d in dominance(pts)}
    assert set(dom) == {"strong sigma=0.5", "direct max_interval=1"}
    assert dom["strong sigma=0.5"] == [0.03, 0.05]
    assert dom["direct max_interval=1"] == [0.03]


def test_best_guaranteed_definition() -> None:
    periodic = [_t(0.5, 8, 2.0), _t(0.1, 40, 0.1), _t(0.01, 400, 0.001), _t(2.0, 2, 0.01, False)]
    # the reference: smallest hold error of a safe period with at most s solves ...
    assert reference_hold_error(50, periodic) == pytest.approx(0.1)
    assert reference_hold_error(10, periodic) == pytest.approx(2.0)
    # ... or of the safe period with the fewest solves when none uses that few (unsafe ignored)
    assert reference_hold_error(3, periodic) == pytest.approx(2.0)
    pts = periodic + [
        _g("a", 6, 5.0),  # fewest solves, but 5.0 > 2 x 2.0: outside the tolerance
        _g("b", 12, 3.9),  # within 2 x 2.0
        _g("c", 12, 1.0),  # same solves, smaller hold error: wins the tie
        _g("d", 3, 0.01, safe=None),  # unknown verdict: never best
    ]
    best, reason = best_guaranteed(pts, 2.0)
    assert best is not None and best["label"] == "c"
    assert best["reference_hold_error"] == pytest.approx(2.0)
    assert "2x" in reason
    best, _ = best_guaranteed(pts, 1.0)
    assert best["label"] == "c"
    best, reason = best_guaranteed(periodic + [_g("a", 6, 5.0)], 2.0)
    assert best is None and "within 2x" in reason
    best, reason = best_guaranteed(periodic, 2.0)
    assert best is None and "no guaranteed" in reason


# --------------------------------------------------------------------------- the spec
def _cfg(pareto: dict) -> dict:
    return {
        "name": "p",
        "system": {"type": "double_integrator"},
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "capped", "type": "direct", "sigma": 0.5, "max_interval": 0.5},
            {"label": "periodic-miet", "type": "periodic", "period": "miet"},
        ],
        "simulation": {"t_final": 2.0},
        "compare": {
            "periodic": {"tuned": {"low": 0.01, "high": 4.0, "rtol": 0.1}},
            "pareto": pareto,
        },
    }


@pytest.mark.parametrize(
    "pareto, key, words",
    [
        ({"strong": {"sigma": [0.2], "b": [1]}}, "compare.pareto", "one parameter"),
        ({"strong": {"sigma": []}}, "compare.pareto", "non-empty list"),
        ({"strong": {"sigma": ["x"]}}, "compare.pareto", "strong.sigma[0]"),
        ({"periodic": {"count": 3, "period": [1.0]}}, "compare.pareto.periodic", "exactly one"),
        ({"periodic": {"count": 0}}, "compare.pareto.periodic", "count"),
        (
            {"hold_tolerance": 0.5, "strong": {"sigma": [0.2]}},
            "compare.pareto.hold_tolerance",
            ">= 1",
        ),
        ({"strong": {"sigma": [0.5] * (MAX_PARETO_RUNS + 1)}}, "compare.pareto", "at most"),
    ],
)
def test_pareto_spec_errors(pareto: dict, key: str, words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(_cfg(pareto))
    assert exc.value.key == key, str(exc.value)
    assert words in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "pareto, key",
    [
        ({"nosuch": {"sigma": [0.2]}}, "compare.pareto.nosuch"),
        ({"strong": {"radius": [0.2]}}, "compare.pareto.strong.radius"),
        ({"strong": {"sigma": [0.2, 1.5]}}, "compare.pareto.strong.sigma[1]"),
        ({"periodic-miet": {"period": [0.2]}}, "compare.pareto.periodic-miet"),
    ],
)
def test_pareto_families_checked_against_the_triggers(pareto: dict, key: str) -> None:
    from safefilter.experiment.build import build_experiment

    cfg = parse_config(_cfg(pareto))
    with pytest.raises(ConfigError) as exc:
        build_experiment(cfg)
    assert exc.value.key == key, str(exc.value)


# --------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def pareto_run(tmp_path_factory: pytest.TempPathFactory):
    import yaml

    out = tmp_path_factory.mktemp("pareto")
    path = out / "p.yaml"
    cfg = _cfg(
        {
            "strong": {"sigma": [0.9]},
            "direct": {"max_interval": [1.0]},  # by type: the first direct trigger
            "periodic": {"period": [0.05, 0.3]},
        }
    )
    path.write_text(yaml.safe_dump(cfg))
    return path, out / "run"


def test_pareto_end_to_end(pareto_run, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    path, run = pareto_run
    assert main(["run", str(path), "--out", str(run)]) == 0
    printed = capsys.readouterr().out
    assert "pareto: Best guaranteed trigger" in printed or "pareto: No best" in printed
    assert HOLD_ERROR_NOTE in printed
    data = json.loads((run / "results.json").read_text())
    par = data["pareto"]
    labels = {p["label"] for p in par["points"]}
    assert {"strong sigma=0.9", "direct max_interval=1", "strong", "capped"} <= labels
    periods = sorted(p["period"] for p in par["points"] if p["periodic"])
    assert 0.05 in periods and 0.3 in periods
    assert any(p["source"] == "comparison" for p in par["points"])  # guaranteed / tuned
    for p in par["points"]:
        if p["safe"] is not True:
            assert p["guaranteed"] is False
    # the guaranteed points are the ones classify() accepts
    assert any(p["guaranteed"] for p in par["points"] if not p["periodic"])
    # every dominance row is a guaranteed point that beats each listed period on both axes
    by_period = {p["period"]: p for p in par["points"] if p["periodic"]}
    for d in par["dominance"]:
        for t in d["dominates"]:
            assert d["solves"] <= by_period[t]["solves"]
            assert d["hold_error"] <= by_period[t]["hold_error"]
    # the report: the figure, the sentence and the dominance table, in Markdown and HTML
    assert (run / "figures" / "pareto.png").stat().st_size > 0
    md = (run / "report.md").read_text()
    assert "## The Pareto picture" in md
    assert "figures/pareto.png" in md
    assert pareto_summary(par) in md
    assert "dominate which periodic periods" in md
    html = (run / "report.html").read_text()
    assert "The Pareto picture" in html and "dominates T [s]" in html
    # a rerun reuses the trigger runs and says so
    assert main(["run", str(path), "--out", str(run)]) == 0
    assert "resumed 3 of 3 trigger runs from" in capsys.readouterr().out


def test_resume_note_of_a_sweep() -> None:
    data = {"resumed_cases": 7, "computed_cases": 0, "sweep": {"cases": 7}}
    assert resume_note(data, "runs/x") == "resumed 7 of 7 cases from runs/x"
    assert resume_note({"resumed_cases": 0, "runs": []}, "d") is None


# --------------------------------------------------------------------------- CLI polish
def test_list_system(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "double_integrator"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("double_integrator: ")
    assert "parameters (system.params) and defaults:" in out
    assert "x_max" in out and "margin" in out and "0.1" in out
    for what in ("alpha", "iota", "d", "F", "source of F"):
        assert f"  {what} " in out
    assert main(["list", "double_integrater"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "did you mean 'double_integrator'" in err
    assert err.count("\n") == 1


def test_list_trigger_descriptions_are_readable(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    triggers = out.split("triggers:")[1].split("QP solvers:")[0]
    assert "``" not in triggers and "eq." not in triggers and "\\" not in triggers
    assert "Theorem 1" in triggers


@pytest.mark.parametrize("command", [[], ["run"], ["validate"], ["list"], ["report"], ["bench"]])
def test_help_has_examples(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out
    assert "safefilter " + (command[0] if command else "run") in out.split("examples:")[1]


# --------------------------------------------------------------------------- layout
def _imports(path: Path) -> set[str]:
    """Every ``safefilter`` module a file imports, at any level (lazy imports included)."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    package = parts if path.name == "__init__.py" else parts[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return {m for m in out if m.startswith("safefilter")}


@pytest.mark.parametrize(
    "low, high",
    [
        ("safefilter/experiment/sweep.py", "safefilter.cli"),
        ("safefilter/experiment/tables.py", "safefilter.cli"),
        ("safefilter/builtins.py", "safefilter.scenario"),
        ("safefilter/registry.py", "safefilter.builtins"),
        ("safefilter/registry.py", "safefilter.scenario"),
        ("safefilter/experiment/compare.py", "safefilter.experiment.runner"),
        ("safefilter/experiment/pareto.py", "safefilter.experiment.runner"),
        ("safefilter/experiment/execute.py", "safefilter.experiment.runner"),
        ("safefilter/experiment/execute.py", "safefilter.experiment.compare"),
    ],
)
def test_no_import_back_up(low: str, high: str) -> None:
    assert high not in _imports(ROOT / low), f"{low} imports {high}: an import cycle"


_BLOCKED = """
import sys
sys.modules[{blocked!r}] = None   # any import of it raises ImportError
import importlib
mod = importlib.import_module({module!r})
{check}
print("ok")
"""


@pytest.mark.parametrize(
    "module, blocked, check",
    [
        (
            "safefilter.experiment.sweep",
            "safefilter.cli",
            "print(mod.summary_table([], []))",
        ),
        (
            "safefilter.builtins",
            "safefilter.scenario",
            "from safefilter.registry import BUILTIN_SYSTEMS; "
            "assert 'double_integrator' in BUILTIN_SYSTEMS; "
            "BUILTIN_SYSTEMS['double_integrator']()",
        ),
        (
            "safefilter.experiment.compare",
            "safefilter.experiment.runner",
            "from safefilter.experiment.config import parse_config\n"
            "from safefilter.experiment.build import build_experiment\n"
            "b = build_experiment(parse_config({'name': 'x', 'system': {'type': "
            "'double_integrator'}, 'triggers': [{'type': 'strong', 'sigma': 0.5}], "
            "'simulation': {'t_final': 0.5}}))\n"
            "print(mod.tuned_period(b, __import__('safefilter.experiment.config', "
            "fromlist=['TunedSpec']).TunedSpec(low=0.1, high=0.4, rtol=0.5))['period'])",
        ),
    ],
)
def test_import_alone_with_the_other_blocked(module: str, blocked: str, check: str) -> None:
    code = _BLOCKED.format(module=module, blocked=blocked, check=check)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")


def test_old_names_still_importable() -> None:
    from safefilter.cli import comparison_table, format_table, runs_table  # noqa: F401
    from safefilter.experiment.runner import run_trigger, scenario_record  # noqa: F401
    from safefilter.scenario import (  # noqa: F401
        BUILTIN_SYSTEMS,
        Scenario,
        builtin_scenario,
        paper_defaults,
        register_system,
    )

    assert format_table([[1, 2.5]], ["a", "b"]).splitlines()[0].split() == ["a", "b"]


# --------------------------------------------------------------------------- held-out scenarios
HELD_OUT = {
    "disk": {
        "name": "held-out-disk",
        "system": {
            "type": "expression",
            "states": ["x1", "x2"],
            "inputs": ["u1", "u2"],
            "f": ["0", "0"],
            "g": [["1", "0"], ["0", "1"]],
            "u_min": [-2, -2],
            "u_max": [2, 2],
        },
        "barrier": {"h": "x1**2 + x2**2 - 1"},
        "controller": {
            "nominal": ["3 - x1", "-x2"],
            "filter": {"alpha": {"type": "linear", "gain": 1.0}, "margin": 0.2},
        },
        # on |x| <= 4: L_iota = 2 * 2 * 2 sqrt(2) + 2 * 4 + 1, F = 2 sqrt(2) (README example)
        "issf": {
            "alpha": {"type": "linear", "gain": 1.0},
            "iota": {"type": "linear", "gain": 14.657},
            "d": 0.2,
            "F": 2.8285,
        },
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "periodic-miet", "type": "periodic", "period": "miet"},
        ],
        "simulation": {"x0": [-3.0, 0.05], "t_final": 3.0},
        "compare": {
            "periodic": {"tuned": {"low": 0.01, "high": 4.0, "rtol": 0.1}},
            "pareto": {"strong": {"sigma": [0.2, 0.9]}, "periodic": {"count": 3}},
        },
    },
    "pendulum-variant": {
        "name": "held-out-pendulum",
        "system": {"type": "inverted_pendulum", "params": {"margin": 0.3}},
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "capped", "type": "direct", "sigma": 0.5, "max_interval": 0.5},
        ],
        "simulation": {"t_final": 2.0},
        "compare": {
            "periodic": {"tuned": {"low": 0.01, "high": 2.0, "rtol": 0.1}},
            "pareto": {"capped": {"max_interval": [0.25, 1.0]}, "periodic": {"count": 2}},
        },
    },
}


@pytest.mark.parametrize("name", sorted(HELD_OUT))
def test_acceptance_on_held_out_scenarios(name: str, tmp_path: Path) -> None:
    """The report names the best guaranteed trigger beside the tuned period, with the figure."""
    from safefilter.experiment.report import write_report
    from safefilter.experiment.runner import run_experiment

    data = run_experiment(parse_config(HELD_OUT[name]), tmp_path / "run")
    write_report(tmp_path / "run")
    par = data["pareto"]
    best, tuned = par["best"], par["tuned"]
    assert best is not None, par["best_reason"]
    assert best["guaranteed"] is True and best["safe"] is True and not best["periodic"]
    assert tuned is not None and tuned["period"] > 0
    md = (tmp_path / "run" / "report.md").read_text()
    sentence = pareto_summary(par)
    assert sentence in md
    assert f"Best guaranteed trigger: {best['label']} with {best['solves']} solves" in sentence
    assert f"{tuned['solves']} solves" in sentence
    assert "figures/pareto.png" in md
    assert (tmp_path / "run" / "figures" / "pareto.png").stat().st_size > 0


# --------------------------------------------------------------------------- README outputs
def test_readme_examples_print_what_the_readme_says(capsys: pytest.CaptureFixture[str]) -> None:
    """Each Python example of the README is followed by ``prints `...``` with its output."""
    import re
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    text = (ROOT / "README.md").read_text()
    found = list(re.finditer(r"```python\n(.*?)```\s*\n(?:prints `([^`]*)`)?", text, re.S))
    assert len(found) >= 4
    namespace: dict = {}
    for k, m in enumerate(found):
        code, stated = m.group(1), m.group(2)
        if "continuing the example above" not in text[found[k - 1].end() : m.start()] and k:
            namespace = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            exec(compile(code, f"README.md [python block {k + 1}]", "exec"), namespace)
        printed = capsys.readouterr().out.strip()
        assert stated is not None, f"README python block {k + 1} does not say what it prints"
        assert printed == stated, f"README python block {k + 1}"
    # the CLI examples: the validate output shown in the README is what validate prints
    assert main(["validate", str(ROOT / "configs" / "acc.yaml")]) == 0
    out = capsys.readouterr().out.splitlines()
    section = text[text.index("## Command line") :]
    assert out[0].replace(str(ROOT / "configs"), "configs") in section
    assert out[1] in section and out[2] in section
