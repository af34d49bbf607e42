"""Online noise adaptation and the innovation whiteness check (lie_estimation/filter/adaptation.py, whiteness.py;
issue 19): recovery of a mis-scaled noise, ``none`` unchanged, the whiteness verdicts, --write-params, validation.
The full 20-seed measurements are scripts/adaptation_study.py (docs/eskf.md, "Noise adaptation")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lie_estimation.cli import main
from lie_estimation.filter.adaptation import AUTO_METHOD, NoiseAdaptationMixin, adaptation_options, adaptive_class, noise_diagnostics
from lie_estimation.filter.assembly import make_filter
from lie_estimation.filter.eskf import ESKF
from lie_estimation.filter.timeline import Timeline
from lie_estimation.filter.params import FilterParams, ParameterValueError, initial_state
from lie_estimation.filter.scalar_se2 import ScalarSE2ESKF
from lie_estimation.filter.whiteness import WhitenessMonitor
from lie_estimation.pipelines.params import ReplayParams
from lie_estimation.pipelines.replay import read_bag, replay, run_filter
from lie_estimation.pipelines.simulate import SimulationConfig, simulate
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se3 import SE3
from lie_estimation.sensors.landmarks import LandmarkMap



@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("adapt")
    sim = simulate(SimulationConfig(scenario="circle", duration=30.0, seed=3))
    bag, lmap = d / "sim.mcap", d / "sim_map.yaml"
    sim.write_bag(str(bag))
    sim.write_map(str(lmap))
    return bag, lmap


def _replay(sim_bag, **keys):
    return replay(*sim_bag, ReplayParams.from_dict(keys))


@pytest.fixture(scope="module")
def true_ate(sim_bag):
    return _replay(sim_bag).report.to_dict()["ate"]["position_rmse_m"]


@pytest.mark.parametrize("stated", [0.25, 4.0])
def test_adaptation_recovers_a_mis_scaled_noise(sim_bag, true_ate, stated):
    """Stated noise c times the truth (both sensors): the scales in use end near 1/c of it, i.e. the true noise,
    and the NEES is its expected 3 (the mis-stated filter's whiteness verdict is tested below)."""
    fixed = _replay(sim_bag, noise_adaptation="auto", odometry_noise_scale=stated, landmark_noise_scale=stated)
    a = fixed.run.noise["adaptation"]
    assert a["resolved_method"] == AUTO_METHOD == "vb"
    s = a["landmark_noise_scale"]["cartesian"]
    q = a["odometry_noise_scale"]
    assert 0.85 < s < 1.15, s  # the landmark noise: recovered within 15 %
    assert abs(math.log(q)) < 0.6 * abs(math.log(stated)), q  # the odometry noise: well on its way back
    report = fixed.report.to_dict()
    assert 0.7 * 3 < report["nees"]["mean"] < 1.5 * 3
    assert report["ate"]["position_rmse_m"] <= 1.1 * true_ate


def test_matching_recovers_the_landmark_scale(sim_bag):
    a = _replay(sim_bag, noise_adaptation="matching", landmark_noise_scale=4.0).run.noise["adaptation"]
    assert a["resolved_method"] == "matching" and 0.85 < a["landmark_noise_scale"]["cartesian"] < 1.15


def _filter(bag, lmap_path, monitor=True, **keys):
    """(timeline, run) of the replay's filter on a bag, built as replay builds it."""
    params = ReplayParams.from_dict(keys)
    lmap = LandmarkMap.from_yaml(lmap_path)
    group = SE2 if lmap.dim == 2 else SE3
    ev = read_bag(bag, lmap, params, group)
    X0, P0 = initial_state(group, params, ev.ground_truth)
    tl = make_filter(group, params, lmap, X0, P0, monitor=monitor)
    return tl, ev


def test_none_is_the_plain_filter_and_the_monitor_changes_no_number(sim_bag, tmp_path):
    """Default parameters: make_filter builds the plain classes (the code path of before); the replay's whiteness
    monitor (the adaptive class with nothing to adapt) gives the same estimates, bit for bit, on both paths (the
    scalar SE2 one and the generic one, SE3)."""
    sim = simulate(SimulationConfig(scenario="figure8", group="se3", duration=8.0, seed=1))
    sim.write_bag(str(tmp_path / "se3.mcap"))
    sim.write_map(str(tmp_path / "se3_map.yaml"))
    for path, lmap in (sim_bag, (tmp_path / "se3.mcap", tmp_path / "se3_map.yaml")):
        plain, ev = _filter(path, lmap, monitor=False)
        monitored, _ = _filter(path, lmap, monitor=True)
        assert not isinstance(plain.eskf, NoiseAdaptationMixin)
        if plain.eskf.group is SE2:
            assert type(plain.eskf) is ScalarSE2ESKF
        events = ev.events
        a, b = run_filter(events, plain), run_filter(events, monitored)
        assert np.array_equal(a.estimates.poses.params, b.estimates.poses.params)
        assert np.array_equal(a.estimates.covariances, b.estimates.covariances)
        assert a.counters == b.counters and a.noise is None and b.noise["whiteness"]


def test_scalar_and_generic_paths_adapt_alike(sim_bag):
    """The two hooks (scalar SE2 inline update, generic update) feed the same statistics."""
    keys = {"noise_adaptation": "auto", "landmark_noise_scale": 4.0, "odometry_noise_scale": 0.25}
    fast, ev = _filter(*sim_bag, **keys)
    events = ev.events[: len(ev.events) // 4]
    run_filter(events, fast)
    params = ReplayParams.from_dict(keys)
    f = fast.eskf
    eskf = adaptive_class(ESKF)(f._initial[0], f._initial[1], gate_probability=params.gate_probability,
                                adaptation=adaptation_options(params))
    run_filter(events, Timeline(eskf, LandmarkMap.from_yaml(sim_bag[1]), lag=params.lag, noise=params.noise))
    ra, rb = f.adaptation_report(), eskf.adaptation_report()
    assert ra["odometry_noise_scale"] == pytest.approx(rb["odometry_noise_scale"], rel=1e-6)
    assert ra["landmark_noise_scale"] == pytest.approx(rb["landmark_noise_scale"], rel=1e-6)
    assert ra["odometry_noise_scale"] != 0.25 and ra["landmark_noise_scale"]["cartesian"] != 4.0


@pytest.mark.parametrize("stated, verdict", [(1.0, "consistent"), (0.25, "over-confident"),
                                             (4.0, "under-confident")])
def test_whiteness_flags_a_mis_tuned_run_and_passes_a_tuned_one(sim_bag, stated, verdict):
    tl, ev = _filter(*sim_bag, odometry_noise_scale=stated, landmark_noise_scale=stated)
    run = run_filter(ev.events, tl)
    w = run.noise["whiteness"]["cartesian"]
    assert w["verdict"] == verdict, w
    values, warnings = noise_diagnostics(tl.eskf)  # what the node's /diagnostics shows
    assert dict(values)["whiteness.cartesian.verdict"] == verdict
    assert bool(warnings) == (verdict != "consistent")


def test_whiteness_monitor_sees_correlation():
    rng = np.random.default_rng(0)
    white, red = WhitenessMonitor(200), WhitenessMonitor(200)
    e = 0.0
    for _ in range(300):
        u = rng.standard_normal(2)
        white.observe("a", float(u @ u), u.tolist())
        e = 0.8 * e + 0.6 * rng.standard_normal()
        red.observe("a", 2 * e * e, [e, e])
    assert white.report()["a"]["verdict"] == "consistent"
    assert red.report()["a"]["verdict"] == "correlated" and red.report()["a"]["rho1"] > 0.5
    with pytest.raises(ValueError, match="window"):
        WhitenessMonitor(3)


def test_write_params_round_trips(sim_bag, tmp_path, capsys):
    params = tmp_path / "p.yaml"
    params.write_text("noise_adaptation: auto\nodometry_noise_scale: 4.0\nlandmark_noise_scale: 4.0\n")
    out = tmp_path / "frozen.yaml"
    cli = ["replay", str(sim_bag[0]), "--map", str(sim_bag[1]), "--params", str(params)]
    assert main([*cli, "--write-params", str(out), "--json"]) == 0
    adapted = json.loads(capsys.readouterr().out)["noise"]["adaptation"]
    frozen = ReplayParams.from_yaml(out)
    assert frozen.noise_adaptation == "none"
    again = replay(*sim_bag, frozen).run.noise["adaptation"]
    assert again["odometry_noise_scale"] == adapted["odometry_noise_scale"] != 4.0
    assert again["landmark_noise_scale"] == adapted["landmark_noise_scale"]
    # an existing output without --force, and an output equal to an input, are refused before any work
    for target, extra, words in ((out, [], "exists"), (params, ["--force"], "is the input")):
        assert main([*cli, "--write-params", str(target), *extra]) != 0
        assert words in capsys.readouterr().err
    assert params.read_text().startswith("noise_adaptation: auto")


@pytest.mark.parametrize("key, value, words", [
    ("noise_adaptation", "sage-husa", "must be one of"),
    ("noise_adaptation", None, "must be one of"),
    ("noise_adaptation_window", 5, "an integer in [10, 1000000]"),
    ("noise_adaptation_window", 50.0, "an integer"),
    ("noise_adaptation_window", True, "an integer"),
    ("odometry_noise_scale", 0.0, "a factor in (0, 1e6]"),
    ("landmark_noise_scale", float("nan"), "a factor"),
    ("landmark_noise_scale", "2", "a factor"),
])
def test_parameter_errors_name_the_key(key, value, words):
    with pytest.raises(ParameterValueError) as err:
        FilterParams(**{key: value})
    assert err.value.name == key and words in err.value.problem


def test_the_3d_whitening_on_floats_is_numpy_s_cholesky():
    """The monitor's normalised 3D innovation Lᵀz (Z⁻¹ = L Lᵀ) on floats equals numpy's; not PD gives None."""
    from lie_estimation.filter.adaptation import _whitened3

    rng = np.random.default_rng(5)
    for _ in range(200):
        A = rng.normal(size=(3, 3))
        Zi = A @ A.T + 1e-3 * np.eye(3)
        z = rng.normal(size=3)
        np.testing.assert_allclose(_whitened3(z, Zi), np.linalg.cholesky(Zi).T @ z, rtol=1e-9, atol=1e-12)
    assert _whitened3(np.ones(3), -np.eye(3)) is None
    assert _whitened3(np.ones(3), np.diag([1.0, 1.0, 0.0])) is None
