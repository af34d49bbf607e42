"""What SE(2) and SE(3) share as rigid motions SE(n) = SO(n) ⋉ Rⁿ: the rotation and translation accessors.

Both groups store an element as (t, r): the translation t (n numbers) first, then the rotation's own parameters
r ((cos θ, sin θ) for SO(2), the quaternion for SO(3)). :class:`RigidMotion` reads and builds that layout once;
each group names its rotation group (``_rotation_group``) and its ``dim`` (n).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from .checks import as_float_array, check_finite

__all__ = ["RigidMotion"]


class RigidMotion:
    """Mixin of SE(n) on top of :class:`~.base.LieGroup`: parameters (t, r), t the translation (..., n)."""

    __slots__ = ()

    dim: ClassVar[int]
    _rotation_group: ClassVar[Any]
    """The SO(n) class whose parameters follow the translation."""

    @classmethod
    def from_rotation_translation(cls, R: Any, t: Any) -> Any:
        """From an SO(n) rotation and a translation (..., n); they broadcast."""
        t = as_float_array(t, cls.dim, "translation")
        if not isinstance(R, cls._rotation_group):
            raise TypeError(f"R must be an {cls._rotation_group.__name__}, got {type(R).__name__}")
        check_finite(t, "from_rotation_translation: translation", cls)
        shape = np.broadcast_shapes(R.shape, t.shape[:-1])
        r = np.broadcast_to(R.params, shape + R.params.shape[-1:])
        return cls._wrap(np.concatenate([np.broadcast_to(t, shape + t.shape[-1:]), r], axis=-1))

    @property
    def rotation(self) -> Any:
        """The rotation part, an SO(n) of the same batch shape."""
        return self._rotation_group._wrap(np.array(self.params[..., self.dim:]))

    @property
    def translation(self) -> np.ndarray:
        """The translation part t (..., n), in the parent frame."""
        return np.array(self.params[..., :self.dim])
