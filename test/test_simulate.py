"""lie_estimation.pipelines.simulate: kinematics, noise statistics, sensor limits, outliers/dropouts, and the written bag."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE2
from lie_estimation.pipelines.simulate import SCENARIOS, SimulationConfig, simulate

ALL = [(s, g) for s in SCENARIOS for g in ("se2", "se3")]


def short(**kw):
    base = dict(duration=10.0, odom_rate=50.0, landmark_rate=10.0, seed=3)
    base.update(kw)
    return SimulationConfig(**base)


def tangent(sim, k):
    """The odometry message's twist k as a tangent vector of the group (per second)."""
    t = sim.twists[k]
    return t[[0, 1, 5]] if sim.group is SE2 else t


def true_tangent(sim, k):
    t = sim.true_twists[k]
    return t[[0, 1, 5]] if sim.group is SE2 else t


@pytest.mark.parametrize("scenario,group", ALL)
def test_twists_integrate_exactly_to_the_truth(scenario, group):
    sim = simulate(short(scenario=scenario, group=group))
    dt = 1.0 / sim.config.odom_rate
    n = len(sim.stamps_ns) - 1
    G = sim.group
    for k in range(1, n + 1, 7):
        X = sim.truth[k - 1] + true_tangent(sim, k) * dt
        np.testing.assert_allclose(sim.truth[k].rminus(X), 0.0, atol=1e-9)
    assert np.all(np.diff(sim.stamps_ns) == 20_000_000)
    assert sim.stamps_ns[0] == 1_700_000_000 * 10**9
    if G is SE2:
        np.testing.assert_array_equal(sim.twists[:, [2, 3, 4]], 0.0)


@pytest.mark.parametrize("scenario,group", ALL)
def test_dead_reckoning_integrates_the_noisy_twists(scenario, group):
    sim = simulate(short(scenario=scenario, group=group))
    dt = 1.0 / sim.config.odom_rate
    np.testing.assert_allclose(sim.dead_reckoning[0].rminus(sim.truth[0]), 0.0, atol=1e-12)
    for k in range(1, len(sim.stamps_ns), 11):
        D = sim.dead_reckoning[k - 1] + tangent(sim, k) * dt
        np.testing.assert_allclose(sim.dead_reckoning[k].rminus(D), 0.0, atol=1e-9)
    drift = np.linalg.norm(sim.dead_reckoning.translation - sim.truth.translation, axis=-1)
    assert drift[-1] > 0.0


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_circle_is_the_constant_twist_circle(group):
    sim = simulate(short(group=group, speed=0.5, radius=2.0))
    xi = np.array([0.5, 0, 0, 0, 0, 0.25])
    np.testing.assert_allclose(sim.true_twists, np.broadcast_to(xi, sim.true_twists.shape), atol=1e-12)
    p = sim.truth.translation
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1] - 2.0), 2.0, atol=1e-12)


def test_se3_figure8_moves_every_axis_and_returns():
    sim = simulate(short(scenario="figure8", group="se3", duration=30.0))
    spread = sim.true_twists.std(axis=0)
    assert (spread[[0, 3, 4, 5]] > 1e-3).all()  # forward speed varies, roll, pitch and yaw rates all move
    z = sim.truth.translation[:, 2]
    assert z.max() - z.min() > 1.0


def test_random_walk_stays_near_the_start():
    sim = simulate(SimulationConfig(scenario="random_walk", duration=120.0, radius=5.0, seed=9))
    d = np.linalg.norm(sim.truth.translation[:, :2], axis=-1)
    assert d.max() < 4 * 5.0


def test_odometry_noise_has_the_stated_covariance():
    sim = simulate(SimulationConfig(scenario="circle", group="se3", duration=100.0, odom_rate=100.0, seed=1))
    e = sim.twists - sim.true_twists
    n = len(e)
    np.testing.assert_allclose(sim.twist_covariance, np.diag([0.2, 0.2, 0.2, 0.1, 0.1, 0.1]) ** 2, rtol=1e-15)
    S = e.T @ e / n
    sd = np.sqrt(np.diag(sim.twist_covariance))
    # sample variances within 5 standard errors (sqrt(2/n) relative) of the truth, correlations near 0
    np.testing.assert_allclose(np.diag(S) / sd**2, 1.0, atol=5 * math.sqrt(2 / n))
    corr = S / np.outer(sd, sd)
    assert np.abs(corr - np.diag(np.diag(corr))).max() < 5 / math.sqrt(n)
    assert abs(e.mean()) < 5 * sd.max() / math.sqrt(n)


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_landmark_noise_matches_the_reported_covariances(group):
    sim = simulate(SimulationConfig(group=group, duration=60.0, fov=360.0, landmark_range_factor=0.2, seed=4))
    d2 = []
    for r in sim.readings:
        X = sim.truth[r.tick]
        pos = sim.landmark_positions[r.ids]
        e = r.points - X.inverse().act(pos)
        d2.extend(np.einsum("ki,kij,kj->k", e, np.linalg.inv(r.covariances), e))
        # the radial direction is the noisier one
        u = X.inverse().act(pos)
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        radial = np.einsum("ki,kij,kj->k", u, r.covariances, u)
        assert (radial >= sim.config.landmark_sigma**2 - 1e-15).all()
    d2 = np.array(d2)
    dim = sim.group.dim
    assert len(d2) > 1000
    assert abs(d2.mean() - dim) < 5 * math.sqrt(2 * dim / len(d2))


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_sensor_limits(group):
    cfg = SimulationConfig(group=group, duration=30.0, fov=90.0, vfov=60.0, range_min=1.0, range_max=6.0,
                           landmarks=80, seed=5)
    sim = simulate(cfg)
    total = 0
    for r in sim.readings:
        p = sim.truth[r.tick].inverse().act(sim.landmark_positions)
        rng_ = np.linalg.norm(p, axis=-1)
        az = np.abs(np.arctan2(p[:, 1], p[:, 0]))
        inside = (rng_ >= 1.0) & (rng_ <= 6.0) & (az <= math.radians(45))
        if group == "se3":
            inside &= np.abs(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))) <= math.radians(30)
        np.testing.assert_array_equal(np.sort(r.ids), np.flatnonzero(inside))
        total += len(r.ids)
    assert total > 100


def test_runs_are_deterministic_and_seeded():
    cfg = short(scenario="random_walk", group="se3", outliers=0.1, dropout=0.2)
    a, b = simulate(cfg), simulate(cfg)
    np.testing.assert_array_equal(a.truth.params, b.truth.params)
    np.testing.assert_array_equal(a.twists, b.twists)
    for x, y in zip(a.readings, b.readings):
        assert np.array_equal(x.points, y.points) and x.published == y.published
    c = simulate(dataclasses.replace(cfg, seed=4))
    assert not np.array_equal(a.twists, c.twists)


def test_outliers_change_only_the_outlying_observations():
    cfg = SimulationConfig(duration=60.0, seed=6)
    clean = simulate(cfg)
    dirty = simulate(dataclasses.replace(cfg, outliers=0.05, outlier_magnitude=3.0))
    np.testing.assert_array_equal(clean.twists, dirty.twists)
    n_out = n_all = 0
    for c, d in zip(clean.readings, dirty.readings):
        np.testing.assert_array_equal(c.ids, d.ids)
        np.testing.assert_array_equal(c.points[~d.outlier], d.points[~d.outlier])
        np.testing.assert_array_equal(c.covariances, d.covariances)
        truth = dirty.truth[d.tick].inverse().act(dirty.landmark_positions[d.ids[d.outlier]])
        np.testing.assert_allclose(np.linalg.norm(d.points[d.outlier] - truth, axis=-1), 3.0)
        assert not c.outlier.any()
        n_out += d.outlier.sum()
        n_all += len(d.ids)
    assert abs(n_out / n_all - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n_all)


def test_dropouts_and_unmapped_landmarks():
    cfg = SimulationConfig(duration=60.0, dropout=0.3, odom_dropout=0.1, unmapped=0.25, landmarks=200, seed=7)
    sim = simulate(cfg)
    pub = np.array([r.published for r in sim.readings])
    assert abs(pub.mean() - 0.7) < 4 * math.sqrt(0.21 / len(pub))
    assert sim.odom_published[0]
    assert abs(sim.odom_published.mean() - 0.9) < 4 * math.sqrt(0.09 / len(sim.odom_published))
    assert abs(sim.mapped.mean() - 0.75) < 4 * math.sqrt(0.1875 / 200)
    ids = [lm["id"] for lm in sim.map_dict()["landmarks"]]
    assert ids == [int(i) for i in sim.landmark_ids[sim.mapped]]
    # the clean run's odometry is the same: dropouts only remove messages
    np.testing.assert_array_equal(sim.twists, simulate(dataclasses.replace(cfg, dropout=0.0, odom_dropout=0.0)).twists)


def test_grid_layout_and_box():
    sim = simulate(short(group="se3", layout="grid", grid_spacing=2.0, box=(0, 0, -1, 4, 6, 1)))
    P = sim.landmark_positions
    assert len(P) == 3 * 4 * 2
    assert set(np.unique(P[:, 0])) == {0.0, 2.0, 4.0} and set(np.unique(P[:, 2])) == {-1.0, 1.0}


@pytest.mark.parametrize(
    "change",
    [dict(scenario="square"), dict(group="so3"), dict(landmark_rate=7.0), dict(ground_truth_rate=30.0),
     dict(duration=-1.0), dict(outliers=1.5), dict(fov=0.0), dict(range_min=9.0), dict(layout="hex"),
     dict(box=(0, 0, 1)), dict(box=(1, 0, 0, 1)), dict(landmark_covariance="sigma"), dict(odom_sigma_v=-0.1)],
)
def test_invalid_configs_rejected(change):
    with pytest.raises(ValueError):
        simulate(dataclasses.replace(SimulationConfig(), **change))


# ---------------------------------------------------------------------------------------------------------------
# written files
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("group,cov", [("se2", "full"), ("se3", "full"), ("se2", "sigma")])
def test_written_bag_holds_the_simulation(tmp_path, group, cov):
    pytest.importorskip("rosbags")
    from lie_estimation.io import bagio, clouds, messages

    extra = dict(landmark_covariance="sigma", landmark_range_factor=0.0) if cov == "sigma" else {}
    sim = simulate(short(group=group, dropout=0.2, odom_dropout=0.1, landmark_latency=0.015,
                         ground_truth_rate=25.0, **extra))
    path = tmp_path / "sim.mcap"
    counts = sim.write_bag(path)
    G = sim.group
    with bagio.open_bag(path) as bag:
        assert counts == {t: i.count for t, i in bag.topics.items()}
        assert counts[bagio.ODOM_TOPIC] == int(sim.odom_published.sum())
        assert counts[bagio.GROUND_TRUTH_TOPIC] == len(sim.ground_truth_ticks) == 251
        assert counts[bagio.LANDMARKS_TOPIC] == sum(r.published for r in sim.readings)
        order = [(m.log_time_ns, m.topic) for m in bag.raw()]
        assert [t for t, _ in order] == sorted(t for t, _ in order)
        odom = {}
        readings = []
        published_odom = {int(t) for t in sim.stamps_ns[sim.odom_published]}
        for raw in bag.raw():
            m = bag.deserialize(raw.data, raw.msgtype)
            if raw.topic == bagio.ODOM_TOPIC:
                r = bagio.decode_twist_cdr(raw.data)
                odom[r.stamp_ns] = (r, messages.pose_from_message(m, G))
                assert raw.log_time_ns == r.stamp_ns
            elif raw.topic == bagio.LANDMARKS_TOPIC:
                lm = clouds.landmarks_from_cloud(m, G.dim)
                assert raw.log_time_ns == lm.stamp_ns + 15_000_000
                # the odometry message of the same tick (unless dropped) came first
                assert (lm.stamp_ns in odom) == (lm.stamp_ns in published_odom)
                readings.append(lm)
            else:
                gt = messages.pose_from_message(m, G)
                k = int(np.searchsorted(sim.stamps_ns, gt.stamp_ns))
                assert gt.frame_id == "map"
                np.testing.assert_allclose(gt.pose.rminus(sim.truth[k]), 0.0, atol=1e-12)
    for k in np.flatnonzero(sim.odom_published):
        r, pose = odom[int(sim.stamps_ns[k])]
        assert r.frame_id == "base_link" and pose.frame_id == "odom"
        np.testing.assert_array_equal(r.twist, sim.twists[k])
        np.testing.assert_array_equal(r.covariance, sim.twist_covariance)
        np.testing.assert_allclose(pose.pose.rminus(sim.dead_reckoning[int(k)]), 0.0, atol=1e-12)
    published = [r for r in sim.readings if r.published]
    assert len(readings) == len(published)
    for got, want in zip(readings, published):
        np.testing.assert_array_equal(got.ids, want.ids)
        np.testing.assert_array_equal(got.points, want.points)
        if cov == "full":
            np.testing.assert_allclose(got.covariances, want.covariances, rtol=1e-15, atol=0)
        else:
            want_cov = np.broadcast_to(sim.config.landmark_sigma**2 * np.eye(G.dim), got.covariances.shape)
            np.testing.assert_allclose(got.covariances, want_cov, rtol=1e-15)


def test_rosbag2_directory_output_and_provenance(tmp_path):
    pytest.importorskip("rosbags")
    yaml = pytest.importorskip("yaml")

    cfg = short(seed=11)
    simulate(cfg).write_bag(tmp_path / "run")
    meta = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())
    stored = json.loads(meta["rosbag2_bagfile_information"]["custom_data"]["localisation.simulate"])
    assert stored == json.loads(json.dumps(dataclasses.asdict(cfg)))


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_map_yaml_round_trip(tmp_path, group):
    yaml = pytest.importorskip("yaml")
    sim = simulate(short(group=group, unmapped=0.3, landmarks=40))
    path = tmp_path / "map.yaml"
    sim.write_map(path)
    data = yaml.safe_load(path.read_text())
    assert data["frame_id"] == "map"
    got = {lm["id"]: lm["position"] for lm in data["landmarks"]}
    assert list(got) == [int(i) for i in sim.landmark_ids[sim.mapped]]
    for i, p in got.items():
        assert len(p) == sim.group.dim
        np.testing.assert_array_equal(p, sim.landmark_positions[i])
    with pytest.raises(FileExistsError):
        sim.write_map(path)
    sim.write_map(path, overwrite=True)


# ---------------------------------------------------------------------------------------------------------------
# Portability: the bundled bags are compared byte for byte (test_cli.py), on whatever machine runs the suite
# ---------------------------------------------------------------------------------------------------------------
PORTABILITY_CASES = [
    dict(scenario="circle", group="se2", fov=120.0),
    dict(scenario="figure8", group="se3", fov=120.0, vfov=90.0, outliers=0.1),
    dict(scenario="random_walk", group="se2", radius=0.5),  # leaves the radius: the steering branch runs
    dict(scenario="random_walk", group="se3", radius=0.5, landmark_covariance="sigma", landmark_range_factor=0.0),
    dict(scenario="figure8", group="se2", odom_dropout=0.1, dropout=0.2),
    dict(scenario="circle", group="se3", climb=0.1, unmapped=0.2),
]


def _written(tmp_path, name, cfg):
    sim = simulate(cfg)
    d = tmp_path / name  # the bag's metadata holds its file name: the same name in another directory
    d.mkdir()
    sim.write_bag(d / "run.mcap")
    sim.write_map(d / "run_map.yaml")
    return (d / "run.mcap").read_bytes() + (d / "run_map.yaml").read_bytes()


# Everything whose last bits may depend on the CPU: numpy picks SIMD loops of these ufuncs by CPU feature
# (numpy.lib.introspect.opt_func_info), glibc picks FMA/SSE2 builds of the libm functions, OpenBLAS picks kernels.
_UFUNCS = ("sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh", "arcsinh",
           "arccosh", "arctanh", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "cbrt", "power",
           "float_power", "hypot", "logaddexp", "logaddexp2", "dot", "einsum", "matmul", "inner", "vdot", "tensordot")
_LINALG = ("cholesky", "eigh", "eigvalsh", "eig", "svd", "qr", "solve", "inv", "det", "slogdet", "norm", "lstsq")
_LIBM = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh",
         "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "pow", "hypot", "cbrt")


def _nudged(f):
    """f with every floating-point result moved by one ulp: another machine's implementation."""
    def nudge(v):
        if isinstance(v, tuple):
            return type(v)(*map(nudge, v)) if hasattr(v, "_fields") else tuple(map(nudge, v))
        if isinstance(v, float) and not isinstance(v, np.floating):
            return math.nextafter(v, math.inf)
        a = np.asarray(v)
        return np.nextafter(a, np.inf) if a.dtype.kind == "f" else v

    return lambda *args, **kw: nudge(f(*args, **kw))


def test_bags_do_not_depend_on_the_machines_math_libraries(tmp_path, monkeypatch):
    # The bundled bags once differed on a machine without AVX-512: numpy's float64 tan there is libm's, on the
    # developer's machine SVML's, 1-2 ulp apart on some poses, and dead reckoning carried the difference to every
    # later message. Here every machine-dependent function answers one ulp off; the bytes must not change.
    from lie_estimation.lie import kernels as _math

    cases = [short(duration=3.0, **kw) for kw in PORTABILITY_CASES]
    reference = [_written(tmp_path, f"ref{i}", cfg) for i, cfg in enumerate(cases)]
    for name in _UFUNCS:
        monkeypatch.setattr(np, name, _nudged(getattr(np, name)))
    for name in _LINALG:
        monkeypatch.setattr(np.linalg, name, _nudged(getattr(np.linalg, name)))
    for name in _LIBM:
        monkeypatch.setattr(math, name, _nudged(getattr(math, name)))
    for backend in (_math.SCALAR, _math.VECTOR):
        for name in ("sin", "cos", "tan", "atan2"):
            monkeypatch.setattr(backend, name, _nudged(getattr(backend, name)))
    for i, cfg in enumerate(cases):
        assert _written(tmp_path, f"nudged{i}", cfg) == reference[i], f"{cfg.scenario} {cfg.group}: bytes differ"


_REGENERATE = """
import hashlib, sys, tempfile
from pathlib import Path
from lie_estimation.pipelines.simulate import SimulationConfig, simulate
d = Path(tempfile.mkdtemp())
for i, kw in enumerate(%r):
    sim = simulate(SimulationConfig(duration=3.0, odom_rate=50.0, landmark_rate=10.0, seed=3, **kw))
    sim.write_bag(d / f"{i}.mcap")
    sim.write_map(d / f"{i}.yaml")
    print(hashlib.sha256((d / f"{i}.mcap").read_bytes() + (d / f"{i}.yaml").read_bytes()).hexdigest())
"""


def test_bags_are_the_same_with_simd_paths_and_blas_kernels_switched_off():
    # The same check with the real alternatives of this machine: numpy without its dispatched SIMD targets
    # (on an AVX-512 machine this swaps SVML's tan for libm's), OpenBLAS on its most basic kernels, 1 or 2 threads.
    from numpy._core._multiarray_umath import __cpu_dispatch__

    repo = Path(__file__).resolve().parent.parent
    code = _REGENERATE % (PORTABILITY_CASES,)
    variants = [{}, {"NPY_DISABLE_CPU_FEATURES": " ".join(__cpu_dispatch__), "OPENBLAS_CORETYPE": "Prescott",
                     "OPENBLAS_NUM_THREADS": "1"}, {"OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}]
    digests = []
    for extra in variants:
        env = dict(os.environ, PYTHONPATH=str(repo), **extra)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        digests.append(r.stdout.split())
    assert digests[1] == digests[0] and digests[2] == digests[0]
