"""The smoother on the real datasets of issue 6 (when ../shared/data is present): UTIAS Lost in the Woods (2D, a
laser's range-bearing readings 0.219 m ahead of the centre) and UTIAS stereo dataset3 (3D, a camera's triangulated
points), each imported with ``localisation import`` and smoothed with ``localisation smooth``'s library call."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from lie_estimation.replay import ReplayParams
from lie_estimation.smoothing.bag import smooth_bag

DATA = Path(os.environ.get("LOCALISATION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LITW = DATA / "lost_in_the_woods" / "dataset2.mat"
STEREO = DATA / "utias_dataset3_stereo" / "dataset3.mat"


def _imported(tmp_path_factory, kind: str, mat: Path, bag_name: str) -> tuple[Path, Path, ReplayParams]:
    if not mat.is_file():
        pytest.skip(f"{mat} not found: the real-data smoothing tests need ../shared/data (or $LOCALISATION_DATA)")
    from lie_estimation.cli import main

    out = tmp_path_factory.mktemp(kind)
    assert main(["import", kind, str(mat), str(out)]) == 0
    return out / bag_name, out / "map.yaml", ReplayParams.from_yaml(out / "params.yaml")


@pytest.fixture(scope="module")
def litw(tmp_path_factory):
    return _imported(tmp_path_factory, "utias-2d", LITW, "lost_in_the_woods.mcap")


def test_lost_in_the_woods_smoothed_to_the_batch_optimum(litw):
    # issue 6: ATE ≤ 0.0305 m (within 1.05x of GTSAM's 0.029 m over the same 12 609 poses); measured 0.02748 m,
    # heading 0.01904 rad, 3 LM iterations (bench/bench_smoothing.py runs GTSAM on the same graph: 0.02745 m)
    bag, lmap, params = litw
    res = smooth_bag(bag, lmap, params)
    d = res.report.to_dict()
    assert res.solver.converged
    assert d["counters"]["nodes"] == 12609 and d["counters"]["observations"] == 61086
    assert d["ate"]["position_rmse_m"] <= 0.0305, d["ate"]
    assert d["ate"]["heading_rmse_rad"] <= 0.021, d["ate"]


def test_readings_in_a_sensor_frame_need_the_extrinsic(litw):
    bag, lmap, _ = litw
    with pytest.raises(ValueError, match="sensor_extrinsic"):
        smooth_bag(bag, lmap, ReplayParams(mode="se2"))


def test_utias_stereo_dataset3_smoothed(tmp_path_factory):
    # the 3D comparison point of issue 6 (the SE(3) ESKF must be within 1.5x of it): measured ATE 0.02082 m,
    # rotation 0.04527 rad, from the registration start, the filter's estimate or dead reckoning alike
    bag, lmap, params = _imported(tmp_path_factory, "utias-stereo", STEREO, "utias_stereo_dataset3.mcap")
    res = smooth_bag(bag, lmap, params)
    d = res.report.to_dict()
    assert res.solver.converged and d["counters"]["nodes"] == 1900
    assert d["ate"]["position_rmse_m"] <= 0.022, d["ate"]
    assert d["ate"]["rotation_rmse_rad"] <= 0.048, d["ate"]
