"""Every output of every command, tried with careless and hostile paths (issue 13, "Data loss").

The fuzz-style matrix: for each command and each output option, an output path that is new, an existing file,
an existing folder of other files, an earlier bag, an input, in a missing directory, in a read-only directory, or
/dev/full, with and without --force. Each case checks that no input changes (hash before/after), that no partial
or staging file remains, that a refusal or failure exits non-zero with one line naming the path and leaves the
directory as it was, and that a success writes a complete output. Commands run in-process on tiny inputs;
subprocesses only for the file-size limit and SIGTERM.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("yaml")

from lie_estimation.io import bagio
from lie_estimation import cli  # noqa: E402
from lie_estimation.io.atomic import STAGING_SUFFIX, OutputPlan, Staged, is_replaceable_bag  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ROOT = os.geteuid() == 0
NOBODY = 65534


# ---------------------------------------------------------------------------------------------------------------
# inputs: a tiny simulated bag and map, a g2o graph, a synthetic dataset file
# ---------------------------------------------------------------------------------------------------------------
def _g2o_text() -> str:
    lines = [f"VERTEX_SE2 {i} {1.0 * i + 0.1 * (i % 2)} {0.05 * i} {0.01 * i}" for i in range(6)]
    info = "100 0 0 100 0 100"
    lines += [f"EDGE_SE2 {i} {i + 1} 1 0 0 {info}" for i in range(5)]
    lines.append(f"EDGE_SE2 0 5 5 0 0 {info}")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def world():
    """World-readable inputs (the read-only cases run as another user when the tests run as root)."""
    base = Path(tempfile.mkdtemp(prefix="cli-outputs-"))
    base.chmod(0o755)
    inp = base / "inputs"
    inp.mkdir()
    assert cli.main(["simulate", str(inp / "in.mcap"), "--duration", "2", "--odom-rate", "20", "--landmark-rate",
                     "10", "--landmarks", "8", "--quiet"]) == 0
    (inp / "graph.g2o").write_text(_g2o_text())
    sys.path.insert(0, str(Path(__file__).parent))
    from test_datasets_import import synthetic_2d

    synthetic_2d(inp / "dataset2.mat", K=40)
    # a rosbag2 directory the tools wrote (an "earlier bag" to replace)
    assert cli.main(["simulate", str(base / "earlier"), "--map", str(base / "earlier_map.yaml"), "--duration", "1",
                     "--quiet"]) == 0
    for p in [inp, *inp.iterdir()]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    w = {"base": base, "bag": inp / "in.mcap", "map": inp / "in_map.yaml", "graph": inp / "graph.g2o",
         "mat": inp / "dataset2.mat", "earlier": base / "earlier"}
    yield w
    shutil.rmtree(base, ignore_errors=True)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(path.rglob("*")):
            h.update(str(f.relative_to(path)).encode())
            if f.is_file():
                h.update(f.read_bytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


def _snapshot(d: Path) -> dict:
    return {str(f.relative_to(d)): (f.read_bytes() if f.is_file() else None) for f in sorted(d.rglob("*"))}


def _leftovers(*dirs: Path) -> list[str]:
    found = [str(f) for d in dirs if d.exists() for f in d.rglob(f"*{STAGING_SUFFIX}")]
    found += [str(f) for d in dirs if d.exists() for f in d.rglob("*.old")]
    found += [str(f) for f in Path(tempfile.gettempdir()).glob(f".full.*{STAGING_SUFFIX}")]
    return found


@pytest.fixture(autouse=True)
def small_figures(monkeypatch):
    """--plot draws a one-axes figure: what is tested here is how the PNG is written, not what it shows."""
    import lie_estimation.eval.plots as plots

    def build_figure(*a, **k):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(1, 1), dpi=20)
        FigureCanvasAgg(fig)
        fig.add_subplot().plot([0, 1])
        return fig

    monkeypatch.setattr(plots, "build_figure", build_figure)


@contextlib.contextmanager
def _as_nobody():
    """Run as user nobody (root ignores directory permissions); the real uid stays root to switch back."""
    os.setegid(NOBODY)
    os.seteuid(NOBODY)
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)


# ---------------------------------------------------------------------------------------------------------------
# the matrix
# ---------------------------------------------------------------------------------------------------------------
# command -> (argument builder, [(option, kind)]); kind: bag | tum | png | g2o | yaml | import
COMMANDS = {
    "replay": (lambda w: ["replay", str(w["bag"]), "--map", str(w["map"])],
               [("--output", "bag"), ("--tum", "tum"), ("--plot", "png")]),
    "smooth": (lambda w: ["smooth", str(w["bag"]), "--map", str(w["map"]), "--max-iterations", "3"],
               [("--output", "bag"), ("--tum", "tum"), ("--plot", "png")]),
    "optimize": (lambda w: ["optimize", str(w["graph"]), "--quiet", "--max-iterations", "5"], [("--output", "g2o")]),
    "simulate": (lambda w: ["simulate", "--duration", "1", "--quiet"], [("OUT", "bag"), ("--map", "yaml")]),
    "import": (lambda w: ["import", "utias-2d", str(w["mat"])], [("OUTDIR", "import")]),
}
CONDITIONS = ("new", "existing", "folder", "earlier-bag", "input", "missing-dir", "read-only", "full")
CASES = [
    pytest.param(cmd, opt, kind, cond, force, id=f"{cmd}{opt}-{cond}{'-force' if force else ''}")
    for cmd, (_, opts) in COMMANDS.items()
    for opt, kind in opts
    for cond in CONDITIONS
    for force in (False, True)
    if not (cond in ("folder", "earlier-bag") and kind not in ("bag", "import"))
    if not (cond == "input" and cmd == "simulate")
    if not (cond == "full" and kind == "import")
]


def _target(w: dict, case: Path, cmd: str, kind: str, cond: str) -> Path:
    """The output path of a case, with the world set up for the condition."""
    name = {"bag": "out.mcap", "tum": "traj.txt", "png": "fig.png", "g2o": "out.g2o", "yaml": "map.yaml",
            "import": "imported"}[kind]
    if cond == "new":
        return case / name
    if cond == "existing":
        if kind == "import":
            (case / name).mkdir()
            (case / name / "map.yaml").write_text("precious\n")
            return case / name
        (case / name).write_text("precious\n")
        return case / name
    if cond == "folder":
        d = case / ("out" if kind == "bag" else name)
        d.mkdir()
        (d / "n.txt").write_text("precious\n")
        if kind == "import":
            (d / "map.yaml").mkdir()  # map.yaml a folder of other files
            (d / "map.yaml" / "n.txt").write_text("precious\n")
        return d
    if cond == "earlier-bag":
        if kind == "import":
            d = case / name
            d.mkdir()
            shutil.copytree(w["earlier"], d / "lost_in_the_woods.mcap")  # a bag directory where a .mcap goes
            return d
        shutil.copytree(w["earlier"], case / "earlier")
        return case / "earlier"
    if cond == "input":
        if kind == "import":  # OUTDIR holding the dataset file under the name of one of the outputs
            d = case / name
            d.mkdir()
            shutil.copy(w["mat"], d / "params.yaml")
            w["mat"] = d / "params.yaml"
            return d
        return {"bag": w["bag"], "tum": w["map"], "png": w["bag"], "g2o": w["graph"], "yaml": w["map"]}[kind]
    if cond == "missing-dir":
        return case / "nowhere" / "deeper" / name
    if cond == "read-only":
        d = case / "ro"
        d.mkdir()
        (d / "keep.txt").write_text("precious\n")
        d.chmod(0o555)
        return d / name
    if cond == "full":
        return Path("/dev/full")
    raise AssertionError(cond)


def _args(w: dict, case: Path, cmd: str, opt: str, target: Path) -> list[str]:
    args = COMMANDS[cmd][0](w)
    if cmd == "simulate":
        if opt == "OUT":
            return ["simulate", str(target), "--map", str(case / "side" / "sim_map.yaml")] + args[1:]
        return ["simulate", str(case / "side" / "sim.mcap"), "--map", str(target)] + args[1:]
    if cmd == "import":
        return args + [str(target)]
    return args + [opt, str(target)]


def _expect_success(cond: str, force: bool, kind: str) -> bool:
    if cond in ("new",):
        return True
    if cond == "missing-dir":
        return kind == "import"  # OUTDIR is created; other outputs need their directory
    if cond == "existing":
        return force
    if cond == "earlier-bag":
        return force
    return False


def _check_complete(w: dict, kind: str, path: Path, cmd: str) -> None:
    if kind == "bag":
        with bagio.open_bag(path) as b, bagio.open_bag(w["bag"]) as src:
            if cmd == "simulate":
                assert b.topics[bagio.ODOM_TOPIC].count > 0
            else:
                assert b.topics[bagio.ODOM_TOPIC].count == src.topics[bagio.ODOM_TOPIC].count
                assert b.topics[bagio.POSE_TOPIC].count > 0
            assert len(list(b.raw())) == b.message_count
    elif kind == "tum":
        from lie_estimation.eval.trajectory import read_tum

        assert len(read_tum(path)) > 0
    elif kind == "png":
        data = path.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82")
    elif kind == "g2o":
        from lie_estimation.smoothing.g2o import read_g2o

        assert len(read_g2o(path)) == 6
    elif kind == "yaml":
        from lie_estimation.sensors.landmarks import LandmarkMap

        assert len(LandmarkMap.from_yaml(path)) > 0
    elif kind == "import":
        for n in ("map.yaml", "params.yaml", "params_calibrated.yaml"):
            assert (path / n).is_file() and (path / n).read_text() != "precious\n"
        with bagio.open_bag(path / "lost_in_the_woods.mcap") as b:
            assert b.topics[bagio.ODOM_TOPIC].count == 40


@pytest.mark.parametrize("cmd,opt,kind,cond,force", CASES)
def test_every_output_is_refused_or_complete_and_inputs_never_change(world, tmp_path_factory, capsys,
                                                                        cmd, opt, kind, cond, force):
    w = dict(world)
    case = Path(tempfile.mkdtemp(prefix="case-", dir=w["base"]))
    case.chmod(0o777)
    (case / "side").mkdir()  # simulate: the directory of the other output
    (case / "side").chmod(0o777)
    try:
        target = _target(w, case, cmd, kind, cond)
        inputs = [w["bag"], w["map"], w["graph"], w["mat"]]
        before = {p: _digest(p) for p in inputs}
        snap = _snapshot(case)
        args = _args(w, case, cmd, opt, target) + (["--force"] if force else [])
        capsys.readouterr()
        if cond == "read-only" and ROOT:
            with _as_nobody():
                rc = cli.main(args)
        else:
            rc = cli.main(args)
        err = capsys.readouterr().err
        assert {p: _digest(p) for p in inputs} == before, "an input changed"
        assert not _leftovers(case, w["base"] / "inputs"), "a staging file remains"
        assert "Traceback" not in err
        if _expect_success(cond, force, kind):
            assert rc == 0, err
            _check_complete(w, kind, target, cmd)
        else:
            assert rc != 0
            lines = err.strip().splitlines()
            assert len(lines) == 1 and str(target) in lines[0], err
            assert _snapshot(case) == snap, "the output directory changed"
            if cond == "full" and force and kind != "bag":
                assert "No space left on device" in lines[0]
            if cond in ("existing", "earlier-bag") and not force:
                assert "--force" in lines[0]
    finally:
        for d in case.rglob("*"):
            if d.is_dir():
                d.chmod(0o755)
        shutil.rmtree(case, ignore_errors=True)


@pytest.mark.parametrize("args", [
    ["replay", "{bag}", "--map", "{map}", "--tum", "{c}/x", "--plot", "{c}/x"],
    ["replay", "{bag}", "--map", "{map}", "--tum", "{c}/x.mcap", "--output", "{c}/./x.mcap"],
    ["simulate", "{c}/x.mcap", "--map", "{c}/x.mcap", "--duration", "1"],
], ids=["tum=plot", "tum=output", "out=map"])
def test_two_outputs_on_one_path_are_refused(world, tmp_path, capsys, args):
    args = [a.format(bag=world["bag"], map=world["map"], c=tmp_path) for a in args]
    for force in ([], ["--force"]):
        assert cli.main(args + force) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "same path" in err[0]
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------------------------
# the reproductions of the issue
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["replay", "simulate"])
def test_force_never_deletes_a_folder_of_other_files(world, tmp_path, capsys, cmd):
    d = tmp_path / "d"
    d.mkdir()
    (d / "n.txt").write_text("x\n")
    args = (["replay", str(world["bag"]), "--map", str(world["map"]), "--output", str(d)] if cmd == "replay"
            else ["simulate", str(d), "--map", str(tmp_path / "m.yaml"), "--duration", "1"])
    assert cli.main(args + ["--force"]) == 1
    err = capsys.readouterr().err
    assert str(d) in err and "n.txt" in err
    assert sorted(p.name for p in d.iterdir()) == ["n.txt"] and (d / "n.txt").read_text() == "x\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_force_replaces_a_bag_directory_it_wrote(world, tmp_path, capsys):
    out = tmp_path / "rec"
    args = ["replay", str(world["bag"]), "--map", str(world["map"]), "--output", str(out), "--json"]
    assert cli.main(args) == 0
    first = _digest(out)
    assert cli.main(args) == 1 and "--force" in capsys.readouterr().err
    assert cli.main(args + ["--force"]) == 0
    assert _digest(out) == first  # the same output, deterministic
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "rec.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]


@pytest.mark.parametrize("cmd", ["replay", "smooth"])
def test_output_replaces_an_earlier_estimate_and_keeps_metadata_and_attachments(world, tmp_path, capsys, cmd):
    from mcap.records import Attachment

    src = tmp_path / "with_extras.mcap"
    with bagio.open_bag(world["bag"]) as b, bagio.BagWriter(src) as out:
        out.copy_extras(bagio.read_extras(world["bag"]))  # the simulator's configuration
        out.set_custom_data("robot", "rover-7")
        out.add_metadata("calibration", {"lever_arm": "0.2"})
        out.add_attachment(Attachment(create_time=1, log_time=2, name="urdf.xml", media_type="text/xml",
                                      data=b"<robot/>"))
        for raw in b.raw():
            out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    base = [cmd, "--map", str(world["map"]), "--json"] + (["--max-iterations", "3"] if cmd == "smooth" else [])
    first, second = tmp_path / "first.mcap", tmp_path / "second"
    assert cli.main(base[:1] + [str(src)] + base[1:] + ["--output", str(first)]) == 0
    assert cli.main(base[:1] + [str(first)] + base[1:] + ["--output", str(second)]) == 0
    capsys.readouterr()
    with bagio.open_bag(first) as a, bagio.open_bag(second) as b:
        n = a.topics[bagio.POSE_TOPIC].count
        assert n > 0 and b.topics[bagio.POSE_TOPIC].count == n  # replaced, not 2 n
        assert [m.log_time_ns for m in a.raw(bagio.POSE_TOPIC)] == [m.log_time_ns for m in b.raw(bagio.POSE_TOPIC)]
    for p in (first, second):
        e = bagio.read_extras(p)
        assert e.custom_data["robot"] == "rover-7" and "localisation.simulate" in e.custom_data
        assert e.metadata == [("calibration", {"lever_arm": "0.2"})]
        assert [(a.name, a.data) for a in e.attachments] == [("urdf.xml", b"<robot/>")]
    import yaml

    info = yaml.safe_load((second / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["custom_data"]["robot"] == "rover-7"


def test_outputs_are_checked_before_the_work_starts(world, tmp_path, monkeypatch, capsys):
    import lie_estimation.pipelines.replay as replay_mod
    import lie_estimation.pipelines.smooth as smooth_mod
    import lie_estimation.smoothing.solver as solver_mod

    def never(*a, **k):
        raise AssertionError("the work started before the outputs were checked")

    monkeypatch.setattr(replay_mod, "replay", never)
    monkeypatch.setattr(smooth_mod, "smooth_bag", never)
    monkeypatch.setattr(solver_mod, "optimize", never)
    taken = tmp_path / "taken.txt"
    taken.write_text("precious\n")
    for args in (["replay", str(world["bag"]), "--map", str(world["map"]), "--plot", str(taken)],
                 ["smooth", str(world["bag"]), "--map", str(world["map"]), "--tum", str(taken)],
                 ["optimize", str(world["graph"]), "--output", str(taken)],
                 ["replay", str(world["bag"]), "--map", str(world["map"]), "--tum", str(tmp_path / "no" / "t")]):
        assert cli.main(args) == 1
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and ("exists" in err or "does not exist" in err)
    assert taken.read_text() == "precious\n"


def test_a_failed_command_removes_the_outputs_it_had_completed(world, tmp_path, capsys):
    tum, bag = tmp_path / "t.txt", tmp_path / "o.mcap"
    args = ["replay", str(world["bag"]), "--map", str(world["map"]), "--json", "--output", str(bag), "--tum", str(tum),
            "--plot", "/dev/full", "--force"]
    assert cli.main(args) == 1
    assert "cannot write /dev/full" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    # an output that existed before (replaced with --force) is not deleted
    tum.write_text("old\n")
    assert cli.main(args) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"] and tum.read_text().startswith("# timestamp")


def test_optimize_output_onto_a_directory_is_one_line(world, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for force in ([], ["--force"]):
        assert cli.main(["optimize", str(world["graph"]), "--quiet", "--output", "."] + force) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--output ." in err[0] and "Traceback" not in err[0]
    assert list(tmp_path.iterdir()) == []


def test_tum_onto_the_input_is_refused_even_with_force(world, tmp_path, capsys):
    bag = tmp_path / "in.mcap"
    shutil.copy(world["bag"], bag)
    link = tmp_path / "link.mcap"
    link.symlink_to(bag)
    hard = tmp_path / "hard.mcap"
    os.link(bag, hard)
    before = _digest(bag)
    for target in (bag, link, hard, tmp_path / "." / "in.mcap"):
        assert cli.main(["replay", str(bag), "--map", str(world["map"]), "--tum", str(target), "--force"]) == 1
        err = capsys.readouterr().err
        assert str(target) in err and "input" in err
    assert _digest(bag) == before


def test_output_inside_an_input_bag_directory_is_refused(world, tmp_path, capsys):
    rec = tmp_path / "rec"
    shutil.copytree(world["earlier"], rec)
    before = _digest(rec)
    mp = world["base"] / "earlier_map.yaml"
    assert cli.main(["replay", str(rec), "--map", str(mp), "--tum", str(rec / "t.txt"), "--force"]) == 1
    assert "inside" in capsys.readouterr().err
    # and a bag directory output holding the input
    assert cli.main(["replay", str(rec / "earlier.mcap"), "--map", str(mp), "--output", str(rec), "--force"]) == 1
    assert "holding the input" in capsys.readouterr().err
    assert _digest(rec) == before


# ---------------------------------------------------------------------------------------------------------------
# failures while writing, in a subprocess: a file-size limit, SIGTERM
# ---------------------------------------------------------------------------------------------------------------
def _python(code: str, *args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=REPO, **kw)


_LIMITED = """
import contextlib, io, json, resource, sys
from lie_estimation import cli
resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))
runs = []
for args in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(args)
    runs.append((rc, err.getvalue()))
print(json.dumps(runs))
"""


def test_a_file_size_limit_leaves_nothing_and_names_the_path(world, tmp_path):
    import resource

    outs = [("--tum", tmp_path / "t.txt"), ("--output", tmp_path / "o.mcap"), ("--output", tmp_path / "o")]
    runs = [["replay", str(world["bag"]), "--map", str(world["map"]), "--json", opt, str(out)] for opt, out in outs]
    p = _python(_LIMITED, json.dumps(runs))
    stdout, err = p.communicate(timeout=300)
    assert resource.getrlimit(resource.RLIMIT_FSIZE)[0] != 2048  # the limit was the child's only
    assert p.returncode == 0, err
    for (rc, err), (_, out) in zip(json.loads(stdout.splitlines()[-1]), outs):
        lines = err.strip().splitlines()
        assert rc == 1 and len(lines) == 1, err
        assert f"cannot write {out}" in lines[0] and "File too large" in lines[0], err
    assert list(tmp_path.iterdir()) == []


_SLOW_WRITER = """
import sys, time
from lie_estimation import bagio, cli
write = bagio.BagWriter.write_raw
def slow(self, *a):
    write(self, *a)
    time.sleep(0.02)  # a big bag on a slow disk
bagio.BagWriter.write_raw = slow
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.parametrize("sig,status,word,name", [(signal.SIGTERM, 143, "terminated", "o.mcap"),
                                                  (signal.SIGTERM, 143, "terminated", "o"),
                                                  (signal.SIGINT, 130, "interrupted", "o.mcap")])
def test_a_signal_while_writing_the_bag_leaves_nothing(world, tmp_path, sig, status, word, name):
    out = tmp_path / name
    p = _python(_SLOW_WRITER, "replay", str(world["bag"]), "--map", str(world["map"]), "--json", "--output", str(out))
    deadline = time.monotonic() + 300
    while not list(tmp_path.glob(f".{name}.*{STAGING_SUFFIX}")):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(0.3)  # well inside the writing (about 1 s of it at 0.02 s per message)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == status, err
    assert err.strip().splitlines()[-1] == f"localisation replay: {word}"
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------------------------
# the mechanism
# ---------------------------------------------------------------------------------------------------------------
def test_is_replaceable_bag(world, tmp_path):
    assert is_replaceable_bag(world["earlier"]) == (True, "")
    (tmp_path / "x.mcap").write_bytes(b"")
    assert is_replaceable_bag(tmp_path / "x.mcap")[0]
    (tmp_path / "notes").write_text("x")
    assert not is_replaceable_bag(tmp_path / "notes")[0]
    bag = tmp_path / "bag"
    shutil.copytree(world["earlier"], bag)
    assert is_replaceable_bag(bag)[0]
    (bag / "extra.txt").write_text("mine")
    ok, why = is_replaceable_bag(bag)
    assert not ok and "extra.txt" in why
    empty = tmp_path / "empty"
    empty.mkdir()
    assert is_replaceable_bag(empty)[0]  # nothing to lose


def test_staged_keeps_the_old_file_until_the_new_one_is_complete(tmp_path):
    target = tmp_path / "t.txt"
    target.write_text("old\n")
    with pytest.raises(RuntimeError):
        with Staged(target) as st:
            st.path.write_text("half")
            assert target.read_text() == "old\n"
            raise RuntimeError("boom")
    assert target.read_text() == "old\n" and sorted(tmp_path.iterdir()) == [target]
    with Staged(target) as st:
        st.path.write_text("new\n")
    assert target.read_text() == "new\n" and sorted(tmp_path.iterdir()) == [target]
    with pytest.raises(OSError, match="exists"):
        with Staged(target, overwrite=False) as st:
            st.path.write_text("newer\n")
    assert target.read_text() == "new\n" and sorted(tmp_path.iterdir()) == [target]


def test_staged_writes_into_a_special_file():
    with Staged("/dev/null") as st:
        st.path.write_text("discarded")
    assert not Path(st.dir).exists()


def test_the_plan_names_the_option(tmp_path):
    (tmp_path / "a").write_text("x")
    plan = OutputPlan(force=False)
    plan.add(tmp_path / "a", "--tum")
    with pytest.raises(OSError, match=r"--tum .*a exists \(use --force"):
        plan.check()
    plan = OutputPlan(force=True, inputs=[tmp_path / "a"])
    plan.add(tmp_path / "a", "--plot")
    with pytest.raises(OSError, match="is the input"):
        plan.check()
