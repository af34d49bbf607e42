"""Landmark map files: the fast readers of the YAML forms, the ``.npz`` arrays, and the writer's text.

The schemas are in :mod:`lie_estimation.sensors.landmarks` (and ``docs/bag_schema.md``). A file in the canonical
block form (what :meth:`~lie_estimation.sensors.landmarks.LandmarkMap.to_yaml` writes), or a columnar one, is read
without building YAML nodes; anything else goes through PyYAML (:func:`lie_estimation.io.yamlio.load_yaml`). Every
path gives the same parsed structure. PyYAML is imported only when a file needs it, so this module imports with
numpy alone.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .atomic import atomic_open

__all__ = ["MAX_ID", "fast_block", "fast_columnar", "parse_map_text", "read_npz_arrays", "write_npz_arrays",
           "map_yaml_text", "yaml_float", "entry_columns"]

MAX_ID = 2**32 - 1
"""Ids travel as UINT32 in the landmark PointCloud2 (``docs/eskf.md``)."""


# Plain decimal numbers only: every one reads as the same float in YAML 1.1 (PyYAML) and in Python; anything
# else (hex, octal, 1_000, .inf, a tag, a comment) leaves the file to PyYAML.
_NUM = r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+(?:[eE][-+][0-9]+)?)?"  # YAML 1.1: an exponent needs the "." and a sign
_ID = r"(?:0|[1-9][0-9]*)"
_POSITION = rf"position: \[({_NUM}), ({_NUM})(?:, ({_NUM}))?\][ \t]*"
_BLOCK_LINE = re.compile(rf"- \{{id: ({_ID}), {_POSITION}\}}[ \t]*")  # - {id: 1, position: [x, y]}
_ID_LINE = re.compile(rf"- id: ({_ID})[ \t]*")                          # - id: 1
_POSITION_LINE = re.compile(rf"  {_POSITION}")                          #   position: [x, y]
_BODY = {  # a whole landmark list in one of the two layouts
    "- id: ": re.compile(rf"(?:- id: {_ID}\n  position: \[{_NUM}, {_NUM}(?:, {_NUM})?\]\n)*"),
    "- {id: ": re.compile(rf"(?:- \{{id: {_ID}, position: \[{_NUM}, {_NUM}(?:, {_NUM})?\]\}}\n)*"),
}
_HEADER_LINE = re.compile(r"(frame_id|landmarks):[ \t]*([A-Za-z_][A-Za-z0-9_/]*)?[ \t]*")
_YAML_WORDS = {"null", "true", "false", "yes", "no", "on", "off"}  # plain scalars PyYAML does not read as str
# A flat list of numbers: these characters only, and no number with a leading zero (017 is octal in YAML 1.1).
_NUMBER_CHARS = re.compile(r"[0-9eE.,+\- \t\r\n]*")


def _row(x: str, y: str, z: Optional[str]) -> tuple:
    return (float(x), float(y)) if z is None else (float(x), float(y), float(z))


def fast_block(text: str, bulk: bool = True) -> Optional[dict]:
    """The parsed structure of a map in a canonical block form (``- {id: N, position: [x, y]}`` per line, or
    ``- id: N`` then ``  position: [x, y]``, as :meth:`~lie_estimation.sensors.landmarks.LandmarkMap.to_yaml`
    writes), or None if the text is not exactly that."""
    frame_id = None
    seen_landmarks = False
    ids: list = []
    rows: list = []
    at = text.find("\nlandmarks:\n")
    if at >= 0 and bulk:  # most files: the whole list in one of the two layouts, numbers as to_yaml writes them
        columns = _canonical_entries(text[at + len("\nlandmarks:\n"):])
        if columns is not None:
            head = fast_block(text[:at + len("\nlandmarks:\n")] + "- {id: 0, position: [0.0, 0.0]}\n", False)
            if head is None:
                return None
            return {"frame_id": head["frame_id"], "_ids": columns[0], "_rows": columns[1]}
    lines = iter(text.splitlines())
    for line in lines:
        if not line or line.startswith("#") or line.isspace():
            continue
        if seen_landmarks and line.startswith("- "):
            m = _BLOCK_LINE.fullmatch(line)
            if m is not None:
                lid, x, y, z = m.groups()
            else:
                m = _ID_LINE.fullmatch(line)
                p = _POSITION_LINE.fullmatch(next(lines, ""))
                if m is None or p is None:
                    return None
                (lid,), (x, y, z) = m.groups(), p.groups()
            ids.append(int(lid))
            rows.append(_row(x, y, z))
            continue
        m = _HEADER_LINE.fullmatch(line)
        if m is None:
            return None
        key, value = m.groups()
        if key == "frame_id":
            if frame_id is not None or value is None or value.lower() in _YAML_WORDS:
                return None
            frame_id = value
        else:
            if seen_landmarks or value is not None:
                return None
            seen_landmarks = True
    if not seen_landmarks or not ids:
        return None
    return {"frame_id": frame_id or "map", "_ids": ids, "_rows": rows}


def _canonical_entries(body: str) -> Optional[tuple[list, list]]:
    """(ids, rows) of a landmark list written as ``to_yaml`` (or ``localisation simulate``) writes it: every entry
    in one of the two layouts, every number a plain decimal that YAML 1.1 reads as the same int or float as
    Python does (checked by one regular expression over the whole list), or None. The numbers are then read in
    bulk."""
    if body.startswith("- id: "):
        key, n = "- id: ", body.count("- id: ")
        flat = body.replace("- id: ", "").replace("\n  position: [", ",").replace("]\n", ",")
    elif body.startswith("- {id: "):
        key, n = "- {id: ", body.count("- {id: ")
        flat = body.replace("- {id: ", "").replace(", position: [", ",").replace("]}\n", ",")
    else:
        return None
    if _BODY[key].fullmatch(body) is None:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            values = np.fromstring(flat, dtype=np.float64, sep=",")
        except (DeprecationWarning, ValueError):  # pragma: no cover - the expression admits numbers only
            return None
    if n == 0 or values.shape[0] not in (3 * n, 4 * n):  # mixed dimensions: the line reader says where
        return None
    table = values.reshape(n, -1)
    # ids are exact in float64 up to 2^53; larger ones are refused later as outside UINT32 either way
    return table[:, 0].astype(np.int64).tolist(), list(map(tuple, table[:, 1:].tolist()))


def _flow_list(text: str, key: str) -> Optional[tuple[int, int, str]]:
    """(start, end, inside) of the one top-level ``key: [...]`` in ``text``, or None."""
    head = f"{key}:"
    at = 0 if text.startswith(head) else text.find("\n" + head)
    if at < 0 or text.find("\n" + head, at + 1) >= 0:
        return None
    start = at if at == 0 else at + 1
    open_ = text.find("[", start)
    if open_ < 0 or text[start + len(head):open_].strip():
        return None
    close = text.find("]", open_)
    if close < 0:
        return None
    return start, close + 1, text[open_ + 1:close]


def _numbers(inner: str, dtype: type) -> Optional[np.ndarray]:
    """The comma-separated numbers of a flow list's inside, or None if it is anything but plain numbers."""
    if _NUMBER_CHARS.fullmatch(inner) is None:
        return None
    if not inner.strip():
        return np.zeros(0, dtype)
    raw = np.frombuffer(inner.encode("ascii"), np.uint8)
    digit = (raw >= 48) & (raw <= 57)
    e = (raw == 101) | (raw == 69)
    starts = np.ones(raw.shape[0], dtype=bool)  # a "0" here begins a number: not after a digit, ".", "e", "E"
    starts[1:] = ~(digit[:-1] | (raw[:-1] == 46) | e[:-1])
    starts[2:] &= ~(((raw[1:-1] == 43) | (raw[1:-1] == 45)) & e[:-2])  # nor the exponent's digits: 1e-05
    if ((raw[:-1] == 48) & digit[1:] & starts[:-1]).any():  # 017: octal in YAML 1.1
        return None
    n = inner.count(",") + (0 if inner.rstrip().endswith(",") else 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # fromstring warns, and stops, at the first token it cannot read
        try:
            values = np.fromstring(inner, dtype=dtype, sep=",")
        except (DeprecationWarning, ValueError):
            return None
    return values if values.shape[0] == n else None


def _loader(yaml: Any) -> Any:
    """The project's one loader (CSafeLoader when available, no duplicate keys); a hook the tests replace."""
    from .yamlio import Loader  # deferred: yaml

    return Loader


def fast_columnar(text: str) -> Optional[dict]:
    """The parsed structure of a columnar map whose ids/positions are flow lists of plain numbers, or None."""
    found = {key: _flow_list(text, key) for key in ("ids", "positions")}
    if None in found.values():
        return None
    ids = _numbers(found["ids"][2], np.int64)
    positions = _numbers(found["positions"][2], np.float64)
    if ids is None or positions is None:
        return None
    import yaml  # deferred: yaml (only a columnar file needs it, for its other keys)

    rest = text
    for start, end, _ in sorted(found.values(), reverse=True):
        rest = rest[:start] + rest[end:]
    try:
        data = yaml.load(rest, Loader=_loader(yaml))
    except yaml.YAMLError:
        return None
    if data is None:
        data = {}
    if not isinstance(data, dict) or "ids" in data or "positions" in data:
        return None
    data = dict(data)
    data["ids"], data["positions"] = ids, positions
    return data


def yaml_float(v: float) -> str:
    """Shortest round-trip text of a finite float that YAML 1.1 also reads as a float (as PyYAML writes it:
    1e-05 -> 1.0e-05)."""
    text = repr(v)
    if "." not in text and "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def entry_columns(entries: list) -> Optional[tuple]:
    """(ids, positions) of YAML entries that are all exactly ``{id: int, position: [numbers]}`` of one length,
    else None (the constructor then checks them one by one)."""
    ids: list = []
    rows: list = []
    try:
        for e in entries:
            if type(e) is not dict or len(e) != 2:
                return None
            lid, pos = e["id"], e["position"]
            if type(lid) is not int or type(pos) is not list:
                return None
            ids.append(lid)
            rows.append(pos)
    except KeyError:
        return None
    if not ids or len({len(r) for r in rows}) != 1:
        return None
    for r in rows:
        for v in r:
            if type(v) is not float and type(v) is not int:
                return None
    return ids, rows


def parse_map_text(text: str, path: Path) -> Any:
    """The parsed structure of a YAML map file's ``text``: the fast block or columnar reader, else PyYAML (one
    line naming file, line and key on a YAML error)."""
    data = fast_block(text)
    if data is None and "positions:" in text:
        data = fast_columnar(text)
    if data is None:
        from .yamlio import load_yaml  # deferred: yaml

        data, _ = load_yaml(path, "landmark map")
    return data


def read_npz_arrays(path: Path, source: str) -> dict:
    """The arrays of an ``.npz`` map, checked for names (``ids``, ``positions``, optional ``frame_id``); no pickled
    objects are loaded. ValueError (FileNotFoundError) starting with ``source``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"{source}: no such file") from None
    except (OSError, EOFError, ValueError) as e:  # not a zip, truncated, a pickled object array, ...
        raise ValueError(f"{source}: not a readable .npz file ({e})") from None
    missing = [k for k in ("ids", "positions") if k not in arrays]
    if missing:
        raise ValueError(f"{source}: missing array {missing[0]!r} (needs ids, positions)")
    extra = sorted(set(arrays) - {"ids", "positions", "frame_id"})
    if extra:
        raise ValueError(f"{source}: unexpected array(s) {', '.join(map(repr, extra))}")
    return arrays


def write_npz_arrays(path: Any, **arrays: np.ndarray) -> None:
    """Write ``arrays`` as an ``.npz`` file, atomically."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def map_yaml_text(frame_id: str, ids: list, positions: np.ndarray, columnar: bool) -> str:
    """The text of a map file (block form, or columnar ``ids``/``positions``), floats in shortest round-trip form."""
    import yaml  # deferred: yaml (writing a map)

    frame = yaml.safe_dump(frame_id, default_flow_style=True).splitlines()[0]
    if columnar:
        nums = ", ".join(map(yaml_float, positions.reshape(-1).tolist()))
        text = f"frame_id: {frame}\nids: [{', '.join(map(str, ids))}]\npositions: [{nums}]\n"
    else:
        text = f"frame_id: {frame}\nlandmarks:\n" + "".join(
            f"- id: {lid}\n  position: [{', '.join(map(yaml_float, row))}]\n"
            for lid, row in zip(ids, positions.tolist()))
    return text
