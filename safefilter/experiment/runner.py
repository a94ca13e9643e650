"""Run an experiment file: every trigger on the same scenario, results to a run folder.

The run folder holds ``results.json`` (written atomically: a temporary file,
then a rename) and ``trajectories/<name>.npz`` with the dense trajectory and
the event record of each run.

The run-folder protocol (shared with sweeps and reports):

1. **lock**: a run takes an exclusive lock on ``<out>/.safefilter.lock``
   (:func:`run_folder_lock`, ``flock``, released by the kernel when the process
   dies); a second run into the same folder fails at once with
   :class:`~safefilter.errors.RunFolderBusyError` instead of interleaving;
2. **results removed first**: ``results.json``, ``report.md`` and ``report.html``
   of an earlier run are deleted before anything is computed, so a killed run
   never leaves old results beside new trajectories;
3. **unique file names**: :func:`trajectory_names` maps the labels of a run to
   distinct file names (``a b`` and ``a_b`` no longer share ``a_b.npz``);
4. **results written last**: ``results.json`` is written (atomically) after every
   trajectory; each record carries the ``run_id`` that is also stored in its
   ``.npz``, so a report can tell a trajectory of another run;
5. **resume**: each finished trigger also writes ``trajectories/<name>.json`` (its
   record and the hash of the configuration); a rerun of the same file reuses the
   runs whose hash matches and whose trajectory is intact, and recomputes the rest.

Every file is written below the run folder: a ``trajectories`` (or ``cases``,
``figures``) entry that is a symbolic link out of it is refused.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError, RunFolderBusyError
from ..simulate import SimulationResult, hold_error, simulate  # noqa: F401  (re-exported)
from .build import BuiltExperiment, build_experiment
from .compare import run_comparison
from .config import ExperimentConfig, load_config, resolves_inside
from .execute import run_trigger, scenario_record
from .pareto import run_pareto

__all__ = [
    "run_trigger",
    "run_experiment",
    "scenario_record",
    "write_json_atomic",
    "save_trajectory",
    "safe_name",
    "trajectory_names",
    "default_output",
    "run_folder_lock",
    "clear_results",
    "checked_subdir",
    "checked_folder",
    "refuse_folder_entry",
    "LOCK_NAME",
]

#: Name of the lock file of a run folder.
LOCK_NAME = ".safefilter.lock"
#: Files of a finished run; removed before a new run starts, ``results.json`` written last.
RESULT_FILES = ("results.json", "report.md", "report.html", "runs.csv", "runs.parquet")


def safe_name(label: str) -> str:
    """A file-system-safe version of a label."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("._") or "run"


def trajectory_names(labels: list[str]) -> dict[str, str]:
    """Distinct file names (without suffix) for the trigger labels of one run.

    A label that is already a safe file name keeps it (``superset`` ->
    ``superset``); labels whose safe names coincide, also when compared without
    case (a case-insensitive file system), get a short hash of the label appended
    (``a b`` -> ``a_b-3f1c0e2a`` beside ``a_b``).

    Parameters
    ----------
    labels : list of str
        Distinct labels.

    Returns
    -------
    dict
        ``label -> name``, injective (also after ``str.casefold``).
    """
    names = {lab: safe_name(lab) for lab in labels}

    def tagged(lab: str) -> str:
        digest = hashlib.sha256(lab.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        return f"{safe_name(lab)[:80]}-{digest}"

    for _ in range(3):
        groups: dict[str, list[str]] = {}
        for lab, name in names.items():
            groups.setdefault(name.casefold(), []).append(lab)
        clashes = [g for g in groups.values() if len(g) > 1]
        if not clashes:
            return names
        for group in clashes:
            renamed = [lab for lab in group if names[lab] != lab] or group
            for lab in renamed:
                names[lab] = tagged(lab)
    for i, lab in enumerate(labels):  # pathological labels: fall back to the position
        names[lab] = f"{safe_name(lab)[:80]}-{i}"
    return names


def checked_subdir(out: str | Path, name: str) -> Path:
    """``out / name``, refused when a symbolic link makes it leave the run folder.

    Raises
    ------
    ConfigError
        When ``out/name`` resolves outside ``out``.
    """
    out = Path(out)
    path = out / name
    if not resolves_inside(out, Path(name)):
        raise ConfigError(
            f"{path} leads out of the run folder (a symbolic link); remove it or choose "
            "another --out",
            key="output",
        )
    return path


def checked_folder(out: str | Path, name: str) -> Path:
    """``out / name`` as :func:`checked_subdir`, refused when it exists and is not a folder.

    Raises
    ------
    ConfigError
        When ``out/name`` leaves the run folder, or is a file (a damaged run folder:
        it would fail later with the operating system's ``File exists``).
    """
    path = checked_subdir(out, name)
    if (path.exists() or path.is_symlink()) and not path.is_dir():
        raise ConfigError(f"{path} is not a folder; the run folder is damaged", key="output")
    return path


def refuse_folder_entry(path: str | Path) -> None:
    """Refuse a folder where the run writes one of its files (a damaged run folder).

    Raises
    ------
    ConfigError
        When ``path`` is a folder: the atomic rename onto it would fail only once the
        work is done, with the operating system's ``Is a directory``.
    """
    if Path(path).is_dir():
        raise ConfigError(f"{path} is a folder; the run folder is damaged", key="output")


@contextlib.contextmanager
def run_folder_lock(out: str | Path) -> Iterator[Path]:
    """Hold the exclusive lock of a run folder (created if needed) for a ``with`` block.

    Parameters
    ----------
    out : path
        The run folder.

    Yields
    ------
    Path
        The folder.

    Raises
    ------
    RunFolderBusyError
        When another process holds the lock (a run or a report into the same folder).
    ConfigError
        When the folder cannot be created.
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{out} exists and is not a folder", key="output") from None
    except OSError as exc:
        raise ConfigError(
            f"cannot create the run folder {out}: {exc.strerror or exc}", key="output"
        ) from None
    path = checked_subdir(out, LOCK_NAME)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except OSError as exc:
        raise ConfigError(
            f"cannot create the lock file {path}: {exc.strerror or exc}", key="output"
        ) from None
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: best effort, no lock
            fcntl = None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                try:
                    holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "?"
                except OSError:
                    holder = "?"
                raise RunFolderBusyError(
                    f"the run folder {out} is in use by another safefilter process "
                    f"(pid {holder}); wait for it to finish or choose another --out",
                    key="output",
                ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield out
    finally:
        os.close(fd)  # releases the flock


def clear_results(out: str | Path) -> None:
    """Remove the result files of an earlier run (step 2 of the protocol)."""
    for name in RESULT_FILES:
        try:
            (Path(out) / name).unlink()
        except FileNotFoundError:
            pass
        except IsADirectoryError:
            raise ConfigError(
                f"{Path(out) / name} is a folder; the run folder is damaged", key="output"
            ) from None


def write_json_atomic(path: str | Path, data: Any, *, durable: bool = True) -> None:
    """Write JSON to ``path`` through a temporary file in the same folder and a rename.

    Parameters
    ----------
    path : path
        The file to write.
    data : object
        JSON-able data (numpy scalars and arrays are converted).
    durable : bool, optional
        ``fsync`` the file before the rename (default). A sweep's case files skip it:
        a case file a crash leaves damaged is found unreadable and recomputed on the
        next run, and the ~3 ms of an fsync per case held up the parent process, which
        feeds the workers.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_jsonable(data), fh, indent=1, allow_nan=True)
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        obj = float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def save_trajectory(path: str | Path, result: SimulationResult, run_id: str | None = None) -> None:
    """Save the arrays of a run (``np.savez_compressed``), atomically.

    Parameters
    ----------
    path : path
        The ``.npz`` file.
    result : SimulationResult
    run_id : str, optional
        Stored as the array ``run_id`` (the same id is in the run's record).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        arrays = dict(result.arrays())
        if run_id is not None:
            arrays["run_id"] = np.array(run_id)
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def default_output(cfg: ExperimentConfig) -> Path:
    """``output:`` of the file, else ``runs/<name>``."""
    return Path(cfg.output) if cfg.output else Path("runs") / cfg.name


def run_experiment(
    config: ExperimentConfig | str | Path,
    out: str | Path | None = None,
    *,
    write: bool = True,
    progress: Any = None,
) -> dict[str, Any]:
    """Run every trigger of an experiment file on its scenario.

    Parameters
    ----------
    config : ExperimentConfig or path
    out : path, optional
        Run folder (default: the file's ``output`` or ``runs/<name>``).
    write : bool
        Write ``results.json`` and trajectories.
    progress : callable, optional
        ``progress(done, total, label)`` after each run.

    Returns
    -------
    dict
        The content of results.json.
    """
    cfg = config if isinstance(config, ExperimentConfig) else load_config(config)
    built = build_experiment(cfg)
    out_dir = Path(out) if out is not None else default_output(cfg)
    if not write:
        return _run_all(cfg, built, out_dir, write=False, progress=progress)
    with run_folder_lock(out_dir):
        clear_results(out_dir)
        return _run_all(cfg, built, out_dir, write=True, progress=progress)


def _run_hash(cfg: ExperimentConfig, label: str) -> str:
    """Hash of everything a trigger's run depends on (the file, the label, the version)."""
    body = cfg.model_dump(mode="json", exclude_none=True)
    for k in ("name", "description", "output", "compare", "sweep"):
        body.pop(k, None)
    text = json.dumps(
        _jsonable({"config": body, "label": label, "version": __version__}),
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _resumed_record(folder: Path, name: str, digest: str) -> dict[str, Any] | None:
    """The saved record of a finished run, when its hash matches and its trajectory is intact."""
    try:
        with open(folder / f"{name}.json", encoding="utf-8") as fh:
            saved = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict) or saved.get("config_hash") != digest:
        return None
    record = saved.get("record")
    if not isinstance(record, dict) or not isinstance(record.get("run_id"), str):
        return None
    try:
        with open(folder / f"{name}.npz", "rb") as fh, np.load(fh, allow_pickle=False) as npz:
            if str(npz["run_id"]) != record["run_id"]:
                return None
    except Exception:  # noqa: BLE001 - any damage means: recompute
        return None
    return record


def _run_all(
    cfg: ExperimentConfig,
    built: BuiltExperiment,
    out_dir: Path,
    *,
    write: bool,
    progress: Any,
) -> dict[str, Any]:
    names = trajectory_names([t.label for t in built.triggers])
    folder = checked_folder(out_dir, "trajectories") if write else out_dir / "trajectories"
    if write:  # before anything is computed
        for name in names.values():
            refuse_folder_entry(folder / f"{name}.npz")
            refuse_folder_entry(folder / f"{name}.json")
    runs = []
    resumed = 0
    for i, trig in enumerate(built.triggers):
        name = names[trig.label]
        digest = _run_hash(cfg, trig.label)
        record = _resumed_record(folder, name, digest) if write else None
        if record is not None:
            resumed += 1
        else:
            run_id = uuid.uuid4().hex
            res, record = run_trigger(built, trig)
            record["run_id"] = run_id
            record["trajectory"] = f"trajectories/{name}.npz"
            if write:
                save_trajectory(folder / f"{name}.npz", res, run_id=run_id)
                write_json_atomic(
                    folder / f"{name}.json",
                    {"config_hash": digest, "label": trig.label, "record": record},
                )
            del res
        runs.append(record)
        if progress is not None:
            progress(i + 1, len(built.triggers), trig.label)
    data: dict[str, Any] = {
        "name": cfg.name,
        "description": cfg.description,
        "safefilter_version": __version__,
        "scenario": scenario_record(built),
        "constants": built.issf.to_dict(),
        "notes": list(built.notes),
        "runs": runs,
        "resumed_runs": resumed,
        "config": cfg.model_dump(mode="json", exclude_none=True),
    }
    if resumed:
        data["notes"].append(
            f"{resumed} of {len(runs)} trigger run(s) reused from an interrupted earlier run "
            "of the same file"
        )
    if cfg.compare is not None:
        data["comparison"] = run_comparison(built, runs, progress=progress)
        if cfg.compare.pareto is not None:
            data["pareto"] = run_pareto(built, runs, data["comparison"], progress=progress)
    if write:
        write_json_atomic(out_dir / "results.json", data)  # last: the run is complete
    return data
