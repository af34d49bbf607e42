"""The smoother on the real datasets of issue 6 (when ../shared/data is present): UTIAS Lost in the Woods (2D, a
laser's range-bearing readings 0.219 m ahead of the centre) and UTIAS stereo dataset3 (3D, a camera's triangulated
points or its stereo pixels), each imported with ``localisation import`` and smoothed with ``localisation smooth``'s
library call."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from lie_estimation.pipelines.replay import ReplayParams
from lie_estimation.pipelines.smooth import smooth_bag

DATA = Path(os.environ.get("LOCALISATION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LITW = DATA / "lost_in_the_woods" / "dataset2.mat"
STEREO = DATA / "utias_dataset3_stereo" / "dataset3.mat"


def _imported(tmp_path_factory, kind: str, mat: Path, bag_name: str, *extra: str) -> tuple[Path, Path, ReplayParams]:
    if not mat.is_file():
        pytest.skip(f"{mat} not found: the real-data smoothing tests need ../shared/data (or $LOCALISATION_DATA)")
    from lie_estimation.cli import main

    out = tmp_path_factory.mktemp(kind)
    assert main(["import", kind, str(mat), str(out), *extra]) == 0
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


@pytest.mark.parametrize("output", ["points", "pixels"])
def test_utias_stereo_dataset3_smoothed(tmp_path_factory, output):
    # the 3D comparison point of issue 6 (the SE(3) ESKF must be within 1.5x of it): measured ATE 0.0204 m,
    # rotation 0.0444 rad (triangulated points), 0.0206 m and 0.0443 rad (pixels, stereo factors); the ESKF on the
    # same bag: 0.0275 and 0.0289 m (docs/datasets.md)
    from lie_estimation.pipelines.replay import replay

    bag, lmap, params = _imported(tmp_path_factory, "utias-stereo", STEREO, "utias_stereo_dataset3.mcap",
                                  "--stereo", output)
    assert (params.stereo_camera is not None) == (output == "pixels")
    res = smooth_bag(bag, lmap, params)
    d = res.report.to_dict()
    assert res.solver.converged and d["counters"]["nodes"] == 1900 and d["counters"]["observations"] == 9410
    assert d["ate"]["position_rmse_m"] <= 0.0215, d["ate"]
    assert d["ate"]["rotation_rmse_rad"] <= 0.046, d["ate"]
    eskf = replay(bag, lmap, params).report
    assert eskf.ate_position <= 1.5 * d["ate"]["position_rmse_m"]
