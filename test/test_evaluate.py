"""``localisation evaluate``: the experiment file, the runner (pool, Dask), resume, failures, the report, compare.

Bags are short simulations (a few seconds) so that every test stays small; the SIGINT/SIGKILL tests run the command
in a subprocess and interrupt it once a first result is stored, whatever the machine's speed.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lie_estimation.cli import main
from lie_estimation.experiments import ExperimentError, ResultStore, execute, load_experiment
from lie_estimation.experiments.report import compare
from lie_estimation.experiments.runner import local_executor
from lie_estimation.pipelines.replay import ReplayParams, replay
from lie_estimation.pipelines.simulate import SimulationConfig, simulate

REPORT_FILES = ("summary.csv", "summary.md", "summary_params.csv")


def _sim(path: Path, seed: int, duration: float = 4.0) -> Path:
    sim = simulate(SimulationConfig(duration=duration, seed=seed))
    sim.write_bag(path)
    map_path = path.parent / f"{path.name.removesuffix('.mcap')}_map.yaml"
    sim.write_map(map_path)
    return map_path


@pytest.fixture(scope="module")
def minimal(tmp_path_factory) -> Path:
    """The issue's minimal experiment, as written: runs/a.mcap, runs/b (rosbag2 directory) with a params file."""
    root = tmp_path_factory.mktemp("minimal")
    (root / "runs").mkdir()
    _sim(root / "runs" / "a.mcap", 1)
    _sim(root / "runs" / "b", 2)
    (root / "runs" / "b_params.yaml").write_text("lag: 0.3\n")
    exp = root / "experiment.yaml"
    exp.write_text(
        "estimator: replay            # or smooth\n"
        "runs:                        # each: a bag (rosbag2 dir or .mcap) and its map; optional params file per run\n"
        "  - {bag: runs/a.mcap, map: runs/a_map.yaml}\n"
        "  - {bag: runs/b, map: runs/b_map.yaml, params: runs/b_params.yaml}\n"
        "grid:                        # optional: every combination of these --params keys\n"
        "  gate_probability: [0.99, 0.999]\n"
    )
    return exp


def _rows(d: Path, name: str = "summary.csv") -> list[dict]:
    with open(d / name, newline="") as f:
        return list(csv.DictReader(f))


def _report(d: Path) -> dict[str, bytes]:
    return {n: (d / n).read_bytes() for n in REPORT_FILES}


@pytest.fixture(scope="module")
def minimal_run(minimal, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("out") / "res"
    elsewhere = tmp_path_factory.mktemp("cwd")
    cwd = os.getcwd()
    os.chdir(elsewhere)  # relative paths are relative to the experiment file, not the working directory
    try:
        assert main(["evaluate", str(minimal), "--output", str(out), "--workers", "2"]) == 0
    finally:
        os.chdir(cwd)
    return out


# ---------------------------------------------------------------------------------------------------------------
# The experiment file
# ---------------------------------------------------------------------------------------------------------------
def test_the_minimal_experiment_works_as_written(minimal, minimal_run):
    rows = _rows(minimal_run)
    assert [(r["bag"], r["params"]) for r in rows] == [
        ("runs/a.mcap", "gate_probability=0.99"), ("runs/a.mcap", "gate_probability=0.999"),
        ("runs/b", "gate_probability=0.99"), ("runs/b", "gate_probability=0.999")]
    assert {"bag", "params", "ate_position_rmse_m", "nees_mean", "status"} <= set(rows[0])
    assert all(r["status"] == "ok" for r in rows)
    # each row is what `replay` gives on that bag with those parameters (the run's params file merged in)
    root = minimal.parent
    expect = replay(root / "runs" / "b", root / "runs" / "b_map.yaml",
                    ReplayParams(gate_probability=0.99, lag=0.3)).report
    assert float(rows[2]["ate_position_rmse_m"]) == expect.ate_position
    assert float(rows[2]["nees_mean"]) == expect.nees.mean
    md = (minimal_run / "summary.md").read_text()
    assert "| gate_probability=0.99 | 2 | 0 |" in md and "best parameter set" in md
    for png in ("ate_by_params.png", "ate_by_bag.png", "nees_by_bag.png"):
        assert (minimal_run / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(_rows(minimal_run, "tasks.csv")) == 4
    assert len(list((minimal_run / "results").glob("*.json"))) == 4


def test_bags_and_maps_given_as_fsspec_urls_give_the_same_rows(minimal, minimal_run, tmp_path):
    """A worker reads a URL through fsspec (here the file:// backend, as s3:// would be): an .mcap and a rosbag2
    directory, each with its map, give the rows of the same files given as paths."""
    runs = minimal.parent / "runs"
    exp = tmp_path / "urls.yaml"
    exp.write_text(
        "estimator: replay\n"
        "runs:\n"
        f"  - {{bag: '{(runs / 'a.mcap').as_uri()}', map: '{(runs / 'a_map.yaml').as_uri()}'}}\n"
        f"  - {{bag: '{(runs / 'b').as_uri()}', map: '{(runs / 'b_map.yaml').as_uri()}',"
        f" params: '{runs / 'b_params.yaml'}'}}\n"
        "grid:\n"
        "  gate_probability: [0.99, 0.999]\n"
    )
    out = tmp_path / "res"
    assert main(["evaluate", str(exp), "--output", str(out), "--workers", "1"]) == 0
    got, want = _rows(out), _rows(minimal_run)
    assert [r["status"] for r in got] == ["ok"] * 4
    assert [r["bag"] for r in got] == [(runs / "a.mcap").as_uri()] * 2 + [(runs / "b").as_uri()] * 2
    for g, w in zip(got, want):
        assert (g["params"], g["ate_position_rmse_m"], g["nees_mean"]) == (
            w["params"], w["ate_position_rmse_m"], w["nees_mean"])


def test_a_rerun_skips_every_done_task(minimal, minimal_run, capsys):
    before = _report(minimal_run)
    assert main(["evaluate", str(minimal), "--output", str(minimal_run)]) == 0
    assert "4 tasks: 4 already done, 0 run" in capsys.readouterr().out
    assert _report(minimal_run) == before


def test_a_changed_params_file_reruns_only_its_tasks(minimal, tmp_path):
    exp = load_experiment(minimal)
    keys = [t.key for t in exp.tasks()]
    params = minimal.parent / "runs" / "b_params.yaml"
    old = params.read_text()
    try:
        params.write_text("lag: 0.4\n")
        new = [t.key for t in load_experiment(minimal).tasks()]
    finally:
        params.write_text(old)
    assert new[:2] == keys[:2] and new[2] != keys[2] and new[3] != keys[3]


@pytest.mark.parametrize("text,message", [
    ("runs: []\n", "runs: expected a non-empty list"),
    ("runz: []\n", "unknown key(s) runz"),
    ("estimator: kalman\nruns: [{bag: a.mcap, map: a_map.yaml}]\n", "estimator: unknown 'kalman'"),
    ("runs: [{bag: a.mcap}]\n", "runs[0].map: required for estimator replay"),
    ("runs: [{bag: nothere.mcap, map: a_map.yaml}]\n", "runs[0].bag: not found"),
    ("runs: [{bag: 'x*.mcap', map: a_map.yaml}]\n", "runs[0].bag: the glob x*.mcap matches nothing"),
    ("runs: [{bag: a.mcap, map: nomap.yaml}]\n", "runs[0].map: not found"),
    ("runs: [{bag: a.mcap, map: a_map.yaml, prams: p.yaml}]\n", "runs[0]: unknown key(s) prams"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}]\ngrid: {lag: [-1]}\n", "lag: must be a number of seconds in [0, 3600]"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}]\ngrid: {gate: [0.9]}\n", "unknown parameter(s) gate"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}]\ngrid: {lag: 0.5}\n", "grid.lag: expected a non-empty list"),
    ("runs: [{simulate: {scenario: spiral}}]\n", "runs[0].simulate: scenario must be one of"),
    ("runs: [{simulate: {scenario: circle, sides: 3}}]\n", "runs[0].simulate: unknown key(s) sides"),
    ("runs: [{simulate: {seeds: [1, 1]}}]\n", "seeds: a seed is listed twice"),
    ("runs: [{simulate: {}, bag: a.mcap}]\n", "give exactly one of 'bag' and 'simulate'"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}, {bag: a.mcap, map: a_map.yaml}]\n", "listed more than once: a.mcap"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}]\nestimator: {name: smooth, solver: cg}\n", "solver must be gn or lm"),
    ("runs: [\n", "not valid YAML"),
    ("runs: [{bag: a.mcap, map: a_map.yaml}]\nruns: []\n", "line 2 (key runs): duplicate key"),  # yamlio
    ("params: {lag: !!python/object/apply:os.system [echo]}\nruns: []\n", "line 1 (key params)"),
])
def test_experiment_errors_name_the_file_and_the_entry(tmp_path, text, message):
    _sim(tmp_path / "a.mcap", 0, duration=1.0)
    exp = tmp_path / "exp.yaml"
    exp.write_text(text)
    with pytest.raises(ExperimentError) as err:
        load_experiment(exp)
    assert message in str(err.value) and "\n" not in str(err.value)
    if message != "not valid YAML":
        assert str(exp) in str(err.value)


def test_experiment_error_is_a_usage_error_of_the_command(tmp_path, capsys):
    exp = tmp_path / "exp.yaml"
    exp.write_text("runs: [{bag: nothere.mcap, map: m.yaml}]\n")
    assert main(["evaluate", str(exp), "--output", str(tmp_path / "out")]) == 2
    assert "runs[0].bag: not found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # checked before anything is created


def test_globs_simulator_blocks_and_parameter_sets_expand(tmp_path):
    (tmp_path / "fleet").mkdir()
    for i in range(3):
        _sim(tmp_path / "fleet" / f"r{i}.mcap", i, duration=1.0)
    exp = tmp_path / "exp.yaml"
    exp.write_text(
        "runs:\n"
        "  - {bag: 'fleet/*.mcap', map: 'fleet/{stem}_map.yaml'}\n"
        "  - {simulate: {scenario: figure8, group: se3, duration: 2, seeds: 2}}\n"
        "parameter_sets: [{lag: 0.2}, {lag: 0.5, noise: sample}]\n"
        "grid: {gate_probability: [0.99, null]}\n")
    e = load_experiment(exp)
    names = [s.name for s in e.sources]
    assert names == ["fleet/r0.mcap", "fleet/r1.mcap", "fleet/r2.mcap", "sim:figure8-se3-2s-seed0",
                     "sim:figure8-se3-2s-seed1"]
    assert e.sources[1].map == str(tmp_path / "fleet" / "r1_map.yaml")
    assert [p.label for p in e.parameter_sets] == [
        "gate_probability=0.99,lag=0.2", "gate_probability=None,lag=0.2",
        "gate_probability=0.99,lag=0.5,noise=sample", "gate_probability=None,lag=0.5,noise=sample"]
    tasks = e.tasks()
    assert len(tasks) == 20 and len({t.key for t in tasks}) == 20
    assert tasks[-1].source.simulation["seed"] == 1 and tasks[-1].source.simulation["group"] == "se3"


# ---------------------------------------------------------------------------------------------------------------
# Output directory rules
# ---------------------------------------------------------------------------------------------------------------
def test_an_existing_directory_of_something_else_is_refused_without_force(minimal, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["evaluate", str(minimal), "--output", str(out)]) == 1
    assert "--force" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    other = tmp_path / "other.yaml"
    other.write_text(minimal.read_text().replace("runs/", str(minimal.parent / "runs") + "/"))
    res = tmp_path / "res"
    assert main(["evaluate", str(other), "--output", str(res), "--no-plots"]) == 0
    assert main(["evaluate", str(minimal), "--output", str(res)]) == 1  # another experiment's results
    assert "holds the results of" in capsys.readouterr().err
    assert main(["evaluate", str(minimal), "--output", str(out), "--force", "--no-plots"]) == 0
    assert (out / "notes.txt").read_text() == "mine"


def test_the_experiment_directory_is_never_the_output(minimal, capsys):
    assert main(["evaluate", str(minimal), "--output", str(minimal.parent), "--force"]) == 2
    assert "directory of its own" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------------
# Failures, interruption, resume
# ---------------------------------------------------------------------------------------------------------------
def test_a_failing_task_is_recorded_and_the_others_finish(minimal, tmp_path, capsys):
    root = minimal.parent
    (tmp_path / "broken.mcap").write_bytes(b"\x89MCAP0\r\n not a bag")
    exp = tmp_path / "exp.yaml"
    exp.write_text(f"runs:\n  - {{bag: broken.mcap, map: {root}/runs/a_map.yaml}}\n"
                   f"  - {{bag: {root}/runs/a.mcap, map: {root}/runs/a_map.yaml}}\n")
    out = tmp_path / "out"
    assert main(["evaluate", str(exp), "--output", str(out), "--workers", "1", "--no-plots"]) == 1
    assert "1 task(s) failed" in capsys.readouterr().err
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["failed", "ok"]
    assert rows[0]["error"] and "broken.mcap" in rows[0]["error"] and rows[0]["ate_position_rmse_m"] == ""
    assert "## Failures" in (out / "summary.md").read_text()


SIM_EXPERIMENT = "runs:\n  - {simulate: {scenario: circle, group: se2, duration: 6, seeds: 8}}\n"


def _wait_for_results(out: Path, proc: subprocess.Popen, n: int = 1, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while len(list((out / "results").glob("*.json"))) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def _children(pid: int) -> list[int]:
    import psutil

    return [c.pid for c in psutil.Process(pid).children(recursive=False)]


@pytest.fixture(scope="module")
def sim_reference(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("simref")
    exp = root / "sim.yaml"
    exp.write_text(SIM_EXPERIMENT)
    out = root / "ref"
    assert main(["evaluate", str(exp), "--output", str(out), "--workers", "2", "--no-plots"]) == 0
    return exp, _report(out)


def _cli(*args: str) -> subprocess.Popen:
    env = dict(os.environ, CI="true")
    return subprocess.Popen([sys.executable, "-m", "lie_estimation.cli", "evaluate", *args, "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_resume_after_sigint_gives_the_uninterrupted_summary(sim_reference, tmp_path):
    exp, reference = sim_reference
    out = tmp_path / "out"
    proc = _cli(str(exp), "--output", str(out), "--workers", "1")
    _wait_for_results(out, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    done = len(list((out / "results").glob("*.json")))
    assert proc.returncode == 130 and "interrupted" in err, err
    assert 1 <= done < 8, done  # the running task finished and was kept; the queued ones were not started
    assert "not run" in (out / "summary.md").read_text()
    rerun = _cli(str(exp), "--output", str(out), "--workers", "2")
    stdout, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err
    assert f"8 tasks: {done} already done, {8 - done} run" in stdout
    assert _report(out) == reference


def test_resume_after_a_worker_is_killed_gives_the_uninterrupted_summary(sim_reference, tmp_path):
    exp, reference = sim_reference
    out = tmp_path / "out"
    proc = _cli(str(exp), "--output", str(out), "--workers", "2")
    _wait_for_results(out, proc)
    workers = _children(proc.pid)
    assert workers
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1 and "a worker process died" in err, err
    done = len(list((out / "results").glob("*.json")))
    if done == 8:  # the kill raced the last task: nothing left to resume; still a valid, complete report
        assert _report(out) == reference
        return
    rerun = _cli(str(exp), "--output", str(out), "--workers", "2")
    stdout, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err
    assert f"8 tasks: {done} already done, {8 - done} run" in stdout
    assert _report(out) == reference


def test_execute_stores_each_record_and_skips_stored_ones(tmp_path):
    exp = tmp_path / "sim.yaml"
    exp.write_text("runs:\n  - {simulate: {duration: 1, seeds: 3}}\n")
    tasks = load_experiment(exp).tasks()
    store = ResultStore(tmp_path / "out")
    store.create()
    calls = []

    def fake(task):
        calls.append(task.key)
        if task.source.simulation["seed"] == 1:
            raise RuntimeError("boom")  # an executor-level error (not caught by run_task): recorded, others go on
        return {"key": task.key, "status": "ok", "metrics": {}}

    class Inline:  # the executor interface execute() needs, in this process, so that `fake` needs no pickling
        def submit(self, fn, *a):
            import concurrent.futures as cf

            f = cf.Future()
            try:
                f.set_result(fn(*a))
            except Exception as e:  # noqa: BLE001
                f.set_exception(e)
            return f

    out = execute(tasks, store, Inline(), task_fn=fake, handle_sigint=False)
    assert (out.done, out.failed, out.skipped, out.not_run) == (2, 1, 0, 0)
    assert "RuntimeError: boom" in store.get(tasks[1].key)["error"]
    out = execute(tasks, store, Inline(), task_fn=fake, handle_sigint=False)
    assert out.skipped == 3 and len(calls) == 3
    out = execute(tasks, store, Inline(), task_fn=fake, handle_sigint=False, retry_failed=True)
    assert out.skipped == 2 and calls[3:] == [tasks[1].key]  # only the failure runs again


# ---------------------------------------------------------------------------------------------------------------
# Dask
# ---------------------------------------------------------------------------------------------------------------
def test_a_local_dask_cluster_gives_the_local_pool_summary(sim_reference, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    exp, reference = sim_reference
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        out = tmp_path / "out"
        assert main(["evaluate", str(exp), "--output", str(out), "--scheduler", cluster.scheduler_address,
                     "--no-plots"]) == 0
        hosts_pids = {(r["host"], r["pid"]) for r in
                      (ResultStore(out).get(t.key) for t in load_experiment(exp).tasks())}
    assert _report(out) == reference
    assert len(hosts_pids) == 2 and os.getpid() not in {p for _, p in hosts_pids}


def test_a_missing_scheduler_file_is_an_error(sim_reference, tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    exp, _ = sim_reference
    assert main(["evaluate", str(exp), "--output", str(tmp_path / "o"), "--scheduler",
                 str(tmp_path / "nofile.json")]) == 1
    assert "scheduler file not found" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------------
# Compare
# ---------------------------------------------------------------------------------------------------------------
def test_compare_flags_a_bag_that_got_worse(minimal_run, tmp_path, capsys):
    assert main(["evaluate", "--compare", str(minimal_run), str(minimal_run)]) == 0
    assert "0 better, 0 worse, 4 unchanged" in capsys.readouterr().out
    b = tmp_path / "b"
    b.mkdir()
    rows = _rows(minimal_run)
    rows[1]["ate_position_rmse_m"] = repr(float(rows[1]["ate_position_rmse_m"]) * 1.5 + 0.01)
    rows[2]["ate_position_rmse_m"] = repr(float(rows[2]["ate_position_rmse_m"]) * 1.01)  # within 5%
    rows[3]["status"] = "failed"
    with open(b / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    c = compare(minimal_run, b)
    assert [(r["bag"], r["params"]) for r in c.worse] == [("runs/a.mcap", "gate_probability=0.999"),
                                                         ("runs/b", "gate_probability=0.999")]
    assert main(["evaluate", "--compare", str(minimal_run), str(b)]) == 1
    assert main(["evaluate", "--compare", str(b), str(minimal_run)]) == 0  # B→A: better, never worse
    assert main(["evaluate", "--compare", str(minimal_run), str(b), "--tolerance", "1.0",
                 "--abs-tolerance", "1.0"]) == 1  # a newly failing task is worse whatever the tolerance
