"""The factor graph: variables on the library's groups, stored per group in batches, and batches of factors.

Variables of one group live in one (N, params) array, so a factor batch gathers its arguments with one fancy index
and the update X ⊕ δx (paper eq. 110: the state is the composite of every variable, ⊕ block-wise) is one batched
``rplus`` per group. Fixed variables (the gauge of a pose graph, known landmarks) keep their value and get no
column in the Jacobian.
"""

from __future__ import annotations

from typing import Any, Hashable, Iterable, Sequence

import numpy as np

from ..lie.base import LieGroup
from .factors import FactorBatch

__all__ = ["Graph"]


class Graph:
    """Variables (by hashable key) and factor batches.

    ``add_variable(key, X)`` / ``add_variables(keys, Xs)`` add values of any library group (``Xs`` a batch);
    ``add(batch)`` adds a :class:`~lie_estimation.smoothing.factors.FactorBatch`, whose keys must exist.
    """

    def __init__(self) -> None:
        self._where: dict[Hashable, tuple[type, int]] = {}
        self._chunks: dict[type, list[np.ndarray]] = {}
        self._size: dict[type, int] = {}
        self._fixed: dict[type, list[np.ndarray]] = {}
        self._cache: dict[type, np.ndarray] = {}
        self.factors: list[FactorBatch] = []
        self._resolved: list[list[tuple[type, np.ndarray]]] = []

    # -------------------------------------------------------------------------------------------------------
    # Variables
    # -------------------------------------------------------------------------------------------------------
    def add_variable(self, key: Hashable, value: LieGroup, fixed: bool = False) -> None:
        """Add one variable (a single element of a library group)."""
        if not isinstance(value, LieGroup) or value.shape != ():
            raise TypeError(f"variable {key!r} must be a single library group element")
        self.add_variables([key], type(value)._wrap(np.array(value.params)[None]), fixed)

    def add_variables(self, keys: Sequence[Hashable], values: LieGroup, fixed: Any = False) -> None:
        """Add len(keys) variables of one group from a batch (len(keys),); ``fixed`` a bool or one per key."""
        keys = list(keys)
        cls = type(values)
        if not isinstance(values, LieGroup) or values.shape != (len(keys),):
            raise ValueError(f"values must be a batch of shape ({len(keys)},) of one library group")
        dup = [k for k in keys if k in self._where]
        if dup or len(set(keys)) != len(keys):
            raise ValueError(f"duplicate variable key(s): {dup[:5] or 'repeated in keys'}")
        start = self._size.get(cls, 0)
        for i, k in enumerate(keys):
            self._where[k] = (cls, start + i)
        self._chunks.setdefault(cls, []).append(np.array(values.params))
        self._fixed.setdefault(cls, []).append(np.broadcast_to(np.asarray(fixed, dtype=bool), (len(keys),)).copy())
        self._size[cls] = start + len(keys)
        self._cache.pop(cls, None)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._where

    def keys(self) -> Iterable[Hashable]:
        return self._where.keys()

    @property
    def groups(self) -> list[type]:
        """The groups that have variables, in insertion order."""
        return list(self._chunks)

    def count(self, group: type) -> int:
        return self._size.get(group, 0)

    def index(self, key: Hashable) -> tuple[type, int]:
        """(group, row) of a variable."""
        try:
            return self._where[key]
        except KeyError:
            raise KeyError(f"no variable {key!r} in the graph") from None

    def indices(self, keys: Sequence[Hashable]) -> tuple[type, np.ndarray]:
        """(group, rows) of variables that must all be of one group."""
        where = self._where
        try:
            pairs = [where[k] for k in keys]
        except KeyError as e:
            raise KeyError(f"no variable {e.args[0]!r} in the graph") from None
        groups = {p[0] for p in pairs}
        if len(groups) > 1:
            raise TypeError(f"keys mix groups {sorted(g.__name__ for g in groups)}")
        cls = pairs[0][0] if pairs else None
        return cls, np.fromiter((p[1] for p in pairs), dtype=np.int64, count=len(pairs))

    def params(self, group: type) -> np.ndarray:
        """The (N, params) array of all variables of ``group`` (a copy is made only when variables were added)."""
        p = self._cache.get(group)
        if p is None:
            chunks = self._chunks[group]
            p = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
            self._chunks[group] = [p]
            self._cache[group] = p
        return p

    def fixed_mask(self, group: type) -> np.ndarray:
        f = self._fixed[group]
        if len(f) > 1:
            self._fixed[group] = f = [np.concatenate(f)]
        return f[0]

    def set_fixed(self, key: Hashable, fixed: bool = True) -> None:
        cls, i = self.index(key)
        self.fixed_mask(cls)[i] = fixed

    def value(self, key: Hashable) -> LieGroup:
        cls, i = self.index(key)
        return cls(self.params(cls)[i])

    def values(self) -> dict[type, LieGroup]:
        """Every variable, as one batch per group."""
        return {g: g._wrap(np.array(self.params(g))) for g in self._chunks}

    def set_values(self, values: dict) -> None:
        """Replace the variables' values with batches (group -> batch of the same size)."""
        for g, X in values.items():
            p = np.array(X.params if isinstance(X, LieGroup) else X, dtype=np.float64)
            if p.shape != (self.count(g), g._nparams):
                raise ValueError(f"{g.__name__}: expected {self.count(g)} values")
            self._chunks[g] = [p]
            self._cache[g] = p

    # -------------------------------------------------------------------------------------------------------
    # Factors
    # -------------------------------------------------------------------------------------------------------
    def add(self, batch: FactorBatch) -> FactorBatch:
        """Add a factor batch; its keys are resolved now (KeyError for an unknown key, TypeError for a group
        that does not match the factor's)."""
        if len(batch) == 0:
            return batch
        resolved = []
        for a, keys in enumerate(batch.keys):
            cls, idx = self.indices(keys)
            want = batch.groups[a]
            if want is not None and cls is not want:
                raise TypeError(f"{type(batch).__name__} argument {a} must be {want.__name__}, got {cls.__name__}")
            resolved.append((cls, idx))
        self.factors.append(batch)
        self._resolved.append(resolved)
        return batch

    def arguments(self, k: int) -> list[tuple[type, np.ndarray]]:
        """The (group, rows) of each argument of factor batch k."""
        return self._resolved[k]

    def chi2(self, values: dict | None = None) -> float:
        """Σ rᵀΩr over every factor (no robust loss) at ``values`` (default: the graph's)."""
        values = values or self.values()
        total = 0.0
        for k, batch in enumerate(self.factors):
            args = [g._wrap(values[g].params[idx]) for g, idx in self._resolved[k]]
            r = np.einsum("fij,fj->fi", batch.sqrt_info, batch.evaluate(args))
            total += float(np.sum(r * r))
        return total
