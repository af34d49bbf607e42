"""The node's ROS arguments read before rcl parses them: ``--params-file`` files and ``-p NAME:=VALUE`` values.

rcl's own errors for a missing or malformed file are a traceback-shaped RCLError without the line, and it resolves
a duplicate key silently to its last value; :func:`check_ros_arguments` reads every file and value first, with
the library's YAML reader (:mod:`lie_estimation.io.yamlio`: the same parser and the same duplicate-key check as
the ``--params`` files), and fails with one :class:`ArgumentError` line naming the file and line.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, Optional, Sequence

import yaml

from lie_estimation.io import yamlio

__all__ = ["ArgumentError", "ParamsFile", "read_params_file", "check_ros_arguments"]


class ArgumentError(ValueError):
    """A ROS argument the node cannot start with (a params file missing, unreadable or malformed, a bad ``-p``);
    the message is one line naming the file (and line) or the argument."""


_VALUE_OPTIONS = {"-r", "--remap", "-p", "--param", "--params-file", "-e", "--enclave", "--log-level",
                  "--log-config-file", "--log-file-name"}


@dataclasses.dataclass(frozen=True)
class ParamsFile:
    """A params file as read by :func:`check_ros_arguments`: ``sections`` maps each node name it has a
    ``ros__parameters`` block for (``/localisation``, ``/**``, ``/ns/*``) to that block's parameter names."""

    path: str
    sections: dict

    def sections_for(self, fqn: str) -> list[str]:
        """The section names that apply to the node ``fqn`` (rcl's rule: ``/*`` one name, ``/**`` any)."""
        return [s for s in self.sections if re.fullmatch(s.replace("/*", r"(/\w+)"), fqn)]


def _yaml_error(where: str, err: Exception) -> ArgumentError:
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err)
    at = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark is not None else where
    return ArgumentError(f"{at}: not valid YAML: {' '.join(str(problem).split())}")


def _compose(text: str, where: str) -> Any:
    try:
        return yamlio.compose(text)
    except yamlio.YAMLError as err:
        raise _yaml_error(where, err) from None


def _sections(node: Any, path: tuple, sections: dict, into: Optional[list]) -> None:
    """Collect the parameter names of each ``ros__parameters`` block of ``node`` (a composed YAML node) under its
    node name."""
    if not isinstance(node, yaml.MappingNode):  # a parameter's value (inside ros__parameters)
        if into is not None:
            into.append(".".join(path))
        return
    for key_node, value_node in node.value:
        key = key_node.value if isinstance(key_node, yaml.ScalarNode) else str(key_node.value)
        if into is not None:
            _sections(value_node, path + (key,), sections, into)
        elif key == "ros__parameters":
            names = sections.setdefault("/" + "/".join(p.strip("/") for p in path).lstrip("/"), [])
            _sections(value_node, (), sections, names)
        else:
            _sections(value_node, path + (key,), sections, None)


def read_params_file(path: str) -> ParamsFile:
    """Read a ``--params-file`` as rcl would, but fail with one line naming the file (and line) when it is
    missing, unreadable or not YAML, or when a mapping repeats a key (rcl keeps the last value silently)."""
    p = Path(path)
    if not p.exists():
        raise ArgumentError(f"params file not found: {path}")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise ArgumentError(f"cannot read params file {path}: {reason}") from None
    root = _compose(text, path)
    sections: dict = {}
    if root is not None:
        dup = yamlio.first_duplicate_key(root)
        if dup is not None:
            raise ArgumentError(f"{path}:{dup.line}: duplicate key '{dup.key}' (first on line {dup.first_line}): rcl "
                                "would silently use the last value; keep one")
        _sections(root, (), sections, None)
    return ParamsFile(path, sections)


def _ros_arguments(argv: Sequence[str]) -> list[tuple[str, str]]:
    """(option, value) of every ``--params-file`` and ``-p``/``--param`` inside ``--ros-args`` blocks."""
    out, inside, i = [], False, 0
    while i < len(argv):
        a = argv[i]
        if a == "--ros-args":
            inside = True
        elif a == "--" and inside:
            inside = False
        elif inside and a in _VALUE_OPTIONS:
            if i + 1 < len(argv) and a in ("--params-file", "-p", "--param"):
                out.append((a, argv[i + 1]))
            i += 1
        i += 1
    return out


def check_ros_arguments(argv: Sequence[str]) -> list[ParamsFile]:
    """Check the ``--params-file`` files and ``-p NAME:=VALUE`` values of ``argv`` before ``rclpy.init`` parses
    them (rcl's own errors are a traceback-shaped RCLError without the line); returns the files read.

    Raises :class:`ArgumentError` with one line naming the file and line, or the ``-p`` argument.
    """
    files = []
    for option, value in _ros_arguments(argv):
        if option == "--params-file":
            files.append(read_params_file(value))
            continue
        name, sep, text = value.partition(":=")
        if not sep or not name:
            raise ArgumentError(f"{option} {value}: expected NAME:=VALUE")
        _compose(text, f"{option} {value}")
    return files
