"""SE_2(3) cases of ``bench_lie.py``: ``lie_estimation.SE23`` against a naive numpy baseline.

jaxlie and GTSAM have no SE_2(3) with a Python API comparable to ours (GTSAM's NavState has Expmap/Logmap, but a
different chart), so the peer is what a numpy user would write from the paper: 5x5 matrices, Rodrigues' formulas
with a small-angle branch (np.where), ``@`` for products, V⁻¹ from eq. (146) and Q of eq. (180) by 3x3 matrix
products. Both sides get the same tangents; our side is timed on its group objects (quaternion storage), the
baseline on its matrices, each built before timing. The baseline is checked against ours on 64 elements first.
There is no target: the rows are information (``result`` reads ``info``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

OPS = ("exp", "log", "compose", "inverse", "act", "adjoint", "jr")
SINGLE_OPS = ("exp", "log", "compose", "act")


def _skew(w: np.ndarray) -> np.ndarray:
    z = np.zeros(w.shape[:-1])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([np.stack([z, -zz, y], -1), np.stack([zz, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _coefficients(t: np.ndarray) -> tuple:
    """sin t/t, (1 - cos t)/t², (t - sin t)/t³ with their series below 1e-4."""
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t * t / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t * t / 24.0, (1.0 - np.cos(ts)) / ts ** 2)
    c = np.where(small, 1.0 / 6.0 - t * t / 120.0, (ts - np.sin(ts)) / ts ** 3)
    return a, b, c


def naive_exp(tau: np.ndarray) -> np.ndarray:
    w = tau[..., 6:]
    t = np.linalg.norm(w, axis=-1)
    a, b, c = _coefficients(t)
    K = _skew(w)
    K2 = K @ K
    eye = np.eye(3)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    V = eye + b[..., None, None] * K + c[..., None, None] * K2
    M = np.zeros(tau.shape[:-1] + (5, 5))
    M[..., :3, :3] = R
    M[..., :3, 3] = np.einsum("...ij,...j->...i", V, tau[..., 3:6])
    M[..., :3, 4] = np.einsum("...ij,...j->...i", V, tau[..., :3])
    M[..., 3, 3] = M[..., 4, 4] = 1.0
    return M


def naive_log(M: np.ndarray) -> np.ndarray:
    R = M[..., :3, :3]
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    t = np.arccos(cos_t)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    f = np.where(small, 0.5 + t * t / 12.0, ts / (2.0 * np.sin(ts)))
    w = f[..., None] * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                                 R[..., 1, 0] - R[..., 0, 1]], -1)
    K = _skew(w)
    g = np.where(small, 1.0 / 12.0, (1.0 - ts * np.sin(ts) / (2.0 * (1.0 - np.cos(ts)))) / ts ** 2)
    Vi = np.eye(3) - 0.5 * K + g[..., None, None] * (K @ K)
    rho = np.einsum("...ij,...j->...i", Vi, M[..., :3, 4])
    nu = np.einsum("...ij,...j->...i", Vi, M[..., :3, 3])
    return np.concatenate([rho, nu, w], axis=-1)


def naive_inverse(M: np.ndarray) -> np.ndarray:
    Rt = np.swapaxes(M[..., :3, :3], -1, -2)
    out = np.zeros_like(M)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -(Rt @ M[..., :3, 3:])
    out[..., 3, 3] = out[..., 4, 4] = 1.0
    return out


def naive_act(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", M[..., :3, :3], p) + M[..., :3, 4]


def naive_adjoint(M: np.ndarray) -> np.ndarray:
    R = M[..., :3, :3]
    out = np.zeros(M.shape[:-2] + (9, 9))
    for i in range(3):
        out[..., 3 * i:3 * i + 3, 3 * i:3 * i + 3] = R
    out[..., :3, 6:] = _skew(M[..., :3, 4]) @ R
    out[..., 3:6, 6:] = _skew(M[..., :3, 3]) @ R
    return out


def _q(rho: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Q(ρ, θ) of eq. (180) by matrix products."""
    t = np.linalg.norm(w, axis=-1)
    small = t < 1e-2
    ts = np.where(small, 1.0, t)
    s, c = np.sin(ts), np.cos(ts)
    a = np.where(small, 1.0 / 6.0, (ts - s) / ts ** 3)
    b = np.where(small, 1.0 / 24.0, (ts ** 2 + 2.0 * c - 2.0) / (2.0 * ts ** 4))
    d = np.where(small, 1.0 / 120.0, (2.0 * ts - 3.0 * s + ts * c) / (2.0 * ts ** 5))
    P, W = _skew(rho), _skew(w)
    WP, PW, WW = W @ P, P @ W, W @ W
    WPW = WP @ W
    a, b, d = a[..., None, None], b[..., None, None], d[..., None, None]
    return (0.5 * P + a * (WP + PW + WPW) + b * (W @ WP + PW @ W - 3.0 * WPW)
            + d * (WPW @ W + W @ WPW))


def naive_jr(tau: np.ndarray) -> np.ndarray:
    w = -tau[..., 6:]  # Jr(τ) = Jl(-τ)
    t = np.linalg.norm(w, axis=-1)
    _, b, c = _coefficients(t)
    K = _skew(w)
    Jl = np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)
    out = np.zeros(tau.shape[:-1] + (9, 9))
    for i in range(3):
        out[..., 3 * i:3 * i + 3, 3 * i:3 * i + 3] = Jl
    out[..., :3, 6:] = _q(-tau[..., :3], w)
    out[..., 3:6, 6:] = _q(-tau[..., 3:6], w)
    return out


def _matrix(lie: Any, X: Any) -> np.ndarray:
    return np.asarray(X.matrix())


def cross_check(lie: Any, seed: int = 5) -> list[str]:
    """Problems where the baseline and ours disagree on 64 elements (empty when they agree to 1e-9)."""
    rng = np.random.default_rng(seed)
    tau, sigma, pts = rng.normal(size=(64, 9)), rng.normal(size=(64, 9)), rng.normal(size=(64, 3))
    X, Y = lie.SE23.exp(tau), lie.SE23.exp(sigma)
    MX, MY = naive_exp(tau), naive_exp(sigma)
    checks = {
        "exp": (_matrix(lie, X), MX),
        "log": (X.log(), naive_log(MX)),
        "compose": (_matrix(lie, X.compose(Y)), MX @ MY),
        "inverse": (_matrix(lie, X.inverse()), naive_inverse(MX)),
        "act": (X.act(pts), naive_act(MX, pts)),
        "adjoint": (X.adjoint(), naive_adjoint(MX)),
        "jr": (lie.SE23.jr(tau), naive_jr(tau)),
    }
    out = []
    for op, (a, b) in checks.items():
        err = float(np.max(np.abs(np.asarray(a) - b)))
        if not err <= 1e-9:
            out.append(f"SE23 {op}: ours and the naive numpy baseline differ by {err:.2e}")
    return out


def calls(lie: Any, n: int, seed: int, index: int | slice) -> tuple[dict[str, Callable], dict[str, Callable]]:
    """(ours, baseline) zero-argument callables per op, on the same tangents (9 per element) and points."""
    rng = np.random.default_rng(seed)
    tau_all, sigma_all, pts_all = rng.normal(size=(n, 9)), rng.normal(size=(n, 9)), rng.normal(size=(n, 3))
    tau, sigma, pts = (np.ascontiguousarray(a[index]) for a in (tau_all, sigma_all, pts_all))
    G = lie.SE23
    X, Y = G.exp(tau), G.exp(sigma)
    MX, MY = naive_exp(tau), naive_exp(sigma)
    ours = {"exp": lambda: G.exp(tau), "log": lambda: X.log(), "compose": lambda: X.compose(Y),
            "inverse": lambda: X.inverse(), "act": lambda: X.act(pts), "adjoint": lambda: X.adjoint(),
            "jr": lambda: G.jr(tau)}
    naive = {"exp": lambda: naive_exp(tau), "log": lambda: naive_log(MX), "compose": lambda: MX @ MY,
             "inverse": lambda: naive_inverse(MX), "act": lambda: naive_act(MX, pts),
             "adjoint": lambda: naive_adjoint(MX), "jr": lambda: naive_jr(tau)}
    return ours, naive
