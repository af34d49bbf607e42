"""Online odometry self-calibration: the pose augmented with calibration parameters (paper section V-C, eq. 111).

Wheel odometry of a real robot is rarely expressed in the frame that the exteroceptive sensor (and the ground truth)
use: the drive axis may point a few degrees off the body x axis (the robot "crabs"), and the wheel radii or the
track width may be a few percent off (speed and turn-rate scales). Left out of the model, these are *biased*
errors, which a filter with white odometry noise cannot represent: its covariance collapses while the error does
not, and the NEES grows far above the state's dimension. Inflating the noise until the NEES looks right also
inflates the covariance where the errors are not biased. The principled alternative, the paper's section V-C, is to
put the calibration into the state and let the landmark readings estimate it.

A third kind of miscalibration is where the odometry is referred to: wheel odometry gives the motion of the
axle's centre of rotation, while the estimated body frame (the one the sensor extrinsic and the ground truth
refer to) may sit a centimetre away. A point at e = (e_x, e_y) from the centre of rotation moves at
v + ω × e = (vx − ω·e_y, vy + ω·e_x): a turn on the spot moves the body frame sideways.

The state is ``Bundle(pose, Rn.of(5))`` with calibration c = (c_s, c_α, c_ω, e_x, e_y) and, for a measured SE(2)
body twist ũ = (ṽx, ṽy, ω̃) held for dt (the generalisation of eq. 111 from additive offsets to the factors and
the lever arm of a miscalibrated drive):

    ω  = (1 + c_ω)·ω̃
    u  = dt · ((1 + c_s)·ṽx − ω·e_y,  ṽy + c_α·ṽx + ω·e_x,  ω)          (pose increment, se(2) tangent)

c_s is the speed-scale error, c_α the crab angle (small-angle: the drive axis at angle c_α from body x, so that a
forward speed v moves the body by (v cos c_α, v sin c_α) ≈ (v, c_α·v)), c_ω the turn-rate-scale error, (e_x, e_y)
[m] the body frame's position relative to the centre of rotation. Then, c being Euclidean (δc additive),
``du_dx`` has one non-zero block, ∂u/∂δc, of rows (vx, vy, ω):

    dt · [[ṽx, 0, −e_y·ω̃, 0, −ω], [0, ṽx, e_x·ω̃, ω, 0], [0, 0, ω̃, 0, 0]]

and ∂u/∂ũ = dt · [[1 + c_s, 0, −(1 + c_ω)·e_y], [c_α, 1, (1 + c_ω)·e_x], [0, 0, 1 + c_ω]]

so the odometry covariance Σ enters as W = ∂u/∂ũ·Σ·∂u/∂ũᵀ (scaled per the noise convention, ``docs/eskf.md``) and
the calibration may drift as a random walk of power spectral density Q_c (W_c = Q_c·dt). Each component can be
switched off by a zero prior σ and a zero density (it then stays at its initial value, 0).

In SE(3) the same factors and lever arm act on (vx, vy, ωz) of the 6-vector tangent (a ground robot); the other entries
pass through unchanged.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..sensors.calibrated import CalibratedPolarLandmarkModel
from .process import Increment, noise_scale, register_process_model, twist_to_tangent

__all__ = [  # CalibratedPolarLandmarkModel lives in sensors/calibrated.py: re-exported here
    "OdometryCalibrationModel", "CalibratedPolarLandmarkModel", "CALIBRATION_NAMES", "calibrated_state",
    "pose_and_covariance",
]

CALIBRATION_NAMES = ("speed_scale", "crab_angle", "turn_rate_scale", "lever_x", "lever_y")
"""The calibration vector's entries, in state order (c_s, c_α, c_ω, e_x, e_y)."""
NC = len(CALIBRATION_NAMES)

# Tangent indices of (vx, vy, ωz) in each pose group's tangent (paper order: ρ then θ).
_AXES = {SE2: (0, 1, 2), SE3: (0, 1, 5)}


def _per_entry(value: Any, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size == 1:
        v = np.full(NC, v[0])
    if v.shape != (NC,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(
            f"{name} must be one number or {NC} numbers >= 0 ({', '.join(CALIBRATION_NAMES)}), got {value!r}")
    return v


@register_process_model("odometry_calibration")
class OdometryCalibrationModel:
    """Process model of a pose and an odometry calibration c = (c_s, c_α, c_ω) (module docstring).

    The state is a Bundle whose block ``pose_block`` is the SE2/SE3 pose and whose block ``calibration_block`` is
    ``Rn.of(5)``. ``density`` is the random-walk PSD of c (one number or five; units 1/s for the dimensionless
    factors, m²/s for the lever arm): 0 for a constant calibration.
    """

    def __init__(self, density: Any = 0.0, *, pose_block: int = 0, calibration_block: int = 1,
                 noise_block: Optional[int] = None) -> None:
        self.density = _per_entry(density, "calibration density")
        self.pose_block = int(pose_block)
        self.calibration_block = int(calibration_block)
        self.noise_block = None if noise_block is None else int(noise_block)
        self.last_twist: Optional[np.ndarray] = None
        """The corrected body twist (pose tangent, per second) of the latest increment: the motion a delayed
        sensor reading is referred back along (:class:`CalibratedPolarLandmarkModel`)."""
        self.last_matrix: Optional[np.ndarray] = None
        """∂(corrected twist)/∂(measured twist) of the latest increment (the matrix A of the module docstring)."""
        self.last_measured: Optional[np.ndarray] = None
        """The measured twist ṽ (pose tangent) of the latest increment."""
        self._interval: tuple = (None, 0.0)  # (twist of the current odometry interval, time predicted within it)

    def _blocks(self, X: LieGroup) -> tuple[type, int, int]:
        if not isinstance(X, Bundle):
            raise TypeError(f"OdometryCalibrationModel needs a Bundle state (pose, Rn.of({NC}) calibration)")
        types = type(X).types
        for b in (self.pose_block, self.calibration_block):
            if not 0 <= b < len(types):
                raise ValueError(f"block {b} out of range for {type(X).__name__}")
        G, C = types[self.pose_block], types[self.calibration_block]
        if G not in _AXES:
            raise ValueError(f"the pose block must be SE2 or SE3, got {G.__name__}")
        if not issubclass(C, Rn) or C.DoF != NC:
            raise ValueError(f"the calibration block must be Rn.of({NC}), got {C.__name__}")
        offsets = np.cumsum([0] + [t.DoF for t in types])
        return G, int(offsets[self.pose_block]), int(offsets[self.calibration_block])

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        """u, W and ∂u/∂δx for the measured twist held for dt (eq. 111 generalised, module docstring)."""
        G, po, co = self._blocks(X)
        v, S = twist_to_tangent(G, twist, cov)
        cs, ca, cw, ex, ey = X.elements[self.calibration_block].params.tolist()
        ix, iy, iw = _AXES[G]
        k, n = G.DoF, X.DoF
        vx, wm = float(v[ix]), float(v[iw])
        w = (1.0 + cw) * wm
        # A: the corrected twist as a linear map of the measured one (∂u/∂ũ without the dt)
        A = np.eye(k)
        A[ix, ix] = 1.0 + cs
        A[iy, ix] = ca
        A[iw, iw] = 1.0 + cw
        A[ix, iw] = -(1.0 + cw) * ey
        A[iy, iw] = (1.0 + cw) * ex
        u = np.zeros(n)
        W = np.zeros((n, n))
        du_dx = np.zeros((n, n))
        if self.noise_block is None:
            xi = A @ v
            u[po:po + k] = xi * dt
            W[po:po + k, po:po + k] = (A @ S @ A.T) * noise_scale(noise, dt, interval)
        else:
            xi = self._noise_state(X, v, S, A, dt, noise, interval, u, W, du_dx, po, k)
        if dt > 0.0:
            self.last_twist, self.last_matrix, self.last_measured = xi, A, v
        W[co:co + NC, co:co + NC] = np.diag(self.density * dt)
        rx, ry, rw = po + ix, po + iy, po + iw
        du_dx[rx, co] = vx * dt
        du_dx[rx, co + 2] = -ey * wm * dt
        du_dx[rx, co + 4] = -w * dt
        du_dx[ry, co + 1] = vx * dt
        du_dx[ry, co + 2] = ex * wm * dt
        du_dx[ry, co + 3] = w * dt
        du_dx[rw, co + 2] = wm * dt
        return Increment(u, W, du_dx)

    def _noise_state(self, X: LieGroup, v: np.ndarray, S: np.ndarray, A: np.ndarray, dt: float, noise: str,
                     interval: Optional[float], u: np.ndarray, W: np.ndarray, du_dx: np.ndarray, po: int,
                     k: int) -> np.ndarray:
        """Fill u, W, du_dx with the twist error n of the odometry interval as a state (block ``noise_block``).

        The measured twist is ṽ = v + n, one n per odometry interval. At the first piece of an interval n is
        drawn anew: its old value is forgotten (u_n = −n̂, ∂u_n/∂δn = −I, so F_nn = 0), Var(n) = Σ (``sample``;
        Σ/Δ for a ``density`` Σ over the interval Δ), and the pose moves by A·ṽ·dt with an error −A·n·dt, whose
        covariance with n goes into W. Later pieces of the same interval keep n: u_pose = A·(ṽ − n̂)·dt and
        ∂u_pose/∂δn = −A·dt. What this buys: a delayed reading is referred back along A·(ṽ − n), and the filter
        knows how that twist's error is correlated with the pose's (``CalibratedPolarLandmarkModel``).
        """
        nb = self.noise_block
        types = type(X).types
        if not 0 <= nb < len(types) or not issubclass(types[nb], Rn) or types[nb].DoF != k:
            raise ValueError(f"noise_block must be an Rn.of({k}) block of the state")
        no = sum(t.DoF for t in types[:nb])
        n_hat = X.elements[nb].params
        key, done = self._interval
        span = dt if interval is None else float(interval)
        same = key is not None and key == tuple(v.tolist()) and done + dt <= span * (1.0 + 1e-9) + 1e-12
        if same:
            xi = A @ (v - n_hat)
            u[po:po + k] = xi * dt
            du_dx[po:po + k, no:no + k] = -A * dt
            self._interval = (key, done + dt)
            return xi
        if noise == "sample":
            Sn = S
        elif noise == "density":
            Sn = S / span if span > 0 else S * 0.0
        else:
            raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")
        xi = A @ v
        u[po:po + k] = xi * dt
        u[no:no + k] = -n_hat
        du_dx[no:no + k, no:no + k] = -np.eye(k)
        AS = A @ Sn
        W[po:po + k, po:po + k] = AS @ A.T * dt * dt
        W[po:po + k, no:no + k] = -AS * dt
        W[no:no + k, po:po + k] = -AS.T * dt
        W[no:no + k, no:no + k] = Sn
        self._interval = (tuple(v.tolist()), dt)
        return xi


def calibrated_state(X0: LieGroup, P0: np.ndarray, sigma: Sequence[float] | float,
                     initial: Optional[Sequence[float]] = None) -> tuple[Bundle, np.ndarray]:
    """The augmented initial state Bundle(X0, c0) and its block-diagonal covariance diag(P0, σ²).

    ``sigma`` is the prior standard deviation of (c_s, c_α, c_ω, e_x, e_y) (one number or five, >= 0; 0 fixes a
    component at its initial value); ``initial`` the prior mean c0 (default 0: the odometry taken at its word).
    """
    s = _per_entry(sigma, "calibration sigma")
    c0 = np.zeros(NC) if initial is None else np.asarray(initial, dtype=np.float64).reshape(-1)
    if c0.shape != (NC,) or not np.all(np.isfinite(c0)):
        raise ValueError(f"initial calibration must be {NC} finite numbers, got {initial!r}")
    P0 = np.asarray(P0, dtype=np.float64)
    k = P0.shape[0]
    P = np.zeros((k + NC, k + NC))
    P[:k, :k] = P0
    P[k:, k:] = np.diag(s**2)
    return Bundle(X0, Rn(c0)), P


def pose_and_covariance(X: LieGroup, P: np.ndarray, block: int = 0) -> tuple[LieGroup, np.ndarray]:
    """The pose block of a (possibly augmented) state and the marginal covariance of its local error."""
    if not isinstance(X, Bundle):
        return X, P
    types = type(X).types
    o = sum(t.DoF for t in types[:block])
    k = types[block].DoF
    return X.elements[block], P[o:o + k, o:o + k]
