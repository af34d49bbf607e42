"""The `localisation` command skeleton and `localisation simulate`, including the bundled bags' regeneration."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import types
from pathlib import Path

import pytest

from lie_estimation import cli

REPO = Path(__file__).resolve().parent.parent


def run_cli(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "lie_estimation.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def test_help_lists_commands_without_importing_heavy_modules():
    code = (
        "import sys\n"
        "from lie_estimation.cli import main\n"
        "status = main(['--help'])\n"
        "heavy = [m for m in ('rclpy', 'rosbags', 'matplotlib', 'scipy', 'yaml', 'lie_estimation.pipelines.simulate')"
        " if m in sys.modules]\n"
        "print('STATUS', status, 'HEAVY', heavy)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60).stdout
    assert "simulate" in out
    assert "STATUS 0 HEAVY []" in out


def test_module_entry_point_and_version():
    r = run_cli("--version")
    assert r.returncode == 0
    from lie_estimation import __version__

    assert r.stdout.strip() == f"localisation {__version__}"
    r = run_cli()
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_unknown_command_is_a_usage_error(capsys):
    assert cli.main(["frobnicate"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice" in err and len(err.strip().splitlines()) == 1


def test_commands_without_a_module_are_not_listed(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "ghost", ("lie_estimation.cli.no_such_module", "not there"))
    assert cli.main(["--help"]) == 0
    assert "ghost" not in capsys.readouterr().out
    assert cli.main(["ghost"]) == 2


def _fake_command(monkeypatch, behaviour):
    mod = types.ModuleType("lie_estimation.cli._fake")

    def add_parser(sub):
        p = sub.add_parser("fake", help="a test command")
        p.add_argument("path")
        return p

    def run(args):
        return behaviour(args)

    mod.add_parser, mod.run = add_parser, run
    monkeypatch.setitem(sys.modules, "lie_estimation.cli._fake", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("lie_estimation.cli._fake", "a test command"))
    monkeypatch.setattr(cli, "_available", lambda name: name in ("fake", "simulate"))


def _raise(exc):
    def f(args):
        raise exc

    return f


@pytest.mark.parametrize(
    "exc,status,text",
    [
        (FileNotFoundError(2, "No such file or directory", "x.mcap"), 1, "No such file or directory: x.mcap"),
        (ValueError("x.mcap: cannot open bag: bad magic\n  more detail"), 1, "x.mcap: cannot open bag"),
        (cli.CommandError("bag lacks /odom"), 1, "bag lacks /odom"),
        (cli.CommandError("--foo needs --bar", status=2), 2, "--foo needs --bar"),
    ],
)
def test_errors_are_one_line_with_the_right_status(monkeypatch, capsys, exc, status, text):
    _fake_command(monkeypatch, _raise(exc))
    assert cli.main(["fake", "x.mcap"]) == status
    err = capsys.readouterr().err
    assert err.startswith("localisation fake: error: ") and text in err
    assert len(err.strip().splitlines()) == 1


def test_run_status_is_returned_and_bugs_are_not_hidden(monkeypatch):
    _fake_command(monkeypatch, lambda args: 3 if args.path == "three" else 0)
    assert cli.main(["fake", "three"]) == 3
    assert cli.main(["fake", "zero"]) == 0
    _fake_command(monkeypatch, _raise(ZeroDivisionError("a bug")))
    with pytest.raises(ZeroDivisionError):
        cli.main(["fake", "x"])


# ---------------------------------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------------------------------
def test_simulate_help():
    r = run_cli("simulate", "--help")
    assert r.returncode == 0
    for flag in ("--map", "--scenario", "--group", "--duration", "--seed", "--outliers", "--dropout",
                 "--odom-rate", "--landmark-rate", "--fov", "--range-max", "per message"):
        assert flag in r.stdout


def test_simulate_writes_bag_and_map(tmp_path, capsys):
    pytest.importorskip("rosbags")
    yaml = pytest.importorskip("yaml")
    from lie_estimation.io import bagio

    out = tmp_path / "run.mcap"
    args = ["simulate", str(out), "--duration", "3", "--group", "se3", "--scenario", "figure8", "--seed", "5",
            "--odom-rate", "40", "--landmark-rate", "20", "--outliers", "0.1", "--landmarks", "12"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "run_map.yaml" in printed
    with bagio.open_bag(out) as bag:
        assert bag.topics[bagio.ODOM_TOPIC].count == 121
        assert bag.topics[bagio.LANDMARKS_TOPIC].count == 60
    m = yaml.safe_load((tmp_path / "run_map.yaml").read_text())
    assert m["frame_id"] == "map" and len(m["landmarks"]) == 12 and len(m["landmarks"][0]["position"]) == 3

    before = out.read_bytes()
    assert cli.main(args) == 1  # exists
    assert "--force" in capsys.readouterr().err
    assert cli.main(args + ["--force", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert out.read_bytes() == before


def test_simulate_directory_output_and_explicit_map(tmp_path):
    pytest.importorskip("rosbags")
    pytest.importorskip("yaml")
    assert cli.main(["simulate", str(tmp_path / "rec"), "--map", str(tmp_path / "m.yaml"), "--duration", "1",
                     "--quiet"]) == 0
    assert (tmp_path / "rec" / "metadata.yaml").is_file() and (tmp_path / "m.yaml").is_file()


@pytest.mark.parametrize(
    "extra,status,text",
    [
        (["--landmark-rate", "7"], 2, "landmark_rate"),
        (["--outliers", "2"], 2, "outliers"),
        (["--group", "se4"], 2, "invalid choice"),
        (["--duration", "abc"], 2, "invalid float"),
        (["--box", "0", "0", "1"], 2, "box"),
    ],
)
def test_simulate_usage_errors(tmp_path, capsys, extra, status, text):
    assert cli.main(["simulate", str(tmp_path / "x.mcap"), *extra]) == status
    err = capsys.readouterr().err
    assert text in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.mcap").exists()


def test_simulate_missing_directory(tmp_path, capsys):
    assert cli.main(["simulate", str(tmp_path / "nowhere" / "x.mcap")]) == 1
    assert "does not exist" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------------
# the bundled bags
# ---------------------------------------------------------------------------------------------------------------
def _readme_commands():
    text = (REPO / "bags" / "README.md").read_text()
    return [shlex.split(line) for line in re.findall(r"^localisation simulate .*$", text, flags=re.M)]


def test_readme_names_every_bundled_bag():
    commands = _readme_commands()
    outputs = {Path(c[2]).name for c in commands}
    bundled = {p.name for p in (REPO / "bags").glob("*.mcap")}
    assert bundled and outputs == bundled
    for name in bundled:
        assert (REPO / "bags" / name).stat().st_size <= 2_000_000
    groups = {c[c.index("--group") + 1] for c in commands}
    assert groups == {"se2", "se3"}


@pytest.mark.parametrize("command", _readme_commands(), ids=lambda c: Path(c[2]).name)
def test_bundled_bags_regenerate_byte_identically(tmp_path, command):
    pytest.importorskip("rosbags")
    pytest.importorskip("yaml")
    args = [a.replace("bags/", f"{tmp_path}/", 1) if a.startswith("bags/") else a for a in command[1:]]
    assert cli.main(args + ["--quiet"]) == 0
    for original in (command[2], command[command.index("--map") + 1]):
        fresh = tmp_path / Path(original).name
        assert fresh.read_bytes() == (REPO / original).read_bytes(), f"{original} differs from its regeneration"


@pytest.mark.parametrize("command, status", [("node", 0), ("replay", 130)])
def test_ctrl_c_while_the_command_loads_is_one_line(monkeypatch, capsys, command, status):
    # A SIGINT while the command's modules import (numpy, rclpy: seconds on a cold start) is no traceback:
    # the node's convention is a quiet exit 0, every other command's "interrupted", 130.
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main([command]) == status
    err = capsys.readouterr().err
    assert err == ("" if command == "node" else f"localisation {command}: interrupted\n")
