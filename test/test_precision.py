"""Precision sweep of Exp, Log and the Jacobians against an independent mpmath reference.

Normative bounds (project issue): Exp and Jr/Jl/inverses within 1e-13 absolute; Log(Exp(tau))
within 1e-12 absolute away from pi and within 1e-8 at pi-1e-8; Log at exactly pi returns a
valid angle-axis. Angles pi-1e-4 and pi-1e-6 count as "away from pi".
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import pytest

# The reference module sits next to this file; adding the directory explicitly keeps the
# import working whether or not test/ becomes a package (``test`` also names a stdlib package).
sys.path.insert(0, str(Path(__file__).resolve().parent))
import mp_reference as ref  # noqa: E402

from lie_estimation import SE2, SE3, SE23, SO2, SO3  # noqa: E402

GROUP_CLASSES = {"SO2": SO2, "SE2": SE2, "SO3": SO3, "SE3": SE3, "SE23": SE23}

EXP_ATOL = 1e-13
BATCH_SCALAR_ATOL = 4e-15  # a few ulp of O(1) values: batch and single paths agree to rounding
JAC_ATOL = 1e-13
LOG_ATOL = 1e-12
LOG_ATOL_PI_MINUS_1E8 = 1e-8
PI_ATOL = 1e-12

ANGLES: List[Tuple[str, float]] = [
    ("0", 0.0),
    ("1e-12", 1e-12),
    ("1e-09", 1e-9),
    ("1e-06", 1e-6),
    ("1e-04", 1e-4),
    ("0.1", 0.1),
    ("1", 1.0),
    ("3", 3.0),
    ("pi-1e-04", np.pi - 1e-4),
    ("pi-1e-06", np.pi - 1e-6),
    ("pi-1e-08", np.pi - 1e-8),
    ("pi", np.pi),
]

# Planar groups have only two rotation "axes" (signs); SO2 has nothing else to vary.
N_AXES = {"SO2": 2, "SE2": 3, "SO3": 3, "SE3": 3, "SE23": 3}
_SEED = 20240611
JACOBIANS = ("jr", "jl", "jr_inv", "jl_inv")


def _rotation_slice(group: str) -> slice:
    return {"SO2": slice(0, 1), "SE2": slice(2, 3), "SO3": slice(0, 3), "SE3": slice(3, 6), "SE23": slice(6, 9)}[group]


def make_tau(group: str, angle: float, axis: int) -> np.ndarray:
    """Tangent vector with rotation angle ``angle`` about seeded random axis number ``axis``.

    The axis (and, for SE groups, rho) depends only on (group, axis), so one axis is swept
    through all angles. For SE groups rho has a random direction and norm in [0.5, 1.5].
    """
    rng = np.random.default_rng([_SEED, ref.GROUPS.index(group), axis])
    if group in ("SO2", "SE2"):
        rot = np.array([angle if axis % 2 == 0 else -angle])
    else:
        direction = rng.standard_normal(3)
        rot = angle * (direction / np.linalg.norm(direction))
    if group in ("SO2", "SO3"):
        return rot
    n = {"SE2": 2, "SE3": 3, "SE23": 6}[group]  # SE23: (rho, nu) drawn as one vector
    rho = rng.standard_normal(n)
    rho *= rng.uniform(0.5, 1.5) / np.linalg.norm(rho)
    return np.concatenate([rho, rot])


@dataclass(frozen=True)
class Case:
    group: str
    label: str
    angle: float
    axis: int

    @property
    def id(self) -> str:
        return f"{self.group}-theta={self.label}-axis{self.axis}"

    @property
    def tau(self) -> np.ndarray:
        return make_tau(self.group, self.angle, self.axis)

    @property
    def cls(self):
        return GROUP_CLASSES[self.group]

    def reference(self) -> Dict[str, np.ndarray]:
        return ref.reference_values(self.group, tuple(float(t) for t in self.tau))


CASES = [
    Case(g, label, angle, axis)
    for g in ref.GROUPS
    for axis in range(N_AXES[g])
    for label, angle in ANGLES
]
NON_PI_CASES = [c for c in CASES if c.label != "pi"]
PI_CASES = [c for c in CASES if c.label == "pi"]


def _ids(cases: List[Case]) -> List[str]:
    return [c.id for c in cases]


def assert_close(actual, expected, atol: float, what: str) -> None:
    """Absolute comparison that reports the measured max error (the number the lead needs)."""
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    assert np.all(np.isfinite(actual)), f"{what}: non-finite values {actual}"
    err = float(np.max(np.abs(actual - expected))) if actual.size else 0.0
    assert err <= atol, f"{what}: max abs error {err:.3e} > {atol:.0e}"


def align_quaternion(group: str, params: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Flip the reference quaternion onto the library's hemisphere.

    q and -q are the same rotation and the API fixes no hemisphere; at |tau| ~ pi the rounding
    of tau alone decides the sign of w, so only the element, not the sign, is meaningful.
    """
    if group not in ("SO3", "SE3", "SE23"):
        return expected
    qs = slice(3, 7) if group == "SE23" else slice(-4, None)
    q, q_ref = params[..., qs], expected[..., qs]
    if float(np.dot(q, q_ref)) < 0.0:
        expected = expected.copy()
        expected[..., qs] = -q_ref
    return expected


# --------------------------------------------------------------------------------------
# Self-checks of the reference (run at mpmath precision, independent of the library)
# --------------------------------------------------------------------------------------

_SELF_CHECK_CASES = [c for c in CASES if c.axis == 0 and c.label in ("0", "1e-12", "1", "pi-1e-08", "pi")]


@pytest.mark.parametrize("case", _SELF_CHECK_CASES, ids=_ids(_SELF_CHECK_CASES))
def test_reference_expm_matches_rodrigues(case: Case) -> None:
    diff = ref.exp_matrix(case.group, case.tau) - ref.exp_rodrigues(case.group, case.tau)
    assert ref.ctx.mnorm(diff, 1) < ref.ctx.mpf("1e-30")


@pytest.mark.parametrize("case", _SELF_CHECK_CASES, ids=_ids(_SELF_CHECK_CASES))
def test_reference_jl_is_jr_of_minus_tau_and_ad_jr(case: Case) -> None:
    tau = case.tau
    Jl = ref.jl(case.group, tau)
    assert ref.ctx.mnorm(Jl - ref.jr(case.group, -tau), 1) < ref.ctx.mpf("1e-30")
    Ad = ref.big_adjoint(case.group, ref.exp_matrix(case.group, tau))
    assert ref.ctx.mnorm(Jl - Ad * ref.jr(case.group, tau), 1) < ref.ctx.mpf("1e-30")


@pytest.mark.parametrize(
    "case",
    [c for c in _SELF_CHECK_CASES if c.label in ("1", "pi")],
    ids=_ids([c for c in _SELF_CHECK_CASES if c.label in ("1", "pi")]),
)
def test_reference_jr_is_derivative_of_exp(case: Case) -> None:
    """Central difference of Exp at 40 digits: Exp(tau)^-1 dExp/dtau_j = hat(Jr e_j)."""
    c = ref.ctx
    g = case.group
    t = [c.mpf(float(x)) for x in case.tau]
    h = c.mpf("1e-12")
    Minv = c.inverse(ref.exp_matrix(g, case.tau))
    Jr = ref.jr(g, case.tau)
    for j in range(ref.DOF[g]):
        tp, tm = list(t), list(t)
        tp[j] += h
        tm[j] -= h
        # hat/expm on mpf lists directly: float() rounding of tau +- h would ruin the difference.
        Ep = c.expm(_hat_mp(g, tp))
        Em = c.expm(_hat_mp(g, tm))
        col = ref.vee(g, Minv * (Ep - Em) / (2 * h))
        for i in range(ref.DOF[g]):
            assert abs(col[i] - Jr[i, j]) < c.mpf("1e-20")


def _hat_mp(group: str, t: list):
    """hat() for mpf tangent values (ref.hat takes float64, which is exact but coarser)."""
    c = ref.ctx
    if group == "SO2":
        return c.matrix([[0, -t[0]], [t[0], 0]])
    if group == "SE2":
        return c.matrix([[0, -t[2], t[0]], [t[2], 0, t[1]], [0, 0, 0]])
    if group == "SO3":
        return ref.skew(t)
    if group == "SE23":
        return ref.hat_mp(group, t)
    out = c.matrix(4, 4)
    W = ref.skew(t[3:])
    for i in range(3):
        for j in range(3):
            out[i, j] = W[i, j]
        out[i, 3] = t[i]
    return out


@pytest.mark.parametrize("label", ["1", "pi-1e-08", "pi"])
def test_reference_quaternion_is_half_angle(label: str) -> None:
    c = ref.ctx
    angle = dict(ANGLES)[label]
    tau = make_tau("SO3", angle, 1)
    q = ref.matrix_to_params("SO3", ref.exp_matrix("SO3", tau))
    t = [c.mpf(float(x)) for x in tau]
    th = c.sqrt(sum(x * x for x in t))
    expected = [x / th * c.sin(th / 2) for x in t] + [c.cos(th / 2)]
    if expected[3] < 0:
        expected = [-x for x in expected]
    assert max(abs(a - b) for a, b in zip(q, expected)) < c.mpf("1e-30")


# --------------------------------------------------------------------------------------
# Library against the reference, one element at a time
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=_ids(CASES))
def test_exp(case: Case) -> None:
    expected = case.reference()
    X = case.cls.exp(case.tau)
    assert X.shape == ()
    assert_close(X.matrix(), expected["matrix"], EXP_ATOL, f"{case.id} exp matrix")
    params = np.asarray(X.params)
    assert_close(
        params, align_quaternion(case.group, params, expected["params"]), EXP_ATOL, f"{case.id} exp params"
    )


@pytest.mark.parametrize("func", JACOBIANS)
@pytest.mark.parametrize("case", CASES, ids=_ids(CASES))
def test_jacobian(case: Case, func: str) -> None:
    J = getattr(case.cls, func)(case.tau)
    assert_close(J, case.reference()[func], JAC_ATOL, f"{case.id} {func}")


@pytest.mark.parametrize("case", NON_PI_CASES, ids=_ids(NON_PI_CASES))
def test_log_of_exp(case: Case) -> None:
    atol = LOG_ATOL_PI_MINUS_1E8 if case.label == "pi-1e-08" else LOG_ATOL
    tau = case.tau
    assert_close(case.cls.exp(tau).log(), tau, atol, f"{case.id} log(exp)")


def _check_valid_log_at_pi(G, X, what: str) -> None:
    group = G.__name__
    tau = np.asarray(X.log())
    assert tau.shape == (ref.DOF[group],), f"{what}: log shape {tau.shape}"
    assert np.all(np.isfinite(tau)), f"{what}: log not finite: {tau}"
    angle = float(np.linalg.norm(tau[_rotation_slice(group)]))
    assert abs(angle - np.pi) <= PI_ATOL, f"{what}: log angle off pi by {abs(angle - np.pi):.3e}"
    assert_close(G.exp(tau).matrix(), X.matrix(), PI_ATOL, f"{what}: exp(log(X)) vs X")


@pytest.mark.parametrize("case", PI_CASES, ids=_ids(PI_CASES))
def test_log_at_pi_is_valid(case: Case) -> None:
    _check_valid_log_at_pi(case.cls, case.cls.exp(case.tau), f"{case.id} log")


def _exact_pi_element(group: str, axis: int):
    """Element whose rotation is exactly pi in storage (w == 0 / sin == 0), not via Exp."""
    G = GROUP_CLASSES[group]
    tau = make_tau(group, 1.0, axis)  # only the axis and rho are used
    if group == "SO2":
        return G(np.array([-1.0, 0.0]))
    if group == "SE2":
        return G(np.array([tau[0], tau[1], -1.0, 0.0]))
    u = tau[_rotation_slice(group)]
    q = np.concatenate([u / np.linalg.norm(u), [0.0]])
    if group == "SE23":
        return G(np.concatenate([tau[:3], q, tau[3:6]]))
    return G(q) if group == "SO3" else G(np.concatenate([tau[:3], q]))


_EXACT_PI = [(g, a) for g in ref.GROUPS for a in range(N_AXES[g] if g != "SO2" else 1)]


@pytest.mark.parametrize("group,axis", _EXACT_PI, ids=[f"{g}-theta=exact_pi-axis{a}" for g, a in _EXACT_PI])
def test_log_at_exact_pi_storage_is_valid(group: str, axis: int) -> None:
    X = _exact_pi_element(group, axis)
    _check_valid_log_at_pi(GROUP_CLASSES[group], X, f"{group} exact-pi axis{axis}")


# --------------------------------------------------------------------------------------
# Batched evaluation: the whole sweep as one batch, and a (3, 4) leading shape
# --------------------------------------------------------------------------------------


def _scalar_results(case: Case) -> Dict[str, np.ndarray]:
    G = case.cls
    X = G.exp(case.tau)
    out = {"matrix": X.matrix(), "params": X.params, "log": X.log()}
    for func in JACOBIANS:
        out[func] = getattr(G, func)(case.tau)
    return {k: np.asarray(v) for k, v in out.items()}


def _batch_results(G, taus: np.ndarray) -> Dict[str, np.ndarray]:
    X = G.exp(taus)
    assert X.shape == taus.shape[:-1]
    out = {"matrix": X.matrix(), "params": X.params, "log": X.log()}
    for func in JACOBIANS:
        out[func] = getattr(G, func)(taus)
    return {k: np.asarray(v) for k, v in out.items()}


def _check_batch_against_scalar_and_reference(cases, batch: Dict[str, np.ndarray]) -> None:
    """Every batch entry must equal the scalar call (to a few ulp) and meet the same reference bounds.

    ``cases`` is a list (batch shape (N,)) or an object array laid out like the batch.
    """
    layout = cases if isinstance(cases, np.ndarray) else np.array(cases, dtype=object)
    for idx, case in np.ndenumerate(layout):
        scalar = _scalar_results(case)
        expected = case.reference()
        for key, value in scalar.items():
            row = batch[key][idx]
            assert row.shape == value.shape, f"{case.id} batch {key}: shape {row.shape} != {value.shape}"
            # The two paths run the same formulas; numpy's vectorised tan may differ from libm's by one ulp.
            np.testing.assert_allclose(row, value, rtol=0, atol=BATCH_SCALAR_ATOL,
                                       err_msg=f"{case.id}: batch {key} != scalar {key}")
        assert_close(batch["matrix"][idx], expected["matrix"], EXP_ATOL, f"{case.id} batch exp matrix")
        params = batch["params"][idx]
        assert_close(
            params,
            align_quaternion(case.group, params, expected["params"]),
            EXP_ATOL,
            f"{case.id} batch exp params",
        )
        for func in JACOBIANS:
            assert_close(batch[func][idx], expected[func], JAC_ATOL, f"{case.id} batch {func}")
        if case.label != "pi":
            atol = LOG_ATOL_PI_MINUS_1E8 if case.label == "pi-1e-08" else LOG_ATOL
            assert_close(batch["log"][idx], case.tau, atol, f"{case.id} batch log(exp)")


@pytest.mark.parametrize("group", ref.GROUPS)
def test_whole_sweep_as_one_batch(group: str) -> None:
    cases = [c for c in CASES if c.group == group]
    taus = np.stack([c.tau for c in cases])
    assert taus.shape == (len(cases), ref.DOF[group])
    batch = _batch_results(GROUP_CLASSES[group], taus)
    n, d = ref.MATRIX_SIZE[group], ref.DOF[group]
    assert batch["matrix"].shape == (len(cases), n, n)
    assert batch["jr"].shape == (len(cases), d, d)
    assert batch["log"].shape == (len(cases), d)
    _check_batch_against_scalar_and_reference(cases, batch)


@pytest.mark.parametrize("group", ref.GROUPS)
def test_batch_with_leading_shape_3x4(group: str) -> None:
    # The 12 sweep angles fill a (3, 4) grid; axis 1 so this differs from the default axis 0.
    flat = [c for c in CASES if c.group == group and c.axis == 1]
    assert len(flat) == 12
    grid = np.empty((3, 4), dtype=object)
    for i, c in enumerate(flat):
        grid[np.unravel_index(i, (3, 4))] = c
    taus = np.stack([c.tau for c in flat]).reshape(3, 4, ref.DOF[group])
    batch = _batch_results(GROUP_CLASSES[group], taus)
    n, d = ref.MATRIX_SIZE[group], ref.DOF[group]
    assert batch["matrix"].shape == (3, 4, n, n)
    assert batch["params"].shape[:2] == (3, 4)
    for func in JACOBIANS:
        assert batch[func].shape == (3, 4, d, d)
    assert batch["log"].shape == (3, 4, d)
    _check_batch_against_scalar_and_reference(grid, batch)


@pytest.mark.parametrize("group", ref.GROUPS)
def test_log_at_exact_pi_storage_batched(group: str) -> None:
    G = GROUP_CLASSES[group]
    elements = [_exact_pi_element(group, a) for a in range(N_AXES[group])]
    X = G(np.stack([np.asarray(e.params) for e in elements]))
    logs = np.asarray(X.log())
    assert logs.shape == (len(elements), ref.DOF[group])
    assert np.all(np.isfinite(logs)), f"{group} exact-pi batch log not finite: {logs}"
    angles = np.linalg.norm(logs[:, _rotation_slice(group)], axis=-1)
    assert np.max(np.abs(angles - np.pi)) <= PI_ATOL, f"{group} exact-pi batch log angles {angles}"
    assert_close(G.exp(logs).matrix(), X.matrix(), PI_ATOL, f"{group} exact-pi batch exp(log(X)) vs X")
    for i, e in enumerate(elements):
        np.testing.assert_allclose(logs[i], np.asarray(e.log()), rtol=0, atol=BATCH_SCALAR_ATOL,
                                   err_msg=f"{group} exact-pi row {i}")
