"""The run-folder protocol's file operations, without the simulation stack.

The lock, the result files, checked subfolders, unique file names and atomic JSON
writes of a run folder (see :mod:`safefilter.experiment.runner` for the protocol). They
live here so that a report (:mod:`safefilter.experiment.report`, the figures) can use
them without importing the simulator, sympy and the builders: a report written by the
helper process of a parallel sweep (:mod:`safefilter.experiment.reporter`) starts from
almost nothing. :mod:`~safefilter.experiment.runner` re-exports every name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, RunFolderBusyError
from .config import resolves_inside

__all__ = [
    "LOCK_NAME",
    "RESULT_FILES",
    "safe_name",
    "trajectory_names",
    "checked_subdir",
    "checked_folder",
    "refuse_folder_entry",
    "run_folder_lock",
    "clear_results",
    "write_json_atomic",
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
