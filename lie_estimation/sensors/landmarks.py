"""Known landmarks: the map (id -> position, YAML file) and the Cartesian measurement model y = (X·S)⁻¹·b.

The map file is the project's schema (``docs/eskf.md``)::

    frame_id: map
    landmarks:
      - {id: 1, position: [2.0, 0.0]}
      - {id: 2, position: [2.0, 1.0]}

with 2-D positions for SE(2) and 3-D ones for SE(3), all of one dimension. Large maps have two faster forms
(``docs/bag_schema.md``): the columnar YAML, ``ids: [...]`` with the positions flat, ``dim`` numbers per id::

    frame_id: map
    ids: [1, 2]
    positions: [2.0, 0.0, 2.0, 1.0]

and an ``.npz`` file (arrays ``ids`` (n,), ``positions`` (n, dim), optional ``frame_id``), chosen by its suffix.
:meth:`LandmarkMap.from_file` reads any of them (:meth:`from_yaml` too). A file in the canonical form that
:meth:`to_yaml` writes (one ``- {id: N, position: [x, y]}`` per line, plain decimal numbers), or a columnar one, is
read without building YAML nodes; anything else goes through PyYAML (libyaml's CSafeLoader when available). Every
path gives the same map. PyYAML is imported only when a file is read or written, so this module imports with
numpy alone.

The measurement model is paper eq. (95), y = X⁻¹·b + n, optionally through a static sensor extrinsic S (the
sensor's pose in the body frame): y = (X·S)⁻¹·b. Its Jacobian with respect to the local error of X is the chain
rule of the library's right Jacobians (paper eqs. 41a, 62, 65, 77),
H = J^{Y⁻¹·b}_{Y⁻¹} · J^{Y⁻¹}_{Y} · J^{X·S}_{X} with Y = X·S, never a formula written out per group.
"""

from __future__ import annotations

import gc
import re
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Optional, Union

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle

__all__ = ["LandmarkMap", "CartesianLandmarkModel", "observe"]

_MAX_ID = 2**32 - 1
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


def _fast_block(text: str, bulk: bool = True) -> Optional[dict]:
    """The parsed structure of a map in a canonical block form (``- {id: N, position: [x, y]}`` per line, or
    ``- id: N`` then ``  position: [x, y]``, as :meth:`LandmarkMap.to_yaml` writes), or None if the text is not
    exactly that."""
    frame_id = None
    seen_landmarks = False
    ids: list = []
    rows: list = []
    at = text.find("\nlandmarks:\n")
    if at >= 0 and bulk:  # most files: the whole list in one of the two layouts, numbers as to_yaml writes them
        columns = _canonical_entries(text[at + len("\nlandmarks:\n"):])
        if columns is not None:
            head = _fast_block(text[:at + len("\nlandmarks:\n")] + "- {id: 0, position: [0.0, 0.0]}\n", False)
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


def _fast_columnar(text: str) -> Optional[dict]:
    """The parsed structure of a columnar map whose ids/positions are flow lists of plain numbers, or None."""
    found = {key: _flow_list(text, key) for key in ("ids", "positions")}
    if None in found.values():
        return None
    ids = _numbers(found["ids"][2], np.int64)
    positions = _numbers(found["positions"][2], np.float64)
    if ids is None or positions is None:
        return None
    import yaml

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


def _loader(yaml: Any) -> Any:
    from ..io.yamlio import Loader  # the project's one loader: CSafeLoader when available, no duplicate keys

    return Loader


def _describe(entry: Any) -> str:
    text = repr(entry)
    return text if len(text) <= 80 else text[:77] + "..."


class LandmarkMap:
    """Landmark positions by integer id, in the frame ``frame_id`` (``map``), all of dimension 2 or 3.

    ``landmarks`` is a mapping id -> position, or an iterable of ``{"id": N, "position": [...]}`` entries (the YAML
    form) or of ``(id, position)`` pairs. Raises ValueError naming the offending entry for a duplicate or
    non-integer id, an id outside UINT32, a non-finite position or one whose dimension differs from the others.
    ``dim`` is inferred from the first entry unless given (required for an empty map).
    """

    __slots__ = ("frame_id", "dim", "_ids", "_positions", "_index", "_tuples")

    def __init__(
        self,
        landmarks: Union[Mapping[int, Any], Iterable[Any]],
        frame_id: str = "map",
        dim: Optional[int] = None,
    ) -> None:
        if not isinstance(frame_id, str) or not frame_id:
            raise ValueError(f"landmark map: frame_id must be a non-empty string, got {frame_id!r}")
        if dim is not None and dim not in (2, 3):
            raise ValueError(f"landmark map: dim must be 2 or 3, got {dim!r}")
        entries = list(landmarks.items()) if isinstance(landmarks, Mapping) else list(landmarks)
        ids: list[int] = []
        rows: list[tuple] = []
        first: dict[int, int] = {}
        for k, entry in enumerate(entries):
            where = f"landmark map: entry {k} ({_describe(entry)})"
            if isinstance(entry, Mapping):
                missing = [key for key in ("id", "position") if key not in entry]
                if missing:
                    raise ValueError(f"{where}: missing {', '.join(repr(m) for m in missing)}")
                lid, pos = entry["id"], entry["position"]
            else:
                try:
                    lid, pos = entry
                except (TypeError, ValueError):
                    raise ValueError(f"{where}: expected {{id: N, position: [...]}} or an (id, position) pair")
            if isinstance(lid, (bool, np.bool_)) or not isinstance(lid, (int, np.integer)):
                raise ValueError(f"{where}: id must be an integer, got {lid!r}")
            lid = int(lid)
            if not 0 <= lid <= _MAX_ID:
                raise ValueError(f"{where}: id {lid} is outside 0..{_MAX_ID} (UINT32)")
            if lid in first:
                raise ValueError(f"{where}: duplicate id {lid} (first at entry {first[lid]})")
            try:
                p = np.asarray(pos, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: position must be a list of numbers, got {pos!r}")
            if p.ndim != 1 or p.shape[0] not in (2, 3):
                raise ValueError(f"{where}: position must have 2 or 3 coordinates, got {pos!r}")
            if dim is None:
                dim = p.shape[0]
            elif p.shape[0] != dim:
                raise ValueError(f"{where}: position has {p.shape[0]} coordinates, the map has {dim}")
            if not np.isfinite(p).all():
                raise ValueError(f"{where}: position must be finite, got {pos!r}")
            first[lid] = k
            ids.append(lid)
            rows.append(tuple(p.tolist()))
        if dim is None:
            raise ValueError("landmark map: no landmarks, so no dimension (an empty LandmarkMap needs dim=2 or 3)")
        self._set(frame_id, int(dim), ids, rows)

    def _set(self, frame_id: str, dim: int, ids: list, rows: list, positions: Optional[np.ndarray] = None,
             index: Optional[dict] = None) -> None:
        """Fill the fields from checked ids (list of int) and rows (list of float tuples)."""
        self.frame_id: str = frame_id
        self.dim: int = dim
        self._ids = np.array(ids, dtype=np.int64)
        self._ids.setflags(write=False)
        if positions is None:
            positions = np.array(rows, dtype=np.float64).reshape(len(rows), self.dim)
        self._positions = positions
        self._positions.setflags(write=False)
        self._index = index if index is not None else {lid: i for i, lid in enumerate(ids)}
        # positions as float tuples: the filter's scalar path reads them without touching numpy
        self._tuples = dict(zip(ids, rows))

    @classmethod
    def from_arrays(cls, ids: Any, positions: Any, frame_id: str = "map") -> "LandmarkMap":
        """From columns: ``ids`` (n,) integers and ``positions`` (n, dim) or flat (n·dim,), dim 2 or 3.

        Checked as a whole (fast for large maps); on a failure the entries are checked one by one, so the error
        names the first bad entry exactly as the constructor's does.
        """
        if not isinstance(frame_id, str) or not frame_id:
            raise ValueError(f"landmark map: frame_id must be a non-empty string, got {frame_id!r}")
        ids_a = np.asarray(ids)
        pos_a = np.asarray(positions)
        n = ids_a.shape[0] if ids_a.ndim == 1 else -1
        if n <= 0:
            if ids_a.ndim != 1:
                raise ValueError(f"landmark map: ids must be a list of integers, got shape {ids_a.shape}")
            raise ValueError("landmark map: no landmarks")
        if pos_a.ndim == 1 and pos_a.shape[0] in (2 * n, 3 * n):
            pos_a = pos_a.reshape(n, pos_a.shape[0] // n)
        if pos_a.ndim != 2 or pos_a.shape[0] != n or pos_a.shape[1] not in (2, 3):
            raise ValueError(
                f"landmark map: {n} ids need positions of shape ({n}, 2) or ({n}, 3), or {2 * n} or {3 * n} "
                f"numbers flat; got shape {pos_a.shape}")
        ok = (ids_a.dtype.kind in "iu" and pos_a.dtype.kind in "iuf"
              and bool((ids_a >= 0).all()) and bool((ids_a <= _MAX_ID).all()))
        if ok:
            pos_f = np.array(pos_a, dtype=np.float64)  # a copy: the map's own, read-only
            ok = bool(np.isfinite(pos_f).all())
        if ok:
            ids_l = ids_a.astype(np.int64).tolist()
            index = {lid: i for i, lid in enumerate(ids_l)}
            ok = len(index) == n  # no duplicate id
        if not ok:  # the constructor names the first bad entry
            return cls(list(zip(ids_a.tolist(), pos_a.tolist())), frame_id=frame_id)
        out = cls.__new__(cls)
        gc_was = gc.isenabled()
        gc.disable()  # 10⁵ small tuples would trigger collections of objects that are all alive
        try:
            out._set(frame_id, int(pos_a.shape[1]), ids_l, list(map(tuple, pos_f.tolist())), pos_f, index)
        finally:
            if gc_was:
                gc.enable()
        return out

    # --- access ----------------------------------------------------------------------------------------------
    @property
    def ids(self) -> np.ndarray:
        """The ids (n,), in file order, read-only."""
        return self._ids

    @property
    def positions(self) -> np.ndarray:
        """The positions (n, dim), in the order of :attr:`ids`, read-only."""
        return self._positions

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, lid: Any) -> bool:
        return lid in self._tuples

    def __iter__(self) -> Iterator[int]:
        return iter(self._ids.tolist())

    def __getitem__(self, lid: int) -> np.ndarray:
        try:
            return np.array(self._tuples[lid])
        except KeyError:
            raise KeyError(f"landmark id {lid!r} is not in the map") from None

    def get(self, lid: Any) -> Optional[tuple]:
        """The position of ``lid`` as a tuple of floats, or None if the map does not have it."""
        return self._tuples.get(lid)

    def lookup(self, ids: Any) -> tuple[np.ndarray, np.ndarray]:
        """Positions (k, dim) of ``ids`` (k,) and a mask (k,) of the known ones (unknown rows are NaN)."""
        ids = np.asarray(ids).reshape(-1).tolist()
        out = np.full((len(ids), self.dim), np.nan)
        known = np.zeros(len(ids), dtype=bool)
        for i, lid in enumerate(ids):
            j = self._index.get(lid)
            if j is not None:
                out[i] = self._positions[j]
                known[i] = True
        return out, known

    def __eq__(self, other: Any) -> bool:
        return (
            isinstance(other, LandmarkMap)
            and self.frame_id == other.frame_id
            and self.dim == other.dim
            and np.array_equal(self._ids, other._ids)
            and np.array_equal(self._positions, other._positions)
        )

    def __repr__(self) -> str:
        return f"LandmarkMap({len(self)} landmarks, dim={self.dim}, frame_id={self.frame_id!r})"

    # --- files -----------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Any, source: str = "landmark map") -> "LandmarkMap":
        """From the parsed YAML structure ``{"frame_id": ..., "landmarks": [...]}`` (frame_id defaults to map)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: expected a mapping with 'frame_id' and 'landmarks', got {type(data).__name__}")
        if "_ids" in data:  # from _fast_block: already checked for form, the values still are
            ids, rows = data["_ids"], data["_rows"]
            try:
                if len({len(r) for r in rows}) != 1:  # mixed dimensions: the constructor says where
                    return cls(list(zip(ids, rows)), frame_id=data["frame_id"])
                return cls.from_arrays(ids, rows, frame_id=data["frame_id"])
            except ValueError as e:
                detail = str(e).removeprefix("landmark map: ")
                raise ValueError(f"{source}: {detail}") from None
        if "ids" in data or "positions" in data:
            return cls._from_columns(data, source)
        if "landmarks" not in data:
            raise ValueError(f"{source}: missing 'landmarks' (or the columnar 'ids' and 'positions')")
        entries = data["landmarks"]
        if entries is None:
            entries = []
        if not isinstance(entries, list):
            raise ValueError(f"{source}: 'landmarks' must be a list, got {type(entries).__name__}")
        if not entries:  # the constructor would ask for dim=, which a file cannot give
            raise ValueError(f"{source}: no landmarks (a map needs at least one; its positions give the map's "
                             "dimension). To run on odometry alone, give no map")
        frame_id = data.get("frame_id", "map")
        try:
            fast = _entry_columns(entries)
            if fast is not None:
                return cls.from_arrays(*fast, frame_id=frame_id)
            return cls(entries, frame_id=frame_id)
        except ValueError as e:
            detail = str(e).removeprefix("landmark map: ")
            raise ValueError(f"{source}: {detail}") from None

    @classmethod
    def _from_columns(cls, data: Mapping, source: str) -> "LandmarkMap":
        extra = sorted(set(data) - {"frame_id", "ids", "positions"})
        if extra:
            raise ValueError(f"{source}: unexpected key(s) {', '.join(map(repr, extra))} in a columnar map "
                             "(frame_id, ids, positions)")
        missing = [k for k in ("ids", "positions") if k not in data]
        if missing:
            raise ValueError(f"{source}: a columnar map needs 'ids' and 'positions'; missing {missing[0]!r}")
        ids, positions = data["ids"], data["positions"]
        for key, value in (("ids", ids), ("positions", positions)):
            if not isinstance(value, (list, np.ndarray)):
                raise ValueError(f"{source}: '{key}' must be a list, got {type(value).__name__}")
        if isinstance(ids, list) and any(isinstance(v, bool) or not isinstance(v, int) for v in ids):
            bad = next(v for v in ids if isinstance(v, bool) or not isinstance(v, int))
            raise ValueError(f"{source}: 'ids' must be integers, got {bad!r}")
        if isinstance(positions, list) and any(isinstance(v, bool) or not isinstance(v, (int, float))
                                               for v in positions):
            bad = next(v for v in positions if isinstance(v, bool) or not isinstance(v, (int, float)))
            raise ValueError(f"{source}: 'positions' must be numbers (flat, 2 or 3 per id), got {bad!r}")
        try:
            return cls.from_arrays(np.asarray(ids), np.asarray(positions), frame_id=data.get("frame_id", "map"))
        except (ValueError, OverflowError) as e:
            detail = str(e).removeprefix("landmark map: ")
            raise ValueError(f"{source}: {detail}") from None

    @classmethod
    def from_file(cls, path: Union[str, Path]) -> "LandmarkMap":
        """Read a map file, its form chosen by the suffix: ``.npz`` (:meth:`from_npz`), otherwise YAML
        (:meth:`from_yaml`, the block or the columnar schema)."""
        return cls.from_npz(path) if Path(path).suffix.lower() == ".npz" else cls.from_yaml(path)

    @classmethod
    def from_yaml(cls, path: Union[str, Path]) -> "LandmarkMap":
        """Read a map file (schemas in the module docstring; an ``.npz`` path is read as :meth:`from_npz`)."""
        path = Path(path)
        if path.suffix.lower() == ".npz":
            return cls.from_npz(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise FileNotFoundError(f"landmark map {path}: no such file") from None
        source = f"landmark map {path}"
        data = _fast_block(text)
        if data is None and "positions:" in text:
            data = _fast_columnar(text)
        if data is None:  # lazily: the package itself must import with numpy alone
            from ..io.yamlio import load_yaml

            data, _ = load_yaml(path, "landmark map")  # one line naming file, line and key on a YAML error
        return cls.from_dict(data, source=source)

    @classmethod
    def from_npz(cls, path: Union[str, Path]) -> "LandmarkMap":
        """Read an ``.npz`` map: arrays ``ids`` (n,) integers, ``positions`` (n, dim), optional ``frame_id``
        (a 0-d string array); no pickled objects are loaded."""
        path = Path(path)
        source = f"landmark map {path}"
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
        ids, positions = arrays["ids"], arrays["positions"]
        frame_id = str(arrays["frame_id"]) if "frame_id" in arrays else "map"
        if ids.dtype.kind not in "iu":
            raise ValueError(f"{source}: 'ids' must be integers, got dtype {ids.dtype}")
        if positions.dtype.kind not in "iuf":
            raise ValueError(f"{source}: 'positions' must be numbers, got dtype {positions.dtype}")
        try:
            return cls.from_arrays(ids, positions, frame_id=frame_id)
        except ValueError as e:
            raise ValueError(f"{source}: {str(e).removeprefix('landmark map: ')}") from None

    def to_npz(self, path: Union[str, Path]) -> None:
        """Write the map as an ``.npz`` (read back by :meth:`from_npz`/:meth:`from_file`: the same map)."""
        from ..io.atomic import atomic_open

        with atomic_open(path, "wb") as f:
            np.savez(f, ids=self._ids, positions=self._positions, frame_id=np.array(self.frame_id))

    def to_dict(self) -> dict:
        """The YAML structure of this map."""
        return {
            "frame_id": self.frame_id,
            "landmarks": [{"id": lid, "position": list(self._tuples[lid])} for lid in self._ids.tolist()],
        }

    def to_yaml(self, path: Union[str, Path], columnar: bool = False) -> None:
        """Write the map (floats in shortest round-trip form, so reading it back gives the same map); with
        ``columnar``, as ``ids: [...]`` and flat ``positions: [...]`` (the fast form for large maps).

        The block form is the layout PyYAML's dumper gives (``- id: N`` / ``  position: [x, y]``), written out
        directly: dumping 10⁵ entries through PyYAML takes longer than reading them.
        """
        import yaml

        frame = yaml.safe_dump(self.frame_id, default_flow_style=True).splitlines()[0]
        ids = self._ids.tolist()
        if columnar:
            nums = ", ".join(map(_yaml_float, self._positions.reshape(-1).tolist()))
            text = f"frame_id: {frame}\nids: [{', '.join(map(str, ids))}]\npositions: [{nums}]\n"
        else:
            text = f"frame_id: {frame}\nlandmarks:\n" + "".join(
                f"- id: {lid}\n  position: [{', '.join(map(_yaml_float, row))}]\n"
                for lid, row in zip(ids, self._positions.tolist()))
        from ..io.atomic import write_text

        write_text(path, text)


def _yaml_float(v: float) -> str:
    """Shortest round-trip text of a finite float that YAML 1.1 also reads as a float (as PyYAML writes it:
    1e-05 -> 1.0e-05)."""
    text = repr(v)
    if "." not in text and "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def _entry_columns(entries: list) -> Optional[tuple]:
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


# ----------------------------------------------------------------------------------------------------------------
# Measurement model
# ----------------------------------------------------------------------------------------------------------------
def pose_of(X: LieGroup, block: int) -> tuple[LieGroup, int]:
    """The pose block of a state (a Bundle's element ``block``, or X itself) and its tangent offset."""
    if isinstance(X, Bundle):
        elements = X.elements
        if not 0 <= block < len(elements):
            raise ValueError(f"pose_block {block} out of range for {type(X).__name__}")
        return elements[block], sum(t.DoF for t in type(X).types[:block])
    return X, 0


def observe(X: LieGroup, b: Any, extrinsic: Optional[LieGroup] = None) -> tuple[np.ndarray, np.ndarray]:
    """y = (X·S)⁻¹·b and H = ∂y/∂δx (local error of X), for a pose X (SE2/SE3) and points b (..., dim).

    Batches broadcast as in the library (one pose, many landmarks: y (k, dim), H (k, dim, DoF)).
    """
    Y, J_Y_X = (X, None) if extrinsic is None else X.compose(extrinsic, jacobians=True)[:2]
    Yi, J_Yi_Y = Y.inverse(jacobians=True)
    y, J_y_Yi, _ = Yi.act(b, jacobians=True)
    H = J_y_Yi @ J_Yi_Y
    if J_Y_X is not None:
        H = H @ J_Y_X
    return y, H


class CartesianLandmarkModel:
    """The measurement of a known landmark's position in the sensor frame, y = (X·S)⁻¹·b + n (eq. 95).

    ``extrinsic`` is the sensor's pose S in the body frame (None: the sensor is the body frame). For a Bundle
    state (pose with bias, say) the pose is block ``pose_block`` and H has zeros in the other blocks' columns.
    """

    def __init__(self, extrinsic: Optional[LieGroup] = None, pose_block: int = 0) -> None:
        if extrinsic is not None and (not isinstance(extrinsic, LieGroup) or extrinsic.shape != ()):
            raise TypeError("extrinsic must be a single group element (the sensor pose in the body frame)")
        self.extrinsic = extrinsic
        self.pose_block = int(pose_block)

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H): the expected measurement of the landmark at ``b`` and its Jacobian (dim, X.DoF)."""
        pose, offset = pose_of(X, self.pose_block)
        if self.extrinsic is not None and type(self.extrinsic) is not type(pose):
            raise TypeError(f"extrinsic is a {type(self.extrinsic).__name__}, the pose a {type(pose).__name__}")
        y, Hp = observe(pose, b, self.extrinsic)
        if pose is X:
            return y, Hp
        H = np.zeros(Hp.shape[:-1] + (X.DoF,))
        H[..., offset:offset + pose.DoF] = Hp
        return y, H
