"""Factor-graph smoothing on the library's groups (paper sections V-B to V-D).

* :mod:`.graph`: the :class:`Graph` of variables (any library group; some may be held fixed) and factor batches;
* :mod:`.factors`: factor types (prior, motion, self-calibrated motion, relative pose, landmark observation),
  each evaluated for all its factors at once with the library's batched Jacobians;
* :mod:`.model_factors`: the factor of any registered landmark model (map landmarks), a per-factor fallback;
* :mod:`.imu_factors`: preintegrated IMU factors on SE_2(3) (Forster et al. 2017), bias random walks, position fixes;
* :mod:`.losses`: robust losses (Huber, Cauchy);
* :mod:`.solver`: Gauss-Newton and Levenberg-Marquardt over the sparse normal equations, marginal covariances;
* :mod:`.g2o`: g2o pose-graph files; :mod:`.init`: odometry and LAGO initialisation (smoothing a bag:
  :mod:`lie_estimation.pipelines.smooth`).
"""

from .factors import (BetweenFactors, BiasedMotionFactors, FactorBatch, LandmarkFactors, MotionFactors,
                      PolarLandmarkFactors, PriorFactors, sqrt_information)
from .graph import Graph
from .losses import Cauchy, Huber, Loss
from .model_factors import ModelLandmarkFactors
from .solver import IterationRecord, SolverOptions, SolverResult, marginal_covariances, optimize

__all__ = [
    "Graph", "FactorBatch", "PriorFactors", "MotionFactors", "BiasedMotionFactors", "BetweenFactors",
    "LandmarkFactors", "PolarLandmarkFactors", "ModelLandmarkFactors", "sqrt_information", "Loss", "Huber", "Cauchy", "optimize",
    "SolverOptions", "SolverResult", "IterationRecord", "marginal_covariances",
]
