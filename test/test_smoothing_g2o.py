"""g2o import/export, initialisation, and the reference χ² of the shared benchmarks (skipped without ../shared)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.smoothing import optimize
from lie_estimation.smoothing.g2o import G2oError, read_g2o, write_g2o
from lie_estimation.smoothing.init import initialize

DATA = Path(os.environ.get("LOCALISATION_POSE_GRAPHS", Path(__file__).resolve().parents[2] / "shared" / "data" / "pose_graphs"))
REFERENCE = {"input_M3500_g2o.g2o": (1.379149e+02, "lago"), "sphere2500.g2o": (1.351402e+03, "file")}


def _data(name: str) -> Path:
    p = DATA / name
    if not p.is_file():
        pytest.skip(f"benchmark graph {p} not found (set LOCALISATION_POSE_GRAPHS to the pose_graphs folder)")
    return p


def _ring(G, n, rng, noise=0.01):
    """A ring of n poses with odometry edges and one loop closure, as g2o text with noisy vertices."""
    step = G.exp(np.r_[1.0, np.zeros(G.DoF - 2), 2 * np.pi / n] if G is SE2 else [1.0, 0, 0, 0, 0, 2 * np.pi / n])
    X = [G.identity()]
    for _ in range(n - 1):
        X.append(X[-1] @ step)
    lines = []
    m = G.DoF
    info = np.eye(m) * 100.0
    iu = np.triu_indices(m)
    for i, x in enumerate(X):
        p = (x + noise * rng.standard_normal(m)).params if i else x.params
        if G is SE2:
            lines.append(f"VERTEX_SE2 {i} {p[0]} {p[1]} {np.arctan2(p[3], p[2])}")
        else:
            lines.append(f"VERTEX_SE3:QUAT {i} " + " ".join(map(str, p)))
    for i in range(n):
        j = (i + 1) % n
        Z = X[i].between(X[j]).params
        if G is SE2:
            meas = f"{Z[0]} {Z[1]} {np.arctan2(Z[3], Z[2])}"
            lines.append(f"EDGE_SE2 {i} {j} {meas} " + " ".join(map(str, info[iu])))
        else:
            lines.append(f"EDGE_SE3:QUAT {i} {j} " + " ".join(map(str, Z)) + " " + " ".join(map(str, info[iu])))
    return "\n".join(lines) + "\n", X


@pytest.mark.parametrize("G", [SE2, SE3], ids=lambda g: g.__name__)
def test_read_optimize_write_roundtrip(G, tmp_path):
    text, X = _ring(G, 12, np.random.default_rng(1))
    path = tmp_path / "ring.g2o"
    path.write_text(text)
    pg = read_g2o(path)
    assert pg.group is G and len(pg) == 12 and len(pg.edges) == 12
    assert np.allclose(pg.information[0], 100 * np.eye(G.DoF))
    for init in ("file", "odometry", "lago"):
        g = pg.graph(initialize(pg, init))
        res = optimize(g)
        assert res.chi2 < 1e-8, init
        for i in range(12):
            assert np.allclose(g.value(i).rminus(X[i]), 0, atol=1e-5)
    out = tmp_path / "out.g2o"
    write_g2o(out, pg, g.values()[G])
    back = read_g2o(out)
    assert np.allclose(back.poses.params, g.values()[G].params, atol=1e-12)
    assert np.allclose(back.measurements.params, pg.measurements.params, atol=1e-12)
    assert np.allclose(back.information, pg.information)
    assert back.graph().chi2() < 1e-8


def test_odometry_init_composes_the_chain(tmp_path):
    text, X = _ring(SE2, 8, np.random.default_rng(2), noise=0.5)
    path = tmp_path / "r.g2o"
    path.write_text(text)
    pg = read_g2o(path)
    X0 = initialize(pg, "odometry")
    for i in range(8):  # noise-free edges: the chain is the truth, far from the noisy vertices
        assert np.allclose(X0[i].rminus(X[i]), 0, atol=1e-9)
    assert not np.allclose(pg.poses[3].rminus(X[3]), 0, atol=1e-3)


@pytest.mark.parametrize("text,match", [
    ("VERTEX_SE2 0 0 0\n", r":1: VERTEX_SE2 needs 4 numbers, got 3"),
    ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n", r":2: edge refers to undefined vertex 1"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 x\n", r":2: VERTEX_SE2: not a number"),
    ("VERTEX_SE2 0 0 0 0\n\nEDGE_SE3:QUAT 0 0 " + "0 " * 28 + "\n", r":3: EDGE_SE3:QUAT in a 2D graph"),
    ("VERTEX_XYZ 0 1 2 3\n", r":1: unsupported element 'VERTEX_XYZ'"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n", r":3: information matrix is not positive"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 2\n", r"vertex 0: quaternion norm 2"),
    ("# nothing\n", r"no vertex or edge"),
    # ids (issue 13 item 15): each refused naming the line
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 0\nFIX 7\n",
     r":5: FIX names vertex 7, which the graph does not have"),
    ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 2\n", r":2: FIX names vertex 2"),
    ("VERTEX_SE2 1e30 0 0 0\n", r":1: vertex id 1e30 is out of range"),
    ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1e30 1 0 0 1 0 0 1 0 1\n", r":2: vertex id 1e30 is out of range"),
    ("VERTEX_SE2 99999999999999999999 0 0 0\n", r":1: vertex id 99999999999999999999 is out of range"),
    ("VERTEX_SE2 1.5 0 0 0\n", r":1: vertex id '1.5' is not an integer"),
    ("VERTEX_SE2 nan 0 0 0\n", r":1: vertex id 'nan' is not an integer"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", r":2: vertex 0 defined twice"),
    ("FIX x\nVERTEX_SE2 0 0 0 0\n", r":1: FIX needs integer vertex ids, got 'x'"),
])
def test_malformed_files_name_the_line(tmp_path, text, match):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(G2oError, match=match):
        read_g2o(path)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_benchmark_reaches_reference_chi2(name):
    ref, init = REFERENCE[name]
    pg = read_g2o(_data(name))
    res = optimize(pg.graph(initialize(pg, init)))
    assert res.converged
    assert abs(res.chi2 - ref) <= 1e-3 * ref, f"{name}: chi2 {res.chi2} vs reference {ref}"


def test_cli_optimize(tmp_path, capsys):
    from lie_estimation.cli import optimize as cmd

    text, _ = _ring(SE3, 10, np.random.default_rng(4))
    path = tmp_path / "g.g2o"
    path.write_text(text)
    parser = argparse.ArgumentParser()
    cmd.add_parser(parser.add_subparsers())
    out = tmp_path / "o.g2o"
    args = parser.parse_args(["optimize", str(path), "--solver", "gn", "--init", "lago", "--max-iterations", "10",
                              "--output", str(out)])
    assert cmd.run(args) == 0
    printed = capsys.readouterr().out
    assert "iter   1" in printed and "final chi2" in printed
    chi2 = float(printed.split("final chi2")[1].split()[0])
    assert chi2 < 1e-8
    assert read_g2o(out).graph().chi2() == pytest.approx(chi2, abs=1e-8)
    from lie_estimation.cli import CommandError

    with pytest.raises(CommandError):
        cmd.run(parser.parse_args(["optimize", str(tmp_path / "missing.g2o")]))


# ----- files from elsewhere and hostile input (issues 12 §6, 13 item 15) --------------------------------------------
def _edges_only(text: str) -> str:
    return "".join(line + "\n" for line in text.splitlines() if line.startswith("EDGE"))


@pytest.mark.parametrize("G", [SE2, SE3], ids=lambda g: g.__name__)
@pytest.mark.parametrize("init", ["odometry", "lago"])
def test_a_file_of_edges_only_is_initialised_from_the_edges(G, init, tmp_path):
    text, X = _ring(G, 9, np.random.default_rng(5))
    path = tmp_path / "edges.g2o"
    path.write_text(_edges_only(text))
    pg = read_g2o(path)
    assert not pg.has_vertices and pg.poses is None
    assert list(pg.ids) == list(range(9)) and len(pg.edges) == 9
    g = pg.graph(initialize(pg, init))
    res = optimize(g)
    assert res.chi2 < 1e-8
    for i in range(9):  # the ring starts at the identity, where the first vertex is put
        assert np.allclose(g.value(i).rminus(X[i]), 0, atol=1e-5)


def test_a_file_of_edges_only_names_the_init_it_needs(tmp_path):
    text, _ = _ring(SE2, 5, np.random.default_rng(6))
    path = tmp_path / "edges.g2o"
    path.write_text(_edges_only(text))
    pg = read_g2o(path)
    with pytest.raises(ValueError, match="odometry or lago"):
        initialize(pg, "file")
    with pytest.raises(ValueError, match="only EDGE lines"):
        pg.graph()


def test_edges_only_ids_need_not_be_consecutive(tmp_path):
    path = tmp_path / "e.g2o"
    path.write_text("EDGE_SE2 10 30 1 0 0 1 0 0 1 0 1\nEDGE_SE2 30 20 1 0 0 1 0 0 1 0 1\n")
    pg = read_g2o(path)
    assert list(pg.ids) == [10, 20, 30]
    X = initialize(pg, "odometry")
    assert np.allclose(X.params[2], [1.0, 0.0, 1.0, 0.0]) and np.allclose(X.params[1], [2.0, 0.0, 1.0, 0.0])


def _cli(argv, capsys):
    from lie_estimation.cli import main

    status = main(["optimize", *map(str, argv)])
    out, err = capsys.readouterr()
    return status, out, err


def test_cli_optimizes_a_file_of_edges_only_and_says_how_it_started(tmp_path, capsys):
    text, _ = _ring(SE3, 6, np.random.default_rng(7))
    path = tmp_path / "edges.g2o"
    path.write_text(_edges_only(text))
    status, out, err = _cli([path, "--init", "lago"], capsys)
    assert status == 0, err
    assert "6 vertices (the file has no VERTEX lines: made from the edges' ids)" in out and "init lago" in out
    status, out, err = _cli([path], capsys)  # the default init is the file's vertices, which it has not
    assert status == 2 and err.count("\n") == 1 and "use --init odometry or --init lago" in err


@pytest.mark.parametrize("text", ["VERTEX_SE2 1e30 0 0 0\n",
                                  "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 3\n"])
def test_cli_refuses_bad_ids_in_one_line(tmp_path, capsys, text):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    status, out, err = _cli([path], capsys)
    assert status == 2 and err.count("\n") == 1 and "Traceback" not in err and f"{path}:" in err


def test_singular_gauss_newton_fails_with_a_status(tmp_path, capsys):
    # vertex 2 has no edge: H is singular, which Gauss-Newton cannot solve (LM's damping can)
    path = tmp_path / "g.g2o"
    out_path = tmp_path / "out.g2o"
    path.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    res = optimize(read_g2o(path).graph(), method="gn")
    assert res.failed and not res.converged and "singular" in res.reason
    status, out, err = _cli([path, "--solver", "gn", "--output", out_path], capsys)
    assert status == 1 and err.count("\n") == 1 and "singular system" in err
    assert not out_path.exists()  # not a solution: nothing written
    status, out, err = _cli([path, "--solver", "lm"], capsys)
    assert status == 0, err
    assert not optimize(read_g2o(path).graph(), method="lm").failed
