"""Global initialisation, lost detection and recovery (issue 15): the registration, the initialiser's hypotheses,
the self-starting filter in replay, the simulator's kidnap."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation.eval.metrics import ate
from lie_estimation.eval.trajectory import associate
from lie_estimation.filter.auto_start import AutoStartTimeline, make_auto_filter
from lie_estimation.filter.global_init import GlobalInitialiser, check_map_for_auto
from lie_estimation.filter.params import FilterParams
from lie_estimation.filter.registration import gauss_newton, weighted_kabsch
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se3 import SE3
from lie_estimation.pipelines.kidnap import Kidnap, baseline_config
from lie_estimation.pipelines.replay import ReplayParams, replay
from lie_estimation.pipelines.simulate import SimulationConfig, simulate
from lie_estimation.sensors.cartesian import CartesianLandmarkModel
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.sensors.polar import PolarLandmarkModel

NS = 1_000_000_000


def _map(group, n=8, seed=0):
    rng = np.random.default_rng(seed)
    return LandmarkMap.from_arrays(np.arange(n), rng.uniform(-6, 6, (n, group.dim)))


def _run(init, truth_at, lm, model, group, twist, seconds=2.0, per_message=1, sigma=1e-4):
    """Feed odometry at 10 Hz with a constant twist and, after each, ``per_message`` readings (noise-free
    predictions with covariance σ²); returns every answer."""
    out, k = [], 0
    ids = lm.ids.tolist()
    for i in range(int(seconds * 10) + 1):
        t = i * NS // 10
        res = init.odometry(t, twist, np.eye(group.DoF) * 1e-6)
        out.append(res)
        X = truth_at(i / 10)
        sel = [ids[(k + j) % len(ids)] for j in range(per_message)]
        k += per_message
        y = np.array([model.predict(X, lm[j])[0] for j in sel])
        m = y.shape[1]
        init.landmarks(t, sel, y, np.broadcast_to(np.eye(m) * sigma**2, (len(sel), m, m)))
    return [r for r in out if r is not None]


@pytest.mark.parametrize("group,model", [(SE2, CartesianLandmarkModel()), (SE3, CartesianLandmarkModel()),
                                         (SE2, PolarLandmarkModel(SE2.from_xytheta(0.2, 0.0, 0.0)))])
def test_registration_exact_on_noiseless_readings_one_landmark_per_message(group, model):
    """One reading per message (as on UTIAS), the odometry composed between them: the committed pose is the true
    one at the commit's stamp, to the noise-free precision."""
    lm = _map(group)
    X0 = group.random(np.random.default_rng(3))
    twist = np.array([0.5, 0.0, 0.2]) if group is SE2 else np.array([0.5, 0.0, 0.1, 0.0, 0.05, 0.2])
    truth_at = lambda s: X0.rplus(twist * s)  # noqa: E731
    field = "polar" if isinstance(model, PolarLandmarkModel) else "cartesian"
    init = GlobalInitialiser(group, lm, model, field, extrinsic=getattr(model, "extrinsic", None), noise="density")
    res = [r for r in _run(init, truth_at, lm, model, group, twist) if r.committed]
    assert res, "never committed"
    r = res[0]
    assert r.held >= group.dim + 1
    err = r.X.rminus(truth_at(r.stamp_ns / NS))
    assert np.max(np.abs(err)) < 1e-5
    assert np.all(np.linalg.eigvalsh(r.P) > 0)


def test_weighted_kabsch_and_gauss_newton_exact():
    rng = np.random.default_rng(1)
    X = SE3.random(rng)
    q = rng.normal(size=(6, 3)) * 3
    b = X.act(q)
    R, t = weighted_kabsch(q, b, rng.uniform(0.5, 2, 6))
    np.testing.assert_allclose(R, X.matrix()[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, X.params[:3], atol=1e-12)
    Xg, P, d2 = gauss_newton(X.rplus(np.full(6, 0.05)), q, np.broadcast_to(np.eye(3) * 0.01, (6, 3, 3)), b)
    assert np.max(np.abs(Xg.rminus(X))) < 1e-9 and np.max(d2) < 1e-12


def test_hessian_covariance_matches_monte_carlo_spread():
    """The registration's covariance (inverse information) against the spread of 400 noisy registrations."""
    rng = np.random.default_rng(5)
    X = SE2.from_xytheta(1.0, -2.0, 0.7)
    b = rng.uniform(-5, 5, (5, 2))
    C = np.broadcast_to(np.diag([0.05, 0.1]) ** 2, (5, 2, 2))
    q_true = X.inverse().act(b)
    errs, P = [], None
    for _ in range(400):
        q = q_true + rng.normal(size=(5, 2)) * np.array([0.05, 0.1])
        R, t = weighted_kabsch(q, b)
        M = np.eye(3)
        M[:2, :2], M[:2, 2] = R, t
        Xh, P, _ = gauss_newton(SE2.from_matrix(M), q, C, b)
        errs.append(Xh.rminus(X))
    S = np.cov(np.array(errs).T)
    ratio = np.diag(S) / np.diag(P)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


def _square_readings(ids, pts):
    return LandmarkEvent(0, np.array(ids), np.array(pts, dtype=float), np.broadcast_to(np.eye(2) * 1e-4, (3, 2, 2)))


def test_symmetric_map_no_commit_until_disambiguated():
    """A square of landmarks seen as two sets of readings that fit it equally well under a quarter turn: no
    commit (``ambiguous``) until more readings favour one pose, then the right one."""
    lm = LandmarkMap.from_arrays([0, 1, 2, 3], [[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0]])
    init = GlobalInitialiser(SE2, lm, CartesianLandmarkModel(), noise="density")
    pts = [[2.0, 0.0], [0.0, 2.0], [0.0, -2.0]]
    zero, cov = np.zeros(3), np.eye(3) * 1e-8
    init.odometry(0, zero, cov)
    init.landmarks(1, [0, 1, 3], pts, np.broadcast_to(np.eye(2) * 1e-4, (3, 2, 2)))   # at the identity
    init.landmarks(2, [1, 2, 0], pts, np.broadcast_to(np.eye(2) * 1e-4, (3, 2, 2)))   # a quarter turn
    r = init.odometry(NS // 10, zero, cov)
    assert not r.committed and r.reason == "ambiguous"
    assert r.scores[1] - r.scores[0] < 1.0  # both explain half of the readings
    init.landmarks(NS // 10 + 1, [0, 1, 2, 3], [[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0]],
                   np.broadcast_to(np.eye(2) * 1e-4, (4, 2, 2)))
    init.landmarks(NS // 10 + 2, [0, 1, 2, 3], [[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0]],
                   np.broadcast_to(np.eye(2) * 1e-4, (4, 2, 2)))
    r = init.odometry(2 * NS // 10, zero, cov)
    assert r.committed, r.reason
    assert np.max(np.abs(r.X.rminus(SE2.identity()))) < 1e-3


def test_map_too_small_and_unknown_ids():
    with pytest.raises(ValueError, match="at least 3 landmarks"):
        check_map_for_auto(LandmarkMap.from_arrays([0, 1], [[0, 0, 0], [1, 0, 0]]), 3)
    with pytest.raises(ValueError, match="on one line"):
        check_map_for_auto(LandmarkMap.from_arrays([0, 1, 2], [[0, 0, 0], [1, 0, 0], [2, 0, 0]]), 3)
    with pytest.raises(ValueError, match="at least 2 landmarks"):
        make_auto_filter(SE2, FilterParams(initial_pose="auto"), LandmarkMap.from_arrays([4], [[1.0, 2.0]]),
                         "cartesian")
    lm = _map(SE2)
    init = GlobalInitialiser(SE2, lm, CartesianLandmarkModel())
    init.landmarks(0, [99, 0], [[1.0, 0.0], [0.0, 1.0]], 0.1)
    assert init.unknown_ids == 1 and init.held == 1


def _sim_bag(tmp_path, name, cfg, kidnap=None):
    sim = simulate(cfg, kidnap)
    bag, mp = tmp_path / name, tmp_path / f"{name}.yaml"
    sim.write_bag(bag)
    sim.write_map(mp)
    return sim, bag, mp


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_replay_auto_commits_right_pose_and_matches_ground_truth_start(tmp_path, seed):
    cfg = SimulationConfig(group="se2", seed=seed, duration=8.0, scenario=("circle", "figure8", "random_walk")[seed])
    sim, bag, mp = _sim_bag(tmp_path, "run", cfg)
    gt = replay(bag, mp, ReplayParams(initial_pose="ground_truth"))
    auto = replay(bag, mp, ReplayParams(initial_pose="auto"))
    assert gt.start == {"start": "ground_truth"} and gt.notes[-1].startswith("start: ground_truth")
    assert auto.start["start"] == "auto" and auto.start["relocalisations"] == 0
    assert 0 < auto.start["commit_time_s"] <= 5.0
    assert "committed" in auto.notes[-1]
    est = auto.run.estimates
    t_c = int(est.stamps[0])
    assert t_c == sim.stamps_ns[0] + round(auto.start["commit_time_s"] * NS)
    j = int(np.searchsorted(sim.stamps_ns, t_c))
    err = sim.truth[j].rminus(est.poses[0])
    assert np.linalg.norm(err[:2]) < 0.5 and abs(err[2]) < 0.2  # never a wrong commit
    ate = lambda r: r.report.to_dict()["ate"]["position_rmse_m"]  # noqa: E731
    assert ate(auto) <= 1.1 * ate(gt) + 0.005


def test_kidnap_detected_and_recovered(tmp_path):
    cfg = SimulationConfig(group="se2", seed=4, duration=10.0)
    clean = simulate(cfg)
    sim, bag, mp = _sim_bag(tmp_path, "kid", cfg, Kidnap(5.0, (2.0, -1.0, 1.5)))
    # the odometry is the clean run's, the truth jumps at 5 s
    np.testing.assert_array_equal(sim.twists, clean.twists)
    k = int(np.searchsorted(sim.stamps_ns - sim.stamps_ns[0], 5 * NS))
    assert np.allclose(sim.truth[k - 1].params, clean.truth[k - 1].params)
    assert np.linalg.norm(sim.truth[k].params[:2] - clean.truth[k].params[:2]) > 1.0
    r = replay(bag, mp, ReplayParams(initial_pose="auto"))
    assert r.start["relocalisations"] == 1
    assert 5.0 <= r.start["lost_at_s"][0] <= 10.0 and r.start["recovered_at_s"][0] <= 15.0
    est = r.run.estimates
    t_r = sim.stamps_ns[0] + round(r.start["recovered_at_s"][0] * NS)
    i = int(np.searchsorted(est.stamps, t_r))
    j = int(np.searchsorted(sim.stamps_ns, est.stamps[i]))
    err = sim.truth[j].rminus(est.poses[i])
    assert np.linalg.norm(err[:2]) < 0.5 and abs(err[2]) < 0.2
    assert isinstance(make_auto_filter(SE2, FilterParams(), _map(SE2), "cartesian"), AutoStartTimeline)
    # the baseline of the study: the whole path moved by the same kidnap, no jump; the kidnapped path after 5 s
    moved = simulate(cfg, Kidnap(5.0, (2.0, -1.0, 1.5), whole_path=True))
    np.testing.assert_array_equal(moved.twists, clean.twists)
    np.testing.assert_allclose(moved.truth[k:].params, sim.truth[k:].params, atol=1e-12)
    assert np.linalg.norm(moved.truth[0].params[:2] - clean.truth[0].params[:2]) > 1.0
    steps = lambda s: s.truth[:-1].between(s.truth[1:]).params  # noqa: E731
    np.testing.assert_allclose(steps(moved), steps(clean), atol=1e-9)  # no jump anywhere
    # the like-for-like baseline of the target: that run among the kidnapped run's landmarks (the simulator would
    # otherwise lay them out over the moved path's box) reads after 5 s what the kidnapped run reads, noise included
    base, base_bag, base_mp = _sim_bag(tmp_path, "base", baseline_config(cfg, sim.truth),
                                       Kidnap(5.0, (2.0, -1.0, 1.5), whole_path=True))
    np.testing.assert_array_equal(base.landmark_positions, sim.landmark_positions)
    assert not np.array_equal(moved.landmark_positions, sim.landmark_positions)
    after = lambda s: [o for o in s.readings if o.tick >= k]  # noqa: E731
    assert len(after(base)) == len(after(sim)) > 10
    for a, b in zip(after(base), after(sim)):
        assert a.stamp_ns == b.stamp_ns and np.array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.points, b.points, atol=1e-9)
    # ATE after the recovery within 1.2x of the un-kidnapped run's over the same span (issue 15)
    clean = replay(base_bag, base_mp, ReplayParams(initial_pose="ground_truth"))

    def ate_after_recovery(result):
        a = associate(result.run.estimates[np.flatnonzero(result.run.estimates.stamps >= t_r)],
                      result.bag.ground_truth)
        return ate(a.est.poses, a.gt.poses).position_rmse

    kidnapped, unkidnapped = ate_after_recovery(r), ate_after_recovery(clean)
    assert kidnapped <= 1.2 * unkidnapped, (kidnapped, unkidnapped)


def test_smoothing_with_auto_start_needs_no_pose(tmp_path):
    from lie_estimation.pipelines.smooth import smooth_bag

    _, bag, mp = _sim_bag(tmp_path, "sm", SimulationConfig(group="se2", seed=5, duration=6.0))
    ate = {ip: smooth_bag(bag, mp, ReplayParams(initial_pose=ip)).report.to_dict()["ate"]["position_rmse_m"]
           for ip in ("ground_truth", "auto")}
    assert ate["auto"] <= 1.05 * ate["ground_truth"] + 1e-3
    with pytest.raises(ValueError, match="needs a landmark map"):
        smooth_bag(bag, None, ReplayParams(initial_pose="auto", mode="se2"))


def test_backwards_clock_jump_returns_to_initialising():
    """A bag played in a loop: the self-starting filter searches again instead of resuming from the old commit."""
    lm = _map(SE2)
    tl = make_auto_filter(SE2, FilterParams(initial_pose="auto"), lm, "cartesian")
    X = SE2.from_xytheta(1.0, 2.0, 0.3)
    model = CartesianLandmarkModel()

    def feed(t0):
        for i in range(6):
            t = t0 + i * NS // 10
            tl.add(OdometryEvent(t, np.zeros(3), np.eye(3) * 1e-4))
            ids = lm.ids[:4]
            y = np.array([model.predict(X, lm[j])[0] for j in ids])
            tl.add(LandmarkEvent(t, ids, y, np.broadcast_to(np.eye(2) * 1e-4, (4, 2, 2))))

    feed(100 * NS)
    assert tl.tracking and len(tl.commits) == 1
    tl.add(OdometryEvent(10 * NS, np.zeros(3), np.eye(3) * 1e-4))  # 90 s back
    assert tl.status == "initialising"
    feed(10 * NS + 1)
    assert tl.tracking and len(tl.commits) == 2
    assert np.max(np.abs(tl.eskf.X.rminus(X))) < 1e-3


def test_registration_exact_on_noiseless_stereo_pixels():
    """Stereo pixel readings (one landmark per message), triangulated by their own model and polished on the
    pixel residuals: the committed pose is the true one."""
    from lie_estimation.sensors.stereo import StereoLandmarkModel

    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(4, 9, 8), rng.uniform(-2, 2, 8), rng.uniform(-1, 1, 8)])
    lm = LandmarkMap.from_arrays(np.arange(8), pts)
    optical = np.eye(4)
    optical[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # z forward = body x
    S = SE3.from_matrix(optical)
    model = StereoLandmarkModel(dict(fu=480.0, fv=480.0, cu=320.0, cv=240.0, baseline=0.3), S)
    X0 = SE3.exp(np.array([0.3, -0.2, 0.1, 0.02, -0.03, 0.1]))
    twist = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.05])
    init = GlobalInitialiser(SE3, lm, model, "stereo", extrinsic=S, noise="density")
    res = [r for r in _run(init, lambda s: X0.rplus(twist * s), lm, model, SE3, twist, sigma=1e-3) if r.committed]
    assert res, "never committed"
    assert np.max(np.abs(res[0].X.rminus(X0.rplus(twist * res[0].stamp_ns / NS)))) < 1e-4
