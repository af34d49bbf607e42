"""Online noise adaptation: the scales of the odometry and landmark noise, estimated from the innovations alone.

The filter is told Σ (odometry twist covariance, per message) and R₀ (landmark covariance, per reading); the truth
may be c_q·Σ and c_j·R₀ for unknown scales. The adapted filter runs with W = q·W(Σ) and R = s_j·R₀ — one scale q for
the process noise and one s_j per landmark sensor j (per landmark model, keyed by the readings' field set) — and
estimates them from each landmark update's innovation z, its covariance Z = A + R with A = H P⁻ Hᵀ, and R.

Why these statistics. With w = Z⁻¹z, the Gaussian innovation likelihood's derivative along a scale of R is
½(wᵀRw − tr(Z⁻¹R)), along a scale of A ½(wᵀAw − tr(Z⁻¹A)); at the true noise both have zero mean (E zzᵀ = Z).
Split the NIS d² = wᵀZw = wᵀRw + wᵀAw into its R and A parts and their expectations m = tr(Z⁻¹R) + tr(Z⁻¹A):

* ``matching`` (windowed covariance matching; Mehra 1972, Mohamed & Schwarz 1999 in scalar form): the implied
  scale of each update is (current scale)·(part of d²)/(its expectation); the estimate is their ratio of
  exponentially forgotten sums, ŝ_j = Σ λ^{n−k} s_k wᵀRw / Σ λ^{n−k} tr(Z⁻¹R), and likewise q̂ from the A part.
  Its fixed point is where both parts of the NIS have their expected size: the innovations are consistent.
* ``vb`` (variational Bayes, Särkkä & Nummenmaa 2009, one VB iteration per update, forgetting ρ = λ): an
  inverse-gamma posterior of s_j, α ← ρα + m/2, β ← ρβ + ½(εᵀR₀⁻¹ε + tr(R₀⁻¹ H P⁺ Hᵀ)) with the post-fit residual
  ε = R Z⁻¹ z, i.e. ½·s(wᵀRw + tr(Z⁻¹A)); ŝ = β/α. It has the same fixed point and moves more slowly while A is
  large (the tr(Z⁻¹A) term is the posterior's uncertainty). The process scale q is estimated as in ``matching``
  (the scalar analogue of Huang et al. 2018's P⁻ adaptation; their inverse-Wishart form is not implemented).
* ``auto``: ``vb`` (docs/eskf.md, "Noise adaptation", gives the measurements that chose it: on simulated bags
  with the noise stated ×0.25 or ×4 both methods meet the targets, ``vb`` with the NEES and ATE closer to the
  filter given the true noise).

λ = 1 − 1/``noise_adaptation_window``. Each update's contribution is capped at d² = 25·m, so that a gross outlier
(a mis-associated landmark, gated anyway) cannot throw the scale by orders of magnitude; gated updates are counted
(they are the evidence of a noise stated too small). An estimate is used from 10 degrees of freedom on, is kept in
[1e-4, 1e4] and is applied to the filter when it moves by more than 0.5 % (fewer re-conversions of the odometry
covariance on the scalar SE2 path). A Timeline rewind (late data) restores the filter's state but not the scales:
a replayed update is counted twice (rare; the scales vary slowly).

The hooks. :class:`~lie_estimation.filter.eskf.ESKF` (its generic update) and
:class:`~lie_estimation.filter.scalar_se2.ScalarSE2ESKF` (its inline 2D update) call ``_innovation_hook`` /
``_innovation_hook2`` with z, Z⁻¹ and R of every gated or accepted update when the hook is set, which only this
mixin does: without adaptation the filter is the plain class, unchanged. :func:`adaptive_class` makes the
subclass of either with this mixin in front; its ``predict_twist`` and ``correct_landmarks`` scale the covariances
and call the plain ones, and its hook feeds the estimator and a :class:`~lie_estimation.filter.whiteness.
WhitenessMonitor`. Fixed scales (``odometry_noise_scale``, ``landmark_noise_scale`` with ``noise_adaptation:
none``) use the same class without an estimator: how a params file written by ``localisation replay
--write-params`` freezes the adapted noise.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from ..sensors.cartesian import CartesianLandmarkModel
from .eskf import ESKF
from .process import BodyTwistModel
from .whiteness import WhitenessMonitor

__all__ = ["ADAPTATION_METHODS", "NoiseScaleEstimator", "NoiseAdaptationMixin", "adaptive_class", "sensor_key",
           "adaptation_options", "AUTO_METHOD", "ADAPTATION_KEYS", "WINDOW", "SCALE",
           "ADAPTATION_DOCS", "noise_summary",
           "noise_diagnostics"]

ADAPTATION_METHODS = ("none", "auto", "matching", "vb")
"""Values of the ``noise_adaptation`` parameter."""
ADAPTATION_KEYS = ("noise_adaptation", "noise_adaptation_window", "odometry_noise_scale", "landmark_noise_scale")
"""The parameters of this module (FilterParams fields, node parameters)."""
WINDOW, SCALE = (10, 1_000_000), (0.0, 1e6)
"""Bounds of ``noise_adaptation_window`` and of the two scales (the scales: open at 0)."""
ADAPTATION_DOCS = (
    "online noise adaptation from the innovations: none, auto (the recommended method: vb), matching (windowed "
    "covariance matching) or vb (variational Bayes)",
    "noise adaptation memory in landmark updates (forgetting factor 1 - 1/window)",
    "factor on the stated odometry twist covariance (the starting value with noise_adaptation)",
    "factor on the stated landmark covariances (the starting value of each model's with noise_adaptation)",
    "a factor in (0, 1e6]")
"""The doc lines of the four FilterParams fields (filter/params.py) and the scales' rule text."""

AUTO_METHOD = "vb"
"""What ``auto`` means (chosen by the measurements in docs/eskf.md, "Noise adaptation")."""

_CAP = 25.0            # an update's NIS counts at most 25·m
_MIN_DOF = 10.0        # degrees of freedom (forgotten sum) before an estimate is used
_BOUNDS = (1e-4, 1e4)  # the scales stay in here
_APPLY = 0.005         # relative change of an estimate before the filter uses it


def sensor_key(model: Any) -> str:
    """The name a landmark model's scale is kept under: its readings' field set (cartesian, polar, stereo, ...)."""
    return str(getattr(model, "field_set", None) or getattr(model, "name", None) or type(model).__name__)


class NoiseScaleEstimator:
    """The scale estimates (module docstring): ``observe`` one update's statistics, read ``q`` and ``s``."""

    def __init__(self, method: str, window: int, q0: float = 1.0, s0: float = 1.0) -> None:
        method = AUTO_METHOD if method == "auto" else method
        if method not in ("matching", "vb"):
            raise ValueError(f"noise adaptation method must be one of {ADAPTATION_METHODS[1:]}, got {method!r}")
        self.method = method
        self.forget = 1.0 - 1.0 / float(window)
        self.s0 = float(s0)
        self.q = float(q0)               # the process scale in use
        self.s: dict = {}                # sensor -> the measurement scale in use
        self._q_acc = [0.0, 0.0]         # forgotten sums: Σ q·wᵀAw, Σ tr(Z⁻¹A)
        self._s_acc: dict = {}           # sensor -> [forgotten sums num, den; updates seen]
        self._vb = method == "vb"

    def scale(self, sensor: str) -> float:
        """The measurement scale in use for ``sensor`` (s0 before its first update)."""
        return self.s.get(sensor, self.s0)

    def observe(self, sensor: str, m: int, d2: float, num_r: float, den_r: float, q: float, s: float) -> None:
        """One update of ``sensor``: d² = zᵀZ⁻¹z, num_r = wᵀRw, den_r = tr(Z⁻¹R) (w = Z⁻¹z, R the scaled noise),
        with the process scale q and the measurement scale s that the update ran with. (Written for speed: it runs
        once per landmark update, next to the scalar SE2 update's few microseconds.)"""
        acc = self._s_acc.get(sensor)
        if acc is None:
            acc = self._s_acc[sensor] = [0.0, 0.0, 0]
        num_a = d2 - num_r
        if num_a < 0.0:
            num_a = 0.0
        den_a = m - den_r
        if den_a < 0.0:
            den_a = 0.0
        cap = _CAP * m
        if d2 > cap:
            c = cap / d2
            num_r *= c
            num_a *= c
        lam = self.forget
        if self._vb:  # β and α of the inverse-gamma posterior (module docstring)
            n = acc[0] = lam * acc[0] + 0.5 * s * (num_r + den_a)
            d = acc[1] = lam * acc[1] + 0.5 * m
        else:
            n = acc[0] = lam * acc[0] + s * num_r
            d = acc[1] = lam * acc[1] + den_r
        acc[2] += 1
        lo, hi = _BOUNDS
        if d >= 0.5 * _MIN_DOF:
            new = n / d
            new = lo if new < lo else hi if new > hi else new
            now = self.s.get(sensor, self.s0)
            if abs(new - now) > _APPLY * now:
                self.s[sensor] = new
        qa = self._q_acc
        n = qa[0] = lam * qa[0] + q * num_a
        d = qa[1] = lam * qa[1] + den_a
        if d >= 0.5 * _MIN_DOF:
            new = n / d
            new = lo if new < lo else hi if new > hi else new
            if abs(new - self.q) > _APPLY * self.q:
                self.q = new

    @property
    def updates(self) -> dict:
        """Updates seen, per sensor."""
        return {k: v[2] for k, v in self._s_acc.items()}


def adaptation_options(params: Any) -> Optional[dict]:
    """The keyword arguments of an adaptive filter from FilterParams (None: the plain filter does, nothing to
    scale or adapt)."""
    method = getattr(params, "noise_adaptation", "none")
    q0 = float(getattr(params, "odometry_noise_scale", 1.0))
    s0 = float(getattr(params, "landmark_noise_scale", 1.0))
    if method == "none" and q0 == 1.0 and s0 == 1.0:
        return None
    return {"method": method, "window": int(getattr(params, "noise_adaptation_window", 500)), "q0": q0, "s0": s0}


class NoiseAdaptationMixin:
    """In front of an ESKF class (:func:`adaptive_class`): scaled noise, the innovation hook, the estimator and a
    whiteness monitor. ``adaptation``: :func:`adaptation_options`' dict, or None for the monitor alone."""

    def __init__(self, *args: Any, adaptation: Optional[dict] = None, whiteness_window: int = 200,
                 **kwargs: Any) -> None:
        opts = adaptation or {"method": "none", "window": 500, "q0": 1.0, "s0": 1.0}
        self.adaptation_method = opts["method"]
        self.estimator: Optional[NoiseScaleEstimator] = (
            None if opts["method"] == "none" else
            NoiseScaleEstimator(opts["method"], opts["window"], opts["q0"], opts["s0"]))
        self._fixed = (float(opts["q0"]), float(opts["s0"]))
        self.whiteness = WhitenessMonitor(whiteness_window)
        self._sensor = "landmarks"
        self._last_model: Any = None
        self._last_map: Any = None
        self._native_r = False
        self._used = (float(opts["q0"]), float(opts["s0"]))  # (q, s) the current landmark update runs with
        self._scaled_cov: tuple = (None, None, None)  # (cov argument, q, q·cov read-only)
        super().__init__(*args, **kwargs)
        self._innovation_hook = self._observe
        self._innovation_hook2 = self._observe2
        # the scalar SE2 class scales in its own branches: with the plain body-twist model for the odometry
        self._native_q = bool(getattr(self, "_scales_natively", False)
                              and type(self.process_model) is BodyTwistModel)  # type: ignore[attr-defined]
        self._plain_correct = super().correct_landmarks  # type: ignore[misc]  # bound once: no super() per call
        if self._native_q:
            # the scalar branch reads q from _q_scale, which the hooks keep current: the plain predict_twist is
            # called directly (an instance attribute shadows this class's override: no extra call per prediction)
            self._q_scale = self.odometry_noise_scale
            self.predict_twist = super().predict_twist  # type: ignore[method-assign]

    # --- the scales in use ------------------------------------------------------------------------------------
    @property
    def odometry_noise_scale(self) -> float:
        """q: the process noise in use is q times what the odometry states."""
        return self.estimator.q if self.estimator is not None else self._fixed[0]

    def landmark_noise_scale(self, sensor: str) -> float:
        """s_j: the landmark noise in use for ``sensor`` (:func:`sensor_key`) is s_j times what the readings state."""
        return self.estimator.scale(sensor) if self.estimator is not None else self._fixed[1]

    def adaptation_report(self) -> dict:
        """The method, the scales in use (odometry, per landmark sensor seen) and the updates each saw."""
        sensors = sorted(set(self.estimator.updates) if self.estimator is not None else self.whiteness.report())
        return {"method": self.adaptation_method,
                "resolved_method": self.estimator.method if self.estimator is not None else "none",
                "odometry_noise_scale": self.odometry_noise_scale,
                "landmark_noise_scale": {k: self.landmark_noise_scale(k) for k in sensors},
                "updates": dict(self.estimator.updates) if self.estimator is not None else {}}

    # --- the scaled filter steps ------------------------------------------------------------------------------
    def predict_twist(self, twist: Any, cov: Any, dt: float, *, noise: str = "density",
                      interval: Optional[float] = None) -> bool:
        """The plain ``predict_twist`` with the twist covariance times q (not called for the scalar SE2 branch,
        which applies q itself through ``_q_scale``: no array is made)."""
        est = self.estimator
        q = est.q if est is not None else self._fixed[0]
        if q != 1.0:
            c_arg, c_q, c_scaled = self._scaled_cov
            if cov is c_arg and q == c_q:
                cov = c_scaled
            else:
                scaled = np.asarray(cov, dtype=np.float64) * q
                scaled.flags.writeable = False
                if isinstance(cov, np.ndarray) and not cov.flags.writeable:
                    self._scaled_cov = (cov, q, scaled)
                cov = scaled
        return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)  # type: ignore[misc]

    def predict_batch(self, twists: Any, covs: Any, dts: Any, *, noise: str = "density",
                      intervals: Any = None) -> list:
        """The plain ``predict_batch`` while q is 1 (the monitor alone, or no process noise adapted yet); else the
        readings one by one through the scaled :meth:`predict_twist`."""
        est = self.estimator
        if (est.q if est is not None else self._fixed[0]) == 1.0:
            return super().predict_batch(twists, covs, dts, noise=noise, intervals=intervals)  # type: ignore[misc]
        return ESKF.predict_batch(self, twists, covs, dts, noise=noise, intervals=intervals)  # type: ignore[arg-type]

    def correct_landmarks(self, ids: Any, points: Any, covs: Any, landmark_map: Any, *,
                          model: Any = None) -> list:
        """The plain ``correct_landmarks`` with the covariances times s_j (σ forms times √s_j; the scalar SE2
        branch applies s_j itself, through ``_r_scale``)."""
        m = self.landmark_model if model is None else model  # type: ignore[attr-defined]
        if m is self._last_model and landmark_map is self._last_map:
            sensor, native = self._sensor, self._native_r
        else:  # the sensor's key, and whether the scalar SE2 branch will run (it applies s itself)
            self._sensor = sensor = sensor_key(m)
            self._native_r = native = (self._scales_natively and type(m) is CartesianLandmarkModel
                                       and landmark_map.dim == 2)
            self._last_model, self._last_map = m, landmark_map
        est = self.estimator
        if est is not None:
            q, s = est.q, est.s.get(sensor, est.s0)
        else:
            q, s = self._fixed
        self._used = (q, s)
        if native:
            self._r_scale = s
        elif s != 1.0:
            c = np.asarray(covs, dtype=np.float64)
            covs = c * (math.sqrt(s) if c.ndim <= 1 else s)  # scalar σ or (k,) σ; else covariances
        return self._plain_correct(ids, points, covs, landmark_map, model=model)

    # --- the hooks -----------------------------------------------------------------------------------------------
    def _observe(self, z: np.ndarray, Zi: np.ndarray, R: np.ndarray, d2: float) -> None:
        """Generic update: z (m,), Z⁻¹ (m, m), R (m, m), d²."""
        u = _whitened3(z, Zi) if z.shape[0] == 3 else None
        if u is None:
            try:
                u = (np.linalg.cholesky(Zi).T @ z).tolist()
            except np.linalg.LinAlgError:
                return
        self.whiteness.observe(self._sensor, d2, u)
        est = self.estimator
        if est is not None:
            w = Zi @ z
            q, s = self._used
            est.observe(self._sensor, z.shape[0], d2, float(w @ R @ w), float(np.sum(Zi * R)), q, s)
            self._q_scale = est.q

    def _observe2(self, v0: float, v1: float, i00: float, i01: float, i11: float, r00: float, r01: float,
                  r11: float, d2: float) -> None:
        """Scalar 2D update: z = (v0, v1), Z⁻¹ and R by their upper triangles, d²."""
        a = math.sqrt(i00)
        b = i11 - i01 * i01 / i00
        # Lᵀz with Z⁻¹ = L Lᵀ: the normalised innovation
        self.whiteness.observe2(self._sensor, d2, a * v0 + i01 / a * v1, math.sqrt(b) * v1 if b > 0.0 else 0.0)
        est = self.estimator
        if est is not None:
            w0, w1 = i00 * v0 + i01 * v1, i01 * v0 + i11 * v1
            q, s = self._used
            est.observe(self._sensor, 2, d2, w0 * (r00 * w0 + r01 * w1) + w1 * (r01 * w0 + r11 * w1),
                        i00 * r00 + 2.0 * i01 * r01 + i11 * r11, q, s)
            self._q_scale = est.q  # what the scalar prediction reads


def _whitened3(z: np.ndarray, Zi: np.ndarray) -> Optional[list]:
    """Lᵀz for Z⁻¹ = L Lᵀ (Cholesky, L lower) of a 3x3 Z⁻¹, on floats: the 3D update's normalised innovation at a
    tenth of numpy's Cholesky call (every replay runs the monitor). None if Z⁻¹ is not positive definite."""
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = Zi.tolist()
    z0, z1, z2 = z.tolist()
    if not a00 > 0.0:
        return None
    l00 = math.sqrt(a00)
    l10, l20 = a01 / l00, a02 / l00
    d1 = a11 - l10 * l10
    if not d1 > 0.0:
        return None
    l11 = math.sqrt(d1)
    l21 = (a12 - l20 * l10) / l11
    d2 = a22 - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        return None
    return [l00 * z0 + l10 * z1 + l20 * z2, l11 * z1 + l21 * z2, math.sqrt(d2) * z2]


def noise_summary(eskf: Any) -> Optional[dict]:
    """``{"adaptation": adaptation_report(), "whiteness": the monitor's report}`` of an adaptive filter (None for
    a plain one): what replay prints at the end and the node's /diagnostics shows."""
    if not isinstance(eskf, NoiseAdaptationMixin):
        return None
    return {"adaptation": eskf.adaptation_report(), "whiteness": eskf.whiteness.report()}


def noise_diagnostics(eskf: Any, min_updates: int = 50) -> tuple[list, list]:
    """(key-value pairs, warning texts) for the node's /diagnostics: the scales in use and, per landmark sensor,
    the whiteness window's mean NIS, its interval, ρ₁ and verdict; a warning for each sensor whose window of at
    least ``min_updates`` updates is not ``consistent`` (mis-tuned noise, seen without ground truth)."""
    summary = noise_summary(eskf)
    if summary is None:
        return [], []
    a = summary["adaptation"]
    values: list = [("noise_adaptation", a["method"]), ("odometry_noise_scale", a["odometry_noise_scale"])]
    values += [(f"landmark_noise_scale.{k}", v) for k, v in a["landmark_noise_scale"].items()]
    warnings = []
    for name, w in summary["whiteness"].items():
        lo, hi = w["nis_interval"]
        values += [(f"whiteness.{name}.mean_nis", w["mean_nis"]), (f"whiteness.{name}.dof", w["dof"]),
                   (f"whiteness.{name}.nis_low", lo), (f"whiteness.{name}.nis_high", hi),
                   (f"whiteness.{name}.rho1", w["rho1"]), (f"whiteness.{name}.rho1_bound", w["rho_bound"]),
                   (f"whiteness.{name}.updates", w["n"]), (f"whiteness.{name}.verdict", w["verdict"])]
        if w["n"] >= min_updates and w["verdict"] != "consistent":
            warnings.append(f"{name} innovations {w['verdict']}: mean NIS {w['mean_nis']:.3g} (95% [{lo:.3g}, "
                            f"{hi:.3g}] for dof {w['dof']:.0f}), lag-1 autocorrelation {w['rho1']:+.2f} over the last "
                            f"{w['n']} updates")
    return values, warnings


_CLASSES: dict = {}


def adaptive_class(base: type) -> type:
    """The subclass of an ESKF class with :class:`NoiseAdaptationMixin` in front (one per base, cached)."""
    cls = _CLASSES.get(base)
    if cls is None:
        cls = _CLASSES[base] = type("Adaptive" + base.__name__, (NoiseAdaptationMixin, base), {
            "__doc__": f":class:`NoiseAdaptationMixin` over :class:`{base.__module__}.{base.__name__}`."})
    return cls
