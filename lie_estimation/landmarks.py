"""Known landmarks: the map (id -> position, YAML file) and the Cartesian measurement model y = (X·S)⁻¹·b.

The map file is the project's schema (``docs/eskf.md``)::

    frame_id: map
    landmarks:
      - {id: 1, position: [2.0, 0.0]}
      - {id: 2, position: [2.0, 1.0]}

with 2-D positions for SE(2) and 3-D ones for SE(3), all of one dimension. PyYAML is imported only by
:meth:`LandmarkMap.from_yaml` and :meth:`LandmarkMap.to_yaml`, so this module imports with numpy alone.

The measurement model is paper eq. (95), y = X⁻¹·b + n, optionally through a static sensor extrinsic S (the
sensor's pose in the body frame): y = (X·S)⁻¹·b. Its Jacobian with respect to the local error of X is the chain
rule of the library's right Jacobians (paper eqs. 41a, 62, 65, 77),
H = J^{Y⁻¹·b}_{Y⁻¹} · J^{Y⁻¹}_{Y} · J^{X·S}_{X} with Y = X·S, never a formula written out per group.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Optional, Union

import numpy as np

from .base import LieGroup
from .bundle import Bundle

__all__ = ["LandmarkMap", "CartesianLandmarkModel", "observe"]

_MAX_ID = 2**32 - 1
"""Ids travel as UINT32 in the landmark PointCloud2 (``docs/eskf.md``)."""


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
        self.frame_id: str = frame_id
        self.dim: int = int(dim)
        self._ids = np.array(ids, dtype=np.int64)
        self._ids.setflags(write=False)
        self._positions = np.array(rows, dtype=np.float64).reshape(len(rows), self.dim)
        self._positions.setflags(write=False)
        self._index = {lid: i for i, lid in enumerate(ids)}
        # positions as float tuples: the filter's scalar path reads them without touching numpy
        self._tuples = {lid: row for lid, row in zip(ids, rows)}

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
        if "landmarks" not in data:
            raise ValueError(f"{source}: missing 'landmarks'")
        entries = data["landmarks"]
        if entries is None:
            entries = []
        if not isinstance(entries, list):
            raise ValueError(f"{source}: 'landmarks' must be a list, got {type(entries).__name__}")
        if not entries:  # the constructor would ask for dim=, which a file cannot give
            raise ValueError(f"{source}: no landmarks (a map needs at least one; its positions give the map's "
                             "dimension). To run on odometry alone, give no map")
        try:
            return cls(entries, frame_id=data.get("frame_id", "map"))
        except ValueError as e:
            detail = str(e).removeprefix("landmark map: ")
            raise ValueError(f"{source}: {detail}") from None

    @classmethod
    def from_yaml(cls, path: Union[str, Path]) -> "LandmarkMap":
        """Read a map file (schema in the module docstring)."""
        from .yamlio import load_yaml  # lazily: the package itself must import with numpy alone

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"landmark map {path}: no such file")
        data, _ = load_yaml(path, "landmark map")  # one line naming file, line and key on a YAML error
        return cls.from_dict(data, source=f"landmark map {path}")

    def to_dict(self) -> dict:
        """The YAML structure of this map."""
        return {
            "frame_id": self.frame_id,
            "landmarks": [{"id": lid, "position": list(self._tuples[lid])} for lid in self._ids.tolist()],
        }

    def to_yaml(self, path: Union[str, Path]) -> None:
        """Write the map (floats in shortest round-trip form, so reading it back gives the same map)."""
        import yaml

        class _Flow(list):
            pass

        dumper = type("_MapDumper", (yaml.SafeDumper,), {})
        dumper.add_representer(
            _Flow, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
        )
        data = self.to_dict()
        for entry in data["landmarks"]:
            entry["position"] = _Flow(entry["position"])
        from .atomic import write_text

        write_text(path, yaml.dump(data, Dumper=dumper, sort_keys=False, default_flow_style=False))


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
