"""Robust losses ρ(s) of the squared whitened residual norm s = ‖r‖², applied by iteratively reweighted least squares.

Each factor's whitened residual and Jacobians are scaled by √ρ'(s), which makes the Gauss-Newton step of the
reweighted problem a step of the robust one (the usual IRLS approximation, as in GTSAM and Ceres without the
second-order correction). The cost of a factor is ρ(s)/2, which equals s/2 for inliers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Loss", "Huber", "Cauchy"]


class Loss:
    """Base: the trivial loss ρ(s) = s."""

    def rho(self, s: np.ndarray) -> np.ndarray:
        """ρ(s), elementwise."""
        return s

    def weight(self, s: np.ndarray) -> np.ndarray:
        """ρ'(s), the IRLS weight, elementwise."""
        return np.ones_like(s)


class Huber(Loss):
    """Quadratic up to ‖r‖ = k, linear beyond: ρ(s) = s for s ≤ k², 2k√s − k² otherwise."""

    def __init__(self, k: float = 1.345) -> None:
        if not k > 0:
            raise ValueError(f"Huber threshold must be > 0, got {k}")
        self.k = float(k)

    def rho(self, s: np.ndarray) -> np.ndarray:
        k = self.k
        return np.where(s <= k * k, s, 2.0 * k * np.sqrt(s) - k * k)

    def weight(self, s: np.ndarray) -> np.ndarray:
        k = self.k
        return np.where(s <= k * k, 1.0, k / np.sqrt(np.maximum(s, k * k)))

    def __repr__(self) -> str:
        return f"Huber({self.k})"


class Cauchy(Loss):
    """ρ(s) = k² log(1 + s/k²): outliers' influence decays as 1/‖r‖."""

    def __init__(self, k: float = 1.0) -> None:
        if not k > 0:
            raise ValueError(f"Cauchy scale must be > 0, got {k}")
        self.k = float(k)

    def rho(self, s: np.ndarray) -> np.ndarray:
        c = self.k * self.k
        return c * np.log1p(s / c)

    def weight(self, s: np.ndarray) -> np.ndarray:
        c = self.k * self.k
        return 1.0 / (1.0 + s / c)

    def __repr__(self) -> str:
        return f"Cauchy({self.k})"
