"""A disk cache of what is built from expression texts: a repeat run needs no sympy.

Building an expression (:mod:`safefilter.expressions`) parses its text into a sympy tree,
differentiates it, prints the trees as Python source (``sympy.lambdify`` for ``math`` and
``numpy``; :func:`~safefilter.expressions.python_lines` for the simulator's generated
code) and compiles that source. All of it is a pure function of the texts, the state
names and the code doing it, and importing sympy alone takes ~0.25 s of every command's
start-up. So the printed source is kept on disk, under ``SAFEFILTER_CACHE_DIR`` (default
``~/.cache/safefilter/compiled``) in ``expr/``, one JSON file per built object, named
by the SHA-256 of its inputs: the texts and names, and a *salt* made of this format's
number, the safefilter version, the SHA-256 of the source of ``expressions.py`` and of this
module, and the versions of sympy, numpy and Python. A later build of the same texts reads
the file and compiles the source itself: no sympy. The trees are built (sympy imported)
only where something asks for them (``expr``, ``exprs``, a Hessian ...).

A cache file is data, never unpickled nor imported: the source texts it holds are
checked before they are compiled (:func:`check_function`, :func:`check_lines`): a
function or a list of assignments built only of arithmetic, comparisons, conditional
expressions, tuples and lists, numbers, the function's own arguments and temporaries, and
calls of a fixed list of ``math``/``numpy`` functions (resolved by us, by module and
name, to the objects sympy's namespaces bind). Anything else, and a file that is not
valid JSON, is truncated, has another format or key, is ignored with a
:class:`~safefilter.errors.SafeFilterWarning` and rebuilt from the texts (with sympy),
and the file rewritten. Files are written atomically (a temporary file, then
``os.replace``), so a concurrent reader sees the old file or the new one.

``SAFEFILTER_EXPR_CACHE=0`` turns the cache off (nothing read or written).
"""

from __future__ import annotations

import ast
import builtins
import functools
import hashlib
import importlib.util
import json
import math
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SafeFilterWarning

__all__ = ["enabled", "cache_root", "salt", "make_key", "load", "store"]

#: the layout of the files (part of the salt: a new layout never reads an old file)
FORMAT = 1
_OFF = "SAFEFILTER_EXPR_CACHE"

# --- what a cached source may call -----------------------------------------------------
_BUILTINS = frozenset({"abs", "min", "max", "pow", "range", "float", "int", "round", "sum"})
_NUMPY_EXTRA = frozenset({"amin", "amax", "select", "pi", "e", "inf", "nan", "euler_gamma"})
_MATH = frozenset(k for k in dir(math) if not k.startswith("_"))
#: the names the generated float code of ``python_lines`` may use besides its variables
#: (codegen compiles it with ``math``'s names and ``min``, ``max``, ``abs`` in scope)
LINE_NAMES = _MATH | {"abs", "min", "max"}

_EXPR_NODES = (
    ast.BinOp,
    ast.UnaryOp,
    ast.Call,
    ast.keyword,
    ast.Name,
    ast.Load,
    ast.Store,
    ast.Constant,
    ast.Tuple,
    ast.List,
    ast.IfExp,
    ast.Compare,
    ast.BoolOp,
    ast.operator,
    ast.unaryop,
    ast.cmpop,
    ast.boolop,
)
_KEYWORDS = frozenset({"axis"})


class CacheFileError(ValueError):
    """A cache file that cannot be used (the message says why)."""


def enabled() -> bool:
    return os.environ.get(_OFF, "1").strip().lower() not in ("0", "no", "false", "off")


def cache_root() -> Path:
    """``<SAFEFILTER_CACHE_DIR>/expr`` (the compiled kernel's cache directory, ``expr/``)."""
    env = os.environ.get("SAFEFILTER_CACHE_DIR")
    if env:
        return Path(env) / "expr"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "safefilter" / "compiled" / "expr"


def _sympy_version() -> str:
    """sympy's version without importing sympy (its ``release.py``)."""
    mod = sys.modules.get("sympy")
    if mod is not None:
        return str(getattr(mod, "__version__", "?"))
    try:
        spec = importlib.util.find_spec("sympy")
        locs = list(spec.submodule_search_locations or []) if spec else []
        text = (Path(locs[0]) / "release.py").read_text(encoding="utf-8")
    except (ImportError, OSError, IndexError, ValueError):
        return "?"
    mt = re.search(r"__version__\s*=\s*['\"]([^'\"]+)['\"]", text)
    return mt.group(1) if mt else "?"


@functools.lru_cache(maxsize=1)
def salt() -> str:
    """What, besides the texts, every cached result depends on (see the module's text)."""
    from . import __version__

    here = Path(__file__).resolve().parent
    code = hashlib.sha256()
    for name in ("expressions.py", "exprcache.py"):
        code.update((here / name).read_bytes())
    parts = [
        FORMAT,
        __version__,
        code.hexdigest(),
        _sympy_version(),
        np.__version__,
        sys.implementation.name,
        list(sys.version_info[:2]),
    ]
    return json.dumps(parts)


def make_key(kind: str, payload: Any) -> str:
    """SHA-256 (hex) of the salt, ``kind`` and the JSON of ``payload``."""
    text = json.dumps([salt(), kind, payload], separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _path(key: str) -> Path:
    return cache_root() / key[:2] / f"{key}.json"


def _warn(path: Path, reason: str) -> None:
    warnings.warn(
        f"ignoring the expression cache file {path} ({reason}); rebuilding it",
        SafeFilterWarning,
        stacklevel=4,
    )


def load(key: str, kind: str) -> dict[str, Any] | None:
    """The cached entry of ``key`` (a dict), or None: absent, off, or unusable (warned)."""
    if not enabled():
        return None
    path = _path(key)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        _warn(path, f"cannot be read: {exc.strerror or exc}")
        return None
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        _warn(path, "not valid JSON: truncated or corrupt")
        return None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        _warn(path, "not a cache entry of this format")
        return None
    if data.get("key") != key or data.get("kind") != kind:
        _warn(path, "its key does not match its name")
        return None
    return data


def store(key: str, kind: str, data: dict[str, Any]) -> None:
    """Write ``data`` as the entry of ``key``, atomically; errors (read-only disk) ignored."""
    if not enabled():
        return
    path = _path(key)
    entry = {"format": FORMAT, "key": key, "kind": kind, **data}
    try:
        text = json.dumps(entry, separators=(",", ":"), allow_nan=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
    except (OSError, TypeError, ValueError):
        return


# --- checking the cached source ----------------------------------------------------------


def _allowed_global(module: str, attr: str) -> bool:
    if not isinstance(module, str) or not isinstance(attr, str) or attr.startswith("_"):
        return False
    if module == "math":
        return attr in _MATH
    if module == "builtins":
        return attr in _BUILTINS
    if module == "functools":
        return attr == "reduce"
    if module == "numpy":
        return attr in _NUMPY_EXTRA or isinstance(getattr(np, attr, None), np.ufunc)
    return False


def _resolve(module: str, attr: str) -> Any:
    mod = {"math": math, "builtins": builtins, "functools": functools, "numpy": np}[module]
    return getattr(mod, attr)


def provenance(obj: Any, name: str) -> tuple[str, str] | None:
    """``(module, attr)`` among the allowed ones whose value *is* ``obj``, or None."""
    for module in ("numpy", "math", "builtins", "functools"):
        for attr in (name, getattr(obj, "__name__", None)):
            if isinstance(attr, str) and _allowed_global(module, attr):
                try:
                    if _resolve(module, attr) is obj:
                        return module, attr
                except AttributeError:
                    continue
    return None


def _check_expr_tree(node: ast.AST, loadable: set[str] | frozenset[str], where: str) -> None:
    for sub in ast.walk(node):
        if not isinstance(sub, _EXPR_NODES):
            raise CacheFileError(f"{where}: {type(sub).__name__} is not allowed")
        if isinstance(sub, ast.Constant) and not (
            sub.value is None or isinstance(sub.value, (int, float))
        ):
            raise CacheFileError(f"{where}: a constant of type {type(sub.value).__name__}")
        if isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Load):
            if sub.id not in loadable:
                raise CacheFileError(f"{where}: unknown name {sub.id!r}")
        if isinstance(sub, ast.Call) and not isinstance(sub.func, ast.Name):
            raise CacheFileError(f"{where}: a call of something other than a name")
        if isinstance(sub, ast.keyword) and sub.arg not in _KEYWORDS:
            raise CacheFileError(f"{where}: keyword argument {sub.arg!r}")


def check_function(src: Any, name: str, nargs: int, names: dict[str, Any]) -> dict[str, Any]:
    """Compile a cached lambdified function; returns ``{"fn", "globals"}`` or raises.

    ``src`` must be one ``def name(a0, .., a_{nargs-1}):`` of assignments and a return,
    built only of :data:`_EXPR_NODES` over its arguments, its temporaries and ``names``
    (``{name: [module, attr]}`` of allowed functions and constants).
    """
    if not isinstance(src, str) or not isinstance(names, dict):
        raise CacheFileError("a function is not a string and a namespace")
    scope: dict[str, Any] = {}
    for key, value in names.items():
        if not (isinstance(value, list) and len(value) == 2 and _allowed_global(*value)):
            raise CacheFileError(f"the name {key!r} is bound to {value!r}")
        try:
            scope[key] = _resolve(*value)
        except AttributeError:
            raise CacheFileError(f"{value!r} does not exist here") from None
    try:
        tree = ast.parse(src, mode="exec")
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        raise CacheFileError("a function does not parse") from None
    if len(tree.body) != 1 or not isinstance(tree.body[0], ast.FunctionDef):
        raise CacheFileError("not one function definition")
    fdef = tree.body[0]
    a = fdef.args
    if (
        fdef.name != name
        or fdef.decorator_list
        or fdef.returns is not None
        or getattr(fdef, "type_params", None)
        or a.posonlyargs
        or a.vararg
        or a.kwonlyargs
        or a.kwarg
        or a.defaults
        or a.kw_defaults
        or len(a.args) != nargs
        or any(arg.annotation is not None for arg in a.args)
    ):
        raise CacheFileError("the function's signature is not the expected one")
    local = {arg.arg for arg in a.args}
    if len(local) != nargs or local & set(scope):
        raise CacheFileError("the function's arguments are not plain names")
    for i, stmt in enumerate(fdef.body):
        last = i == len(fdef.body) - 1
        if last and isinstance(stmt, ast.Return) and stmt.value is not None:
            _check_expr_tree(stmt.value, local | set(scope), "function")
            continue
        if last or not isinstance(stmt, ast.Assign) or len(stmt.targets) != 1:
            raise CacheFileError("the function body is not assignments and a return")
        target = stmt.targets[0]
        if not isinstance(target, ast.Name) or target.id in scope:
            raise CacheFileError("an assignment to something other than a temporary")
        _check_expr_tree(stmt.value, local | set(scope), "function")
        local.add(target.id)
    scope["__builtins__"] = {}
    code = compile(tree, f"<safefilter-cached-{name}>", "exec")
    exec(code, scope)  # noqa: S102 - checked above: arithmetic on its arguments only
    return {"fn": scope[name], "globals": names}


def check_lines(
    lines: Any, args: tuple[str, ...], outs: tuple[str, ...], prefix: str
) -> tuple[str, ...]:
    """Check cached ``python_lines`` output: ``name = code`` lines, the outputs last.

    Each target is a temporary (``prefix`` and digits) or, in the last ``len(outs)``
    lines in order, the outputs; each value uses only :data:`_EXPR_NODES` over the
    arguments, earlier targets and :data:`LINE_NAMES`.
    """
    if not isinstance(lines, list) or not all(isinstance(s, str) for s in lines):
        raise CacheFileError("the lines are not a list of strings")
    if len(lines) < len(outs):
        raise CacheFileError("fewer lines than outputs")
    temp = re.compile(re.escape(prefix) + r"\d+\Z")
    known = set(args) | LINE_NAMES
    first_out = len(lines) - len(outs)
    for i, line in enumerate(lines):
        if "\n" in line or "\r" in line:
            raise CacheFileError("a line holds a line break")
        try:
            tree = ast.parse(line, mode="exec")
        except (SyntaxError, ValueError, RecursionError, MemoryError):
            raise CacheFileError("a line does not parse") from None
        if len(tree.body) != 1 or not isinstance(tree.body[0], ast.Assign):
            raise CacheFileError("a line is not one assignment")
        stmt = tree.body[0]
        if len(stmt.targets) != 1 or not isinstance(stmt.targets[0], ast.Name):
            raise CacheFileError("a line assigns something other than a name")
        target = stmt.targets[0].id
        if i >= first_out:
            if target != outs[i - first_out]:
                raise CacheFileError("the outputs are not assigned last, in order")
        elif not temp.match(target):
            raise CacheFileError(f"the temporary {target!r} does not have the prefix")
        _check_expr_tree(stmt.value, known, "line")
        known.add(target)
    return tuple(lines)
