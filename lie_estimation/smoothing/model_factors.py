"""A factor batch over any registered landmark measurement model, for landmarks of a known map.

The built-in models (Cartesian, polar, stereo) have batched analytic factors in :mod:`.factors`; a plug-in model
(:mod:`lie_estimation.sensors.base`) is known to the smoother only through its protocol, ``predict(X, b) ->
(ŷ, H)`` with H = ∂ŷ/∂δx for the right (local) error X ⊕ δx = X·Exp(δx), and ``innovation(y, ŷ)`` = y ⊖ ŷ.
That is enough for a fixed landmark b: the residual r = ŷ ⊖ y = −innovation(y, ŷ) has the sign of the other
factors (prediction minus measurement, as in :class:`~.factors.LandmarkFactors`), and its Jacobian is H, in the
convention of the solver's update X ← X·Exp(δx) (:meth:`~.solver.Linearization.retract`). The protocol gives no
∂ŷ/∂b, so the landmarks are data of the batch, not variables; estimating them needs a model's own factor.

Each factor calls the model once (a Python loop over the batch): the fallback for models that have no batched
factor, not a hot path.
"""

from __future__ import annotations

from typing import Any, Hashable, Optional, Sequence

import numpy as np

from ..sensors.base import LandmarkModel
from .factors import FactorBatch, sqrt_info_of
from .losses import Loss

__all__ = ["ModelLandmarkFactors"]


class ModelLandmarkFactors(FactorBatch):
    """r = −innovation(y, ŷ) with ŷ = model.predict(X_i, b_k): readings y (F, m) of fixed landmarks b (F, dim)
    through any landmark ``model``; one argument, the pose X_i, with ∂r/∂δx = H from the model.

    ``m`` is ``model.measurement_dim`` (None: the landmarks' dimension). The sensor extrinsic, if any, belongs to
    the model (``from_params`` receives it), not to the factor.
    """

    def __init__(self, group: type, pose_keys: Sequence[Hashable], landmarks: Any, measurements: Any,
                 model: LandmarkModel, *, information: Any = None, covariance: Any = None, sigma: Any = None,
                 sqrt_info: Any = None, loss: Optional[Loss] = None) -> None:
        F = len(pose_keys)
        self.landmarks = np.array(np.broadcast_to(np.asarray(landmarks, dtype=np.float64), (F, group.dim)))
        self.model = model
        self.dof = model.measurement_dim or group.dim
        self.groups = (group,)
        self.measurements = np.array(np.asarray(measurements, dtype=np.float64).reshape(F, self.dof))
        super().__init__([pose_keys], sqrt_info_of(F, self.dof, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        (X,) = args
        F, m = self.count, self.dof
        r = np.empty((F, m))
        J = np.empty((F, m, X.DoF)) if jacobians else None
        for f in range(F):
            y_pred, H = self.model.predict(X[f], self.landmarks[f])
            r[f] = -np.asarray(self.model.innovation(self.measurements[f], y_pred), dtype=np.float64).reshape(m)
            if jacobians:
                J[f] = np.asarray(H, dtype=np.float64).reshape(m, X.DoF)
        return (r, [J]) if jacobians else r
