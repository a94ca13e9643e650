"""Figures of a run folder, drawn from ``results.json`` and the trajectory files only.

Nothing here simulates: every plot reads the saved record of a run (see
:func:`load_results` and :func:`load_trajectories`), so ``safefilter report RUN_DIR``
can rebuild the figures of an old run.

The figures follow the paper (Taylor, Ong, Cortes, Ames 2021):

- :func:`plot_events` -- Fig. 1: cumulative number of events against time and against
  the distance to the barrier ``h(x(t_i))``;
- :func:`plot_phase`, :func:`plot_h`, :func:`plot_interevent` -- the three panels of
  Fig. 2: phase portrait with the safe set, ``h`` over time, interevent times with the
  MIET bounds (:func:`plot_figure2` draws all three side by side);
- :func:`plot_solves` -- solves per trigger beside periodic resampling (guaranteed and
  tuned periods), labelled with the ratios;
- :func:`plot_inputs` -- the held inputs;
- :func:`plot_pareto` -- the Pareto picture of a ``compare.pareto`` block: solves against
  hold error and against ``h_min``, guaranteed points filled, periodic resampling a curve;
- :func:`plot_sweep` -- for sweep folders: solves and minimum interevent time against a
  swept parameter.

The package is split by figure family: :mod:`.common` (loading a run folder, colours and
helpers), :mod:`.paper` (Fig. 1 and Fig. 2), :mod:`.comparison` (solves, inputs), :mod:`.pareto` (the Pareto picture),
:mod:`.sweep` (sweep folders); every public name is importable from here.

Every ``plot_*`` function takes ``ax=None`` (or existing axes) and returns
``(figure, axes)``. New figures are :class:`matplotlib.figure.Figure` objects built
without ``pyplot``: no global state, no backend switch, nothing left open.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from ...errors import SafeFilterWarning
from .common import (
    DPI,
    _runs,
    load_results,
    load_trajectories,
    read_runs_csv,
    trigger_colours,
)

# re-exported (outside __all__) for code that imported them from the former figures.py
from .common import MAX_LABEL as MAX_LABEL
from .common import MAX_LINE_POINTS as MAX_LINE_POINTS
from .common import Trajectories as Trajectories
from .common import num as num
from .comparison import plot_inputs, plot_solves
from .paper import plot_events, plot_figure2, plot_h, plot_interevent, plot_phase
from .pareto import plot_pareto
from .sweep import plot_sweep, plot_sweep_x0, sweep_keys

__all__ = [
    "load_results",
    "load_trajectories",
    "read_runs_csv",
    "trigger_colours",
    "sweep_keys",
    "plot_events",
    "plot_phase",
    "plot_h",
    "plot_interevent",
    "plot_figure2",
    "plot_solves",
    "plot_inputs",
    "plot_sweep",
    "plot_sweep_x0",
    "plot_pareto",
    "write_figures",
    "DPI",
]


# ----------------------------------------------------------------------------------------
# all figures of a folder
# ----------------------------------------------------------------------------------------
def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def write_figures(
    run_dir: str | Path,
    *,
    first: int | None = None,
    data: dict[str, Any] | None = None,
) -> list[Path]:
    """Draw every figure of a run folder into ``run_dir/figures/``.

    Parameters
    ----------
    run_dir : path
        A run folder (``results.json`` and ``trajectories/``).
    first : int, optional
        Interevent panel: plot only the first ``first`` interevent times (default all).
    data : dict, optional
        results.json content, when already loaded.

    Returns
    -------
    list of Path
        The PNG files written. A figure that cannot be drawn is skipped with a
        :class:`SafeFilterWarning`.

    Raises
    ------
    ConfigError
        When results.json is missing or unreadable.
    """
    run_dir = Path(run_dir)
    if data is None:
        data = load_results(run_dir)
    fdir = run_dir / "figures"
    written: list[Path] = []

    def attempt(name: str, draw: Any) -> None:
        try:
            out = draw()
            if out is None:
                return
            written.append(_save(out[0], fdir / name))
        except Exception as exc:  # noqa: BLE001 - one broken figure must not lose the report
            warnings.warn(
                f"figure {name} not drawn: {type(exc).__name__}: {exc}",
                SafeFilterWarning,
                stacklevel=3,
            )

    runs = _runs(data)
    if runs:
        trajs = load_trajectories(run_dir, data)
        if trajs:
            attempt("fig1_events.png", lambda: plot_events(data, trajs))
            attempt("fig2_phase_h_interevent.png", lambda: plot_figure2(data, trajs, first=first))
        attempt("solves.png", lambda: plot_solves(data))
        if trajs and any(t["inputs"].size for t in trajs.values()):
            attempt("inputs.png", lambda: plot_inputs(data, trajs))
    if isinstance(data.get("pareto"), dict) and data["pareto"].get("points"):
        attempt("pareto.png", lambda: plot_pareto(data))
    if "sweep" in data:
        rows = read_runs_csv(run_dir)
        if rows:
            from ..folders import safe_name

            for key in sweep_keys(data, rows):
                attempt(f"sweep_{safe_name(key)}.png", lambda key=key: plot_sweep(data, rows, key))
            attempt("sweep_x0.png", lambda: plot_sweep_x0(data, rows))
    return written
