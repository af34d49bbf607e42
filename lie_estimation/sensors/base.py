"""The landmark measurement model: one protocol, and a registry of the models by name.

A measurement model says what a sensor reports of a known landmark b for the state X: ŷ = h(X, b), with the
Jacobian H = ∂h/∂δx with respect to the local error of X (``predict``), and how a measurement y is compared with
the prediction (``innovation``: y − ŷ, with any angle wrapped). The filter (:mod:`lie_estimation.filter.eskf`),
the smoother's factors and the filter assembly (:mod:`lie_estimation.filter.assembly`) see models only through
this interface. Each model also names the PointCloud2 field set its readings arrive in
(:mod:`lie_estimation.io.clouds`), so that a bag's or a topic's clouds select the model by name.

Adding a model is one file in ``sensors/`` with a class registered by :func:`register_landmark_model` (and, for a
new field set, its decoder registered in :mod:`lie_estimation.io.clouds`): docs/architecture.md, "Adding a
measurement model".
"""

from __future__ import annotations

import math
from typing import Any, Callable, ClassVar, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from ..io.registry import Registry
from ..lie.base import LieGroup

__all__ = [
    "LandmarkModel", "LandmarkModelBase", "register_landmark_model", "landmark_model_class", "landmark_model_names",
    "model_for_field_set", "field_set_model_names",
]


@runtime_checkable
class LandmarkModel(Protocol):
    """What the filter and the smoother need of a landmark measurement model.

    ``name``: the registered name; ``field_set``: the name of the PointCloud2 field set of its readings
    (:mod:`lie_estimation.io.clouds`); ``measurement_dim``: numbers per landmark in a reading, or None for the map's
    dimension (a Cartesian or polar point).
    """

    name: ClassVar[str]
    field_set: str
    measurement_dim: Optional[int]

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ (m,), H (m, X.DoF)): the expected measurement of the landmark at ``b`` and ∂ŷ/∂δx."""
        ...

    def innovation(self, y: Any, y_pred: Any) -> np.ndarray:
        """z = y ⊖ ŷ (m,): y − ŷ, with the angles among the entries wrapped."""
        ...

    def valid(self, y: Sequence[float]) -> bool:
        """Whether a measurement can be used at all (finite, in the model's domain)."""
        ...


class LandmarkModelBase:
    """Defaults of the protocol for a model whose measurement is a vector space: z = y − ŷ, valid when finite, as
    many numbers as the map's dimension, the Cartesian field set."""

    name: ClassVar[str] = ""
    field_set: str = "cartesian"
    measurement_dim: Optional[int] = None

    def innovation(self, y: Any, y_pred: Any) -> np.ndarray:
        """y − ŷ."""
        return np.asarray(y, dtype=np.float64) - np.asarray(y_pred, dtype=np.float64)

    def valid(self, y: Sequence[float]) -> bool:
        """Every entry finite."""
        return all(map(math.isfinite, y))

    @classmethod
    def from_params(cls, group: type, params: Any, landmark_map: Any, extrinsic: Optional[LieGroup]) -> Any:
        """The model configured from filter parameters (attributes such as ``params.stereo_camera``) for the
        filter assembly; a model that only augments another one is built by the assembly instead."""
        raise ValueError(f"landmark model {cls.name!r} augments another model and is built by the filter assembly, "
                         "not chosen by name")


_LANDMARK_MODELS = Registry("landmark model")
_REQUIRED = ("predict", "innovation", "valid", "field_set", "measurement_dim", "from_params")


def register_landmark_model(name: str) -> Callable[[type], type]:
    """Class decorator: register a landmark model under ``name`` (its ``name`` attribute is set to it).

    The class must have ``predict``, ``innovation``, ``valid`` and ``from_params`` and the attributes ``field_set``
    and ``measurement_dim`` (:class:`LandmarkModelBase` supplies the defaults).
    """
    return _LANDMARK_MODELS.class_decorator(name, _REQUIRED)


def landmark_model_names() -> tuple[str, ...]:
    """The registered landmark-model names, sorted."""
    return _LANDMARK_MODELS.names()


def field_set_model_names() -> tuple[str, ...]:
    """The models that read a field set natively (:func:`model_for_field_set`), sorted: the names a node or a
    replay can choose; the others augment one of these."""
    return tuple(n for n in landmark_model_names() if _LANDMARK_MODELS.get(n).field_set == n)


def landmark_model_class(name: str) -> type:
    """The landmark model registered as ``name``; ValueError naming the known ones otherwise."""
    return _LANDMARK_MODELS.get(name)


def model_for_field_set(field_set: str) -> str:
    """The name of the model that reads clouds of ``field_set`` natively: by convention the model registered under
    the field set's own name (``cartesian``, ``polar``, ``stereo``, a plug-in's); ValueError if there is none."""
    cls = _LANDMARK_MODELS.find(field_set)
    if cls is None or cls.field_set != field_set:
        raise ValueError(f"no landmark model reads the {field_set!r} field set; models: "
                         f"{', '.join(landmark_model_names())}")
    return field_set
