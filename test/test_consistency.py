"""Statistical consistency of the ESKF over seeded Monte Carlo runs, through the experiment runner (NEES, NIS).

The runs are an experiment (``localisation evaluate``'s runner, ``lie_estimation.experiments``): one simulator
block per case, 16 seeds each, every seed simulated and replayed in a worker process, the records stored, and the
Monte Carlo check computed from the stored records (:func:`lie_estimation.experiments.report.monte_carlo`) exactly
as ``summary.md`` reports it. No loop of its own: the check a user runs on a fleet of seeds is the one tested.

Cases: the paper's constant-twist circle in SE2, the climbing, banking figure-eight in SE3 (6 s each, odometry at
100 Hz, landmark readings at 10 Hz, the simulator's per-sample odometry noise, the start at the true pose with the
filter's prior). The gate is off, so that the NIS is not truncated.

NEES = eᵀP⁻¹e with e = X_true ⊖ X̂, averaged over the M = 16 runs at 25 times, must lie in the two-sided 95%
interval χ²([0.025, 0.975], M·DoF)/M at ≥ 85% of them, and its grand mean inside the same interval. NIS of every
landmark update, pooled over the runs (the innovations of a consistent filter are independent), must lie in
χ²([0.025, 0.975], Σ dim)/N. The seeds are fixed, so the outcome is reproducible.
"""

from __future__ import annotations

import pytest

from lie_estimation.experiments import ResultStore, execute, load_experiment
from lie_estimation.experiments.report import collect, monte_carlo
from lie_estimation.experiments.runner import local_executor

pytest.importorskip("scipy.stats")

SEEDS = 16
EXPERIMENT = f"""
params: {{gate_probability: null}}
runs:
  - {{name: se2-circle, simulate: {{scenario: circle, group: se2, duration: 6, seeds: {SEEDS}}}}}
  - {{name: se3-figure8, simulate: {{scenario: figure8, group: se3, duration: 6, seeds: {SEEDS}}}}}
  # the detection check: 5% of the landmark readings are outliers, and the filter, ungated, believes them
  - {{name: se2-outliers, simulate: {{scenario: circle, group: se2, duration: 6, seeds: {SEEDS}, outliers: 0.05}}}}
"""


@pytest.fixture(scope="module")
def consistency(tmp_path_factory) -> dict[str, dict]:
    root = tmp_path_factory.mktemp("consistency")
    path = root / "consistency.yaml"
    path.write_text(EXPERIMENT)
    tasks = load_experiment(path).tasks()
    store = ResultStore(root / "out")
    store.create()
    with local_executor(2) as pool:
        outcome = execute(tasks, store, pool, handle_sigint=False)
    records = collect(tasks, store)
    assert outcome.complete and outcome.failed == 0, [r["error"] for r in records if r["status"] != "ok"]
    return {m["block"]: m for m in monte_carlo(tasks, records)}


@pytest.mark.parametrize("block", ["se2-circle", "se3-figure8"])
def test_monte_carlo_nees_is_in_the_chi2_interval(consistency, block) -> None:
    m = consistency[block]
    assert m["runs"] == SEEDS
    assert m["nees_fraction_inside"] >= 0.85, m
    assert m["nees_consistent"], m


@pytest.mark.parametrize("block", ["se2-circle", "se3-figure8"])
def test_pooled_nis_is_in_the_chi2_interval(consistency, block) -> None:
    m = consistency[block]
    assert m["nis_lower"] <= m["nis_mean"] <= m["nis_upper"], m


def test_the_check_detects_an_overconfident_filter(consistency) -> None:
    """Outliers the filter takes at face value: errors larger than its covariance says, NEES above the interval."""
    m = consistency["se2-outliers"]
    assert not m["nees_consistent"] and m["nees_mean"] > m["nees_upper"], m
    assert m["nees_fraction_inside"] < 0.5, m
    assert m["nis_mean"] > m["nis_upper"], m
