"""Reading the project's YAML input files (replay/smooth parameters, landmark maps): one safe loader for all.

PyYAML's ``SafeLoader`` implements YAML 1.1, where ``1e-4`` (no dot) is a *string*; YAML 1.2, which users and
other tools write, reads it as a float. :class:`Loader` is a ``SafeLoader`` (libyaml's ``CSafeLoader`` when
installed: the same constructors, parsed in C) with the YAML 1.2 float resolver added, and it refuses duplicate
keys (YAML forbids them; PyYAML would silently keep the last). It never constructs Python objects: a
``!!python/...`` tag is an error like any other.

:func:`load_yaml` turns every failure into a :class:`YAMLInputError` (a ValueError) of one line naming the
file, the line and, when known, the top-level key; :func:`key_lines` gives the line of each top-level key so that
a caller validating the values can name the line too (:func:`located`).

The live node's ``--params-file`` reader (``nodes/params_files.py``) uses the same parser (:func:`compose`) and the
same duplicate-key check (:func:`first_duplicate_key`), with rcl's ``FILE:LINE`` messages.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, NamedTuple, Optional, Union

import yaml

__all__ = ["Loader", "YAMLInputError", "YAMLError", "DuplicateKey", "load_yaml", "located", "compose",
           "first_duplicate_key"]

try:  # libyaml: the same safe constructors, a C parser (maps can be large)
    _Base: type = yaml.CSafeLoader
except AttributeError:  # pragma: no cover - PyYAML built without libyaml
    _Base = yaml.SafeLoader


class Loader(_Base):  # type: ignore[misc,valid-type]
    """Safe loader with YAML 1.2 floats (``1e-4``, ``-2E+3``) and no duplicate keys."""


# YAML 1.2 core schema floats that PyYAML's 1.1 resolver misses: an exponent without a dot (1e-4, 5E3) or without
# a sign (1.5e3, .5e3). The other forms (1.0, 1.5e-3, .inf, .nan) keep PyYAML's resolver, which is tried first;
# its float constructor reads these ones with float().
Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


class YAMLInputError(ValueError):
    """A YAML input file that cannot be read; the message is one line: ``FILE, line N (key K): problem``."""

    def __init__(self, path: Union[str, Path], problem: str, line: Optional[int] = None,
                 key: Optional[str] = None) -> None:
        self.path, self.problem, self.line, self.key = str(path), problem, line, key
        super().__init__(f"{located(path, line, key)}: {problem}")


def located(path: Union[str, Path], line: Optional[int] = None, key: Optional[str] = None) -> str:
    """``FILE``, ``FILE, line N`` or ``FILE, line N (key K)``: where a problem in a YAML input is."""
    where = str(path)
    if line is not None:
        where += f", line {line}"
    if key is not None:
        where += f" (key {key})"
    return where


def _problem(err: yaml.YAMLError) -> str:
    text = getattr(err, "problem", None) or str(err)
    context = getattr(err, "context", None)
    if context and "python" not in text:
        text = f"{context}: {text}" if not text.startswith(context) else text
    return " ".join(str(text).split())


def _key_before(lines: list[str], line: int) -> Optional[str]:
    """The top-level key on or above 1-based ``line`` (for a syntax error, where there is no parsed tree)."""
    for text in reversed(lines[:line]):
        m = re.match(r"^([^\s#:'\"\-][^:#]*?)\s*:(\s|$)", text)
        if m:
            return m.group(1)
    return None


def load_yaml(path: Union[str, Path], what: str = "YAML file") -> tuple[Any, dict]:
    """(data, {top-level key: 1-based line}) of a YAML file, safely; every failure is a :class:`YAMLInputError`.

    ``what`` names the file's role in the messages of a missing or unreadable file ("parameter file", ...).
    An empty document is None.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}") from None
    except UnicodeDecodeError as err:
        raise YAMLInputError(path, f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    except IsADirectoryError:
        raise YAMLInputError(path, f"is a directory, not a {what}") from None
    loader = Loader(text)
    lines = text.splitlines()
    try:
        try:
            node = loader.get_single_node()
        except yaml.MarkedYAMLError as err:  # syntax: no tree yet, so take the key from the text
            # where the construct began (an unclosed bracket's line), else where the parser gave up
            mark = err.context_mark or err.problem_mark
            line = None if mark is None else mark.line + 1
            problem = _problem(err)
            if err.context_mark is not None and err.problem_mark is not None and \
                    err.problem_mark.line != err.context_mark.line:
                problem += f" (found on line {err.problem_mark.line + 1})"
            raise YAMLInputError(path, f"not valid YAML: {problem}", line,
                                 None if line is None else _key_before(lines, line)) from None
        except yaml.YAMLError as err:
            raise YAMLInputError(path, f"not valid YAML: {_problem(err)}") from None
        if node is None:
            return None, {}
        if not isinstance(node, yaml.MappingNode):
            return _construct(loader, node, path, node.start_mark.line + 1, None), {}
        data: dict = {}
        where: dict = {}
        for key_node, value_node in node.value:
            line = key_node.start_mark.line + 1
            key = _construct(loader, key_node, path, line, None)
            try:
                hash(key)
            except TypeError:
                raise YAMLInputError(path, "a mapping key must be a scalar", line) from None
            if key in data:
                raise YAMLInputError(path, f"duplicate key (first on line {where[key]})", line, str(key))
            data[key] = _construct(loader, value_node, path, line, str(key))
            where[key] = line
        return data, {str(k): v for k, v in where.items()}
    finally:
        loader.dispose()


def _construct(loader: Any, node: Any, path: Path, line: int, key: Optional[str]) -> Any:
    _check_duplicates(node, path, key)
    try:
        return loader.construct_object(node, deep=True)
    except yaml.MarkedYAMLError as err:  # an unknown tag (!!python/object ...) or a bad scalar
        mark = err.problem_mark or err.context_mark
        raise YAMLInputError(path, _problem(err), line if mark is None else mark.line + 1, key) from None
    except (yaml.YAMLError, ValueError, TypeError, OverflowError) as err:
        raise YAMLInputError(path, " ".join(str(err).split()), line, key) from None


def _check_duplicates(node: Any, path: Path, key: Optional[str]) -> None:
    """Refuse duplicate keys in nested mappings too."""
    dup = first_duplicate_key(node)
    if dup is not None:
        raise YAMLInputError(path, f"duplicate key {dup.key!r} (first on line {dup.first_line})", dup.line, key)


class DuplicateKey(NamedTuple):
    """A key repeated in one mapping: its text and the 1-based lines of the repetition and of the first one."""

    key: str
    line: int
    first_line: int


def first_duplicate_key(node: Any) -> Optional[DuplicateKey]:
    """The first key, in document order, that a mapping of the composed tree ``node`` repeats; None if none does.

    YAML forbids duplicates, but PyYAML (and rcl) silently keep the last value. Keys compare by their text (a
    non-scalar key by the text of its node's value); a mapping's keys are checked up to each value, then the value.
    """
    if isinstance(node, yaml.MappingNode):
        seen: dict = {}
        for k, v in node.value:
            text = k.value if isinstance(k, yaml.ScalarNode) else str(k.value)
            line = k.start_mark.line + 1
            if text in seen:
                return DuplicateKey(text, line, seen[text])
            seen[text] = line
            dup = first_duplicate_key(v)
            if dup is not None:
                return dup
    elif isinstance(node, yaml.SequenceNode):
        for item in node.value:
            dup = first_duplicate_key(item)
            if dup is not None:
                return dup
    return None


def compose(text: str) -> Any:
    """The composed node tree of the YAML ``text`` (None for an empty document), safely, with :class:`Loader`;
    a syntax error raises :class:`YAMLError` (PyYAML's, with ``problem_mark``)."""
    return yaml.compose(text, Loader=Loader)


YAMLError = yaml.YAMLError
"""PyYAML's error type (for callers that format syntax errors their own way)."""
