"""Known landmarks: the map (id -> position) in the frame ``map``, and its files.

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

an empty map says its dimension (``dim: 2`` or ``dim: 3``, with ``landmarks: []``; what live mapping writes before
it has mapped anything), and an ``.npz`` file (arrays ``ids`` (n,), ``positions`` (n, dim), optional
``frame_id``), chosen by its suffix.
:meth:`LandmarkMap.from_file` reads any of them (:meth:`from_yaml` too). A file in the canonical form that
:meth:`to_yaml` writes (one ``- {id: N, position: [x, y]}`` per line, plain decimal numbers), or a columnar one, is
read without building YAML nodes (the readers are in :mod:`lie_estimation.io.map_files`); anything else goes through
PyYAML (libyaml's CSafeLoader when available). Every path gives the same map. PyYAML is imported only when a file
is read or written, so this module imports with numpy alone.

The Cartesian measurement model y = (X·S)⁻¹·b (paper eq. 95) is in :mod:`lie_estimation.sensors.cartesian`; its
names are re-exported here for the deprecated ``lie_estimation.landmarks``.
"""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Optional, Union

import numpy as np

from ..io.atomic import write_text
from ..io.map_files import MAX_ID, entry_columns, map_yaml_text, parse_map_text, read_npz_arrays, write_npz_arrays
from .cartesian import CartesianLandmarkModel, observe  # re-exported for lie_estimation.landmarks (deprecated)

__all__ = ["LandmarkMap", "CartesianLandmarkModel", "observe"]  # the model names: for the deprecated alias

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
            if not 0 <= lid <= MAX_ID:
                raise ValueError(f"{where}: id {lid} is outside 0..{MAX_ID} (UINT32)")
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
              and bool((ids_a >= 0).all()) and bool((ids_a <= MAX_ID).all()))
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
        if "_ids" in data:  # from io.map_files.fast_block: already checked for form, the values still are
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
        frame_id = data.get("frame_id", "map")
        if not entries:  # no positions to give the dimension: an empty map file says it (`dim: 2` or `dim: 3`)
            dim = data.get("dim")
            if isinstance(dim, int) and not isinstance(dim, bool) and dim in (2, 3):
                return cls([], frame_id=frame_id, dim=dim)
            raise ValueError(f"{source}: no landmarks (a map needs at least one, or, empty, the key 'dim: 2' or "
                             "'dim: 3' for its dimension). To run on odometry alone, give no map")
        try:
            fast = entry_columns(entries)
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
        return cls.from_dict(parse_map_text(text, path), source=f"landmark map {path}")

    @classmethod
    def from_npz(cls, path: Union[str, Path]) -> "LandmarkMap":
        """Read an ``.npz`` map: arrays ``ids`` (n,) integers, ``positions`` (n, dim), optional ``frame_id``
        (a 0-d string array); no pickled objects are loaded."""
        path = Path(path)
        source = f"landmark map {path}"
        arrays = read_npz_arrays(path, source)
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
        write_npz_arrays(path, ids=self._ids, positions=self._positions, frame_id=np.array(self.frame_id))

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
        write_text(path, map_yaml_text(self.frame_id, self._ids.tolist(), self._positions, columnar))
