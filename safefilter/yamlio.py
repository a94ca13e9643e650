"""Safe, strict reading of YAML experiment files.

Only plain YAML data is read (mappings, lists, strings, numbers, booleans,
null, dates): the loader derives from :class:`yaml.SafeLoader`, so tags such as
``!!python/object`` are refused.  On top of that it

* refuses documents larger than :data:`MAX_YAML_BYTES`,
* refuses alias bombs ("billion laughs"): at most :data:`MAX_ALIASES` aliases,
  and at most :data:`MAX_YAML_NODES` nodes once every alias is expanded (the
  count is done on the composed node graph, before any Python object is built),
  and recursive aliases,
* refuses duplicate mapping keys, naming the key and both lines,
* turns every value the safe constructors cannot build (``2001-13-45``, hour 25,
  ``!!int abc``, ``!!bool maybe``, an integer of more digits than Python converts)
  into a :class:`~safefilter.errors.ConfigError` naming the key, the value and its
  line, instead of the constructor's exception,
* reads only regular files (a FIFO or a device is refused before it is opened, so
  it cannot block or stream without end),
* reports every problem as a one-line :class:`~safefilter.errors.ConfigError`
  (``"could not read YAML: <problem> at line L, column C"``) keyed by the file
  name.
"""

from __future__ import annotations

import os
import re
import stat
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from safefilter.errors import ConfigError

__all__ = [
    "MAX_YAML_BYTES",
    "MAX_ALIASES",
    "MAX_YAML_NODES",
    "MAX_INT_DIGITS",
    "StrictSafeLoader",
    "load_yaml",
    "load_yaml_text",
    "load_config_mapping",
]

#: Largest accepted document, in bytes (UTF-8 for text input).
MAX_YAML_BYTES = 1_000_000
#: Largest number of aliases (``*name``) in one document.
MAX_ALIASES = 100
#: Largest number of nodes of a document with every alias expanded.
MAX_YAML_NODES = 100_000
#: Longest integer literal (characters), below the 4300 digits Python converts; the
#: config layer refuses magnitudes above 1e15 anyway, naming the key.
MAX_INT_DIGITS = 4000

_MERGE_TAG = "tag:yaml.org,2002:merge"

#: Floats of YAML 1.2 that YAML 1.1 reads as strings: an exponent without a dot
#: (``1e3``, ``-2E-5``), read as numbers here so ``t_final: 1e3`` means 1000.0.
_FLOAT_12 = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


class StrictSafeLoader(yaml.SafeLoader):
    """:class:`yaml.SafeLoader` that limits aliases and rejects duplicate keys.

    Parameters
    ----------
    stream : str or bytes
        The document.
    """

    def __init__(self, stream: str | bytes) -> None:
        super().__init__(stream)
        self.alias_count = 0
        self._key_of: dict[int, str] = {}  # id(value node) -> its mapping key, for messages

    def construct_object(self, node: Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (yaml.YAMLError, ConfigError, RecursionError):
            raise
        except Exception as exc:  # a safe constructor failed on a bad scalar
            raise self._value_error(node, exc) from None

    def _value_error(self, node: Node, exc: Exception) -> ConfigError:
        mark = node.start_mark
        key = self._key_of.get(id(node))
        tag = str(node.tag).replace("tag:yaml.org,2002:", "!!")
        raw = node.value if isinstance(node, ScalarNode) else f"<{type(node).__name__}>"
        raw_text = str(raw)
        shown = repr(raw_text if len(raw_text) <= 40 else raw_text[:37] + "...")
        if len(raw_text) > 40:
            shown += f" ({len(raw_text)} characters)"
        reason = _one_line(exc) or type(exc).__name__
        if isinstance(exc, ValueError) and "digits" in reason and "characters" not in reason:
            reason = "too many digits"
        elif not isinstance(exc, (ValueError, OverflowError)):  # KeyError, AttributeError ...
            reason = f"not a valid {tag} value"
        where = f"{key}: " if key else ""
        return ConfigError(
            f"could not read YAML: {where}cannot build {tag} from {shown} ({reason}) "
            f"at line {mark.line + 1}, column {mark.column + 1}"
        )

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        if self.check_event(yaml.AliasEvent):
            self.alias_count += 1
            if self.alias_count > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise ConfigError(
                    f"YAML aliases expand too much: more than {MAX_ALIASES} aliases "
                    f"(at line {mark.line + 1}, column {mark.column + 1})"
                )
        return super().compose_node(parent, index)

    def construct_yaml_int(self, node: ScalarNode) -> int:
        text = str(node.value)
        if len(text) > MAX_INT_DIGITS:
            raise ValueError(f"an integer of {len(text)} characters, at most {MAX_INT_DIGITS}")
        return super().construct_yaml_int(node)

    def construct_sequence(self, node: SequenceNode, deep: bool = False) -> list[Any]:
        parent = self._key_of.get(id(node))
        if parent is not None and isinstance(node, SequenceNode):
            for i, item in enumerate(node.value):
                self._key_of.setdefault(id(item), f"{parent}[{i}]")
        return super().construct_sequence(node, deep=deep)

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, value_node in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue  # merge keys may be overridden on purpose
                key = self.construct_object(key_node, deep=True)
                if isinstance(key_node, ScalarNode):
                    parent = self._key_of.get(id(node))
                    name = _one_line(key_node.value)[:60]
                    self._key_of[id(value_node)] = f"{parent}.{name}" if parent else name
                try:
                    seen = first_line.get(key)
                except TypeError:
                    continue  # unhashable key: the base class reports it
                line = key_node.start_mark.line + 1
                if seen is not None:
                    raise ConfigError(
                        f"duplicate key {key!r} at line {line} (first given at line {seen})"
                    )
                first_line[key] = line
        return super().construct_mapping(node, deep=deep)


StrictSafeLoader.add_constructor("tag:yaml.org,2002:int", StrictSafeLoader.construct_yaml_int)
StrictSafeLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def _expanded_size(root: Node) -> int:
    """Number of nodes of ``root`` with every alias expanded.

    Raises ConfigError when it exceeds :data:`MAX_YAML_NODES` or the graph has a
    cycle.  Shared (aliased) nodes are sized once and memoised, so this costs
    time proportional to the number of distinct nodes.
    """
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node: Node) -> int:
        key = id(node)
        known = sizes.get(key)
        if known is not None:
            return known
        if key in active:
            mark = node.start_mark
            raise ConfigError(
                f"YAML aliases expand too much: recursive alias at line {mark.line + 1}, "
                f"column {mark.column + 1}"
            )
        total = 1
        if isinstance(node, SequenceNode):
            active.add(key)
            for item in node.value:
                total += size(item)
                if total > MAX_YAML_NODES:
                    break
            active.discard(key)
        elif isinstance(node, MappingNode):
            active.add(key)
            for k, v in node.value:
                total += size(k) + size(v)
                if total > MAX_YAML_NODES:
                    break
            active.discard(key)
        if total > MAX_YAML_NODES:
            raise ConfigError(
                f"YAML aliases expand too much: the document has more than "
                f"{MAX_YAML_NODES} nodes once aliases are expanded"
            )
        sizes[key] = total
        return total

    assert isinstance(root, (ScalarNode, SequenceNode, MappingNode))
    return size(root)


def _yaml_error(exc: yaml.YAMLError, where: str) -> ConfigError:
    if isinstance(exc, yaml.MarkedYAMLError):
        problem = exc.problem or exc.context or "invalid YAML"
        if isinstance(exc, yaml.constructor.ConstructorError) and problem.startswith(
            "could not determine a constructor for the tag"
        ):
            tag = problem.split("tag", 1)[1].strip().replace("tag:yaml.org,2002:", "!!")
            problem = f"the tag {tag} is not allowed (only plain YAML data is read)"
        mark = exc.problem_mark or exc.context_mark
        message = f"could not read YAML: {_one_line(problem)}"
        if mark is not None:
            message += f" at line {mark.line + 1}, column {mark.column + 1}"
        return ConfigError(message, key=where)
    return ConfigError(f"could not read YAML: {_one_line(exc)}", key=where)


def _load(stream: str | bytes, where: str) -> Any:
    size = len(stream.encode("utf-8")) if isinstance(stream, str) else len(stream)
    if size > MAX_YAML_BYTES:
        raise ConfigError(
            f"YAML document is too large ({size} bytes, at most {MAX_YAML_BYTES})", key=where
        )
    try:
        loader = StrictSafeLoader(stream)
    except yaml.YAMLError as exc:  # e.g. a NUL byte: the reader refuses the stream at once
        raise _yaml_error(exc, where) from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node)
        return loader.construct_document(node)
    except ConfigError as exc:
        if exc.key is None:
            raise ConfigError(exc.reason, key=where) from None
        raise
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, where) from None
    except RecursionError:
        raise ConfigError(
            "could not read YAML: the document is nested too deeply", key=where
        ) from None
    finally:
        loader.dispose()


def load_yaml_text(text: str, where: str = "<string>") -> Any:
    """Read one YAML document from a string.

    Parameters
    ----------
    text : str
        The document.
    where : str, optional
        Name of the source, used as the key of errors.

    Returns
    -------
    Any
        Plain data: dict, list, str, int, float, bool, None, dates.

    Raises
    ------
    ConfigError
        If the document is too large, malformed, uses non-standard tags, has
        duplicate keys, or its aliases expand too much.
    """
    if not isinstance(text, str):
        raise ConfigError(f"expected YAML text as str, got {type(text).__name__}", key=where)
    return _load(text, where)


def load_yaml(source: str | os.PathLike[str], *, is_text: bool = False) -> Any:
    """Read one YAML document from a file (or from text).

    Parameters
    ----------
    source : str or os.PathLike
        Path of the file, or the document itself when ``is_text`` is true.
    is_text : bool, optional
        Treat ``source`` as YAML text instead of a path.

    Returns
    -------
    Any
        Plain data, see :func:`load_yaml_text`.

    Raises
    ------
    ConfigError
        If the file does not exist or cannot be read, or for any reason listed
        in :func:`load_yaml_text`.
    """
    if is_text:
        return load_yaml_text(str(source))
    path = os.fspath(source)
    shown = path if path.isprintable() and path.strip() == path and path else repr(path)
    try:
        # never open a FIFO, socket or device: open() of a FIFO blocks until a writer
        # comes, and a device may stream without end
        if not stat.S_ISREG(os.stat(path).st_mode):
            if os.path.isdir(path):
                raise ConfigError(f"not a file: {shown} is a directory")
            raise ConfigError(f"not a regular file (a FIFO, socket or device): {shown}")
        flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
        fd = os.open(path, flags)
        with os.fdopen(fd, "rb") as handle:
            if not stat.S_ISREG(os.fstat(handle.fileno()).st_mode):  # swapped since the check
                raise ConfigError(f"not a regular file: {shown}")
            data = handle.read(MAX_YAML_BYTES + 1)
    except ConfigError:
        raise
    except FileNotFoundError:
        raise ConfigError(f"file not found: {shown}") from None
    except IsADirectoryError:
        raise ConfigError(f"not a file: {shown}") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise ConfigError(
            f"could not read file {shown}: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    if len(data) > MAX_YAML_BYTES:
        raise ConfigError(f"YAML file is too large (more than {MAX_YAML_BYTES} bytes)", key=path)
    return _load(data, path)


def load_config_mapping(path: str | os.PathLike[str], *, is_text: bool = False) -> dict[str, Any]:
    """Read a YAML experiment file whose top level must be a mapping.

    Parameters
    ----------
    path : str or os.PathLike
        Path of the file (or the text itself when ``is_text`` is true).
    is_text : bool, optional
        Treat ``path`` as YAML text.

    Returns
    -------
    dict
        The top-level mapping; its keys are strings.

    Raises
    ------
    ConfigError
        If the file cannot be read (see :func:`load_yaml`), is empty, its top
        level is not a mapping, or a top-level key is not a string.
    """
    data = load_yaml(path, is_text=is_text)
    where = "<string>" if is_text else os.fspath(path)
    if data is None:
        raise ConfigError("the YAML document is empty; expected a mapping of keys", key=where)
    if not isinstance(data, dict):
        raise ConfigError(
            f"the top level of the YAML document must be a mapping (key: value lines), "
            f"got {type(data).__name__}",
            key=where,
        )
    for key in data:
        if not isinstance(key, str):
            raise ConfigError(
                f"top-level keys must be strings, got {type(key).__name__} {key!r}", key=where
            )
    return data
