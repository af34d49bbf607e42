"""The node's parameters and start-up, as a user meets them: params files, ``-p``, robot_localization habits,
typos, two nodes of one name, Ctrl-C while starting.

Checks that need no rclpy context call :mod:`localisation.params` or ``main()`` in this process (``main()``
refuses a bad params file before ``rclpy.init``); node-level ones use a context of this module's own ROS domain;
what only a real start shows (warnings on stderr, exit status, a signal during the imports) runs the node in a
child process on that domain, with bounded waits.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
yaml = pytest.importorskip("yaml")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from localisation import node as node_module  # noqa: E402
from localisation import params as node_params  # noqa: E402
from localisation.node import ParameterError, create_node, main  # noqa: E402
from localisation.params import ArgumentError, check_ros_arguments, read_params_file  # noqa: E402

from ros_player import (  # noqa: E402
    REPO, RosSession, domain_id_for, node_command, read_log, ros_env, start_process, stop_process, wait_until)

DOMAIN = domain_id_for(__name__)
MAP2 = REPO / "bags" / "se2_circle_map.yaml"
START_TIMEOUT = 90.0  # s: a node start-up (imports, discovery) on a loaded machine

# robot_localization's ekf/ukf parameters (its doc/state_estimation_nodes.rst and params/ekf.yaml): names only
RL_KEYS = [
    "frequency", "sensor_timeout", "two_d_mode", "transform_time_offset", "transform_timeout", "print_diagnostics",
    "debug", "debug_out_file", "permit_corrected_publication", "publish_acceleration", "smooth_lagged_data",
    "history_length", "reset_on_time_jump", "predict_to_current_time", "process_noise_covariance",
    "dynamic_process_noise_covariance", "initial_estimate_covariance", "initial_state", "disabled_at_startup",
    "use_control", "stamped_control", "control_timeout", "control_config", "acceleration_limits",
    "deceleration_limits", "acceleration_gains", "deceleration_gains", "gravitational_acceleration", "tf_prefix",
    "base_link_frame_output", "alpha", "beta", "kappa",
    "odom0", "odom1", "twist0", "imu0", "pose0", "odom0_config", "imu0_config", "pose1_config", "twist0_config",
    "odom0_differential", "pose0_differential", "imu0_differential", "odom0_relative", "imu0_relative",
    "odom0_queue_size", "imu0_queue_size", "twist0_nodelay", "odom0_pose_rejection_threshold",
    "odom0_twist_rejection_threshold", "pose0_rejection_threshold", "twist0_rejection_threshold",
    "imu0_pose_rejection_threshold", "imu0_twist_rejection_threshold",
    "imu0_angular_velocity_rejection_threshold", "imu0_linear_acceleration_rejection_threshold",
    "imu0_remove_gravitational_acceleration", "odom0_pose_use_child_frame",
]
# ... and those this node has under the same name (declared: never warned about)
RL_SHARED = ["map_frame", "odom_frame", "base_link_frame", "world_frame", "publish_tf"]


@pytest.fixture(scope="module")
def context():
    with RosSession(DOMAIN, name="test_node_params") as session:  # its own rclpy context on this module's domain
        yield session.context


def _node(context, *extra, cli_args=None, **params):
    base = dict(mode="se2", landmark_map_file=str(MAP2), diagnostics_period=0.0)
    base.update(params)
    overrides = [Parameter(k, value=v) for k, v in base.items()] + [Parameter(k, value=v) for k, v in extra]
    return create_node(lifecycle=False, context=context, parameter_overrides=overrides, cli_args=cli_args)


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


# ----------------------------------------------------------------------------------------------------------------
# robot_localization's keys and typos
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", RL_KEYS)
def test_every_robot_localization_key_gets_an_equivalent_or_a_reason(key):
    advice = node_params.robot_localization_advice(key)
    assert advice, key
    # "use X" names a parameter this node has; anything else says why there is none
    m = re.match(r"use (\w+)", advice)
    if m:
        assert m.group(1) in node_params.SPECS, advice
    else:
        assert re.match(r"(not supported|not needed|not applicable|always on)", advice), advice


def test_robot_localization_keys_the_node_shares_are_declared_not_warned():
    for key in RL_SHARED:
        assert key in node_params.SPECS
    assert node_params.robot_localization_advice("lag") is None
    assert node_params.robot_localization_advice("odom_topic") is None


def test_unknown_parameters_are_named_with_the_nearest_name_or_the_equivalent(context):
    node = _node(context, ("lga", 0.3), ("landmarks.idz", [1]), ("publsh_tf", False), ("two_d_mode", True),
                 ("odom0", "/wheel/odom"), ("odom0_config", [True, False]), ("zzzz", 1), ("sensor_timeout", 0.1))
    try:
        warnings = node_params.unknown_parameters(node)
    finally:
        node.destroy_node()
    by_name = {re.search(r"'([^']+)'", w).group(1): w for w in warnings}
    assert sorted(by_name) == sorted(["lga", "landmarks.idz", "publsh_tf", "two_d_mode", "odom0", "odom0_config",
                                      "zzzz", "sensor_timeout"])
    assert "did you mean 'lag'" in by_name["lga"]
    assert "did you mean 'landmarks.ids'" in by_name["landmarks.idz"]
    assert "did you mean 'publish_tf'" in by_name["publsh_tf"]
    assert "did you mean" not in by_name["zzzz"] and "docs/node.md" in by_name["zzzz"]
    assert "robot_localization" in by_name["two_d_mode"] and "mode" in by_name["two_d_mode"]
    assert "odom_topic" in by_name["odom0"]
    assert "not supported" in by_name["sensor_timeout"]
    # the node's own parameters and rclpy's (use_sim_time) are not warned about
    node = _node(context, ("use_sim_time", False), ("lag", 0.4))
    try:
        assert node_params.unknown_parameters(node) == []
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------------------------------------------
# Params files and -p values, before rcl
# ----------------------------------------------------------------------------------------------------------------
def test_params_files_are_read_with_sections_and_lines(tmp_path):
    f = read_params_file(_write(tmp_path / "p.yaml", (
        "/**:\n  ros__parameters:\n    use_sim_time: true\n"
        "robot1:\n  localisation:\n    ros__parameters:\n      lag: 1.0\n      landmarks:\n        ids: [1, 2]\n"
        "ekf_filter_node:\n  ros__parameters:\n    frequency: 30.0\n")))
    assert f.sections == {"/**": ["use_sim_time"], "/robot1/localisation": ["lag", "landmarks.ids"],
                          "/ekf_filter_node": ["frequency"]}
    assert f.sections_for("/localisation") == ["/**"]
    assert f.sections_for("/robot1/localisation") == ["/**", "/robot1/localisation"]
    assert read_params_file(str(REPO / "config" / "localisation.yaml")).sections_for("/localisation")


@pytest.mark.parametrize("text, fragment", [
    ("localisation:\n  ros__parameters:\n    lag: 0.5\n    gate_probability: 0.99\n    lag: 2.0\n",
     "p.yaml:5: duplicate key 'lag' (first on line 3)"),
    ("localisation:\n  ros__parameters:\n    lag: 0.5\nlocalisation:\n  ros__parameters:\n    mode: se3\n",
     "p.yaml:4: duplicate key 'localisation' (first on line 1)"),
    ("localisation:\n  ros__parameters:\n    lag: [1,\n", "p.yaml:4:1: not valid YAML"),
    ("localisation:\n  ros__parameters:\n    mode: se2\n   lag: 1\n", "p.yaml:4:"),
])
def test_a_malformed_or_ambiguous_params_file_is_one_line_naming_file_and_line(tmp_path, text, fragment):
    path = _write(tmp_path / "p.yaml", text)
    with pytest.raises(ArgumentError) as err:
        check_ros_arguments(["node", "--ros-args", "--params-file", path])
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_missing_or_unreadable_params_files_and_bad_p_values_are_named(tmp_path):
    def error(*args):
        with pytest.raises(ArgumentError) as err:
            check_ros_arguments(["node", "--ros-args", *args])
        return str(err.value)

    assert error("--params-file", str(tmp_path / "none.yaml")) == f"params file not found: {tmp_path / 'none.yaml'}"
    assert "Is a directory" in error("--params-file", str(tmp_path))
    assert error("-p", "lag") == "-p lag: expected NAME:=VALUE"
    assert "-p lag:=[1," in error("-p", "lag:=[1,") and "not valid YAML" in error("-p", "lag:=[1,")
    # arguments outside --ros-args are the program's, not rcl's
    assert check_ros_arguments(["node", "--params-file", "x", "--ros-args", "-p", "lag:=1", "--", "-p", "y"]) == []


def test_main_refuses_a_bad_params_file_with_one_line_and_status_2(tmp_path, capsys):
    # main() checks the files before rclpy.init (which would raise RCLInvalidROSArgsError with a traceback)
    bad = _write(tmp_path / "bad.yaml", "localisation:\n  ros__parameters:\n    lag: [1,\n")
    dup = _write(tmp_path / "dup.yaml", "localisation:\n  ros__parameters:\n    lag: 0.5\n    lag: 2.0\n")
    for args, fragment in ((["--params-file", str(tmp_path / "none.yaml")], "params file not found"),
                           (["--params-file", bad], "bad.yaml:4:1: not valid YAML"),
                           (["--params-file", dup], "dup.yaml:4: duplicate key 'lag'"),
                           (["-p", "lag:=[1,"], "not valid YAML")):
        assert main(["localisation node", "--ros-args", *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("localisation node: error: ") and fragment in err and err.count("\n") == 1, err


def test_wrong_types_are_refused_naming_the_parameter(context):
    with pytest.raises(ParameterError, match="parameter 'lag': must be a number, got True"):
        _node(context, lag=True)
    # rclpy's own parameters too (rclpy raises InvalidParameterTypeException from inside Node())
    with pytest.raises(ParameterError, match="parameter 'use_sim_time': must be of type bool, got 1 .integer."):
        _node(context, use_sim_time=1)


def _run(args, timeout=START_TIMEOUT):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout,
                          env=ros_env(DOMAIN), cwd=REPO, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("entry", [["-m", "localisation.node"], ["-m", "lie_estimation.cli", "node"]],
                         ids=["python -m localisation.node", "localisation node"])
def test_the_command_line_names_a_missing_params_file_in_one_line(entry, tmp_path):
    r = _run([*entry, "--ros-args", "--params-file", str(tmp_path / "none.yaml")])
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"localisation node: error: params file not found: {tmp_path / 'none.yaml'}\n"
    r = _run([*entry, "--ros-args", "--params-file", "config/localisation.yaml", "-p", "use_sim_time:=1"])
    assert r.returncode == 2, r.stderr
    assert r.stderr == "localisation node: error: parameter 'use_sim_time': must be of type bool, got 1 (integer)\n"


def test_a_robot_localization_file_gets_a_warning_per_key(tmp_path):
    # robot_localization's ekf.yaml with its root key renamed, plus one kept as it was, plus a typo in -p
    renamed = _write(tmp_path / "ekf.yaml", yaml.safe_dump({"localisation": {"ros__parameters": {
        "landmark_map_file": str(MAP2), "frequency": 30.0, "sensor_timeout": 0.1, "two_d_mode": True,
        "world_frame": "map", "map_frame": "map", "odom_frame": "odom", "base_link_frame": "base_link",
        "publish_tf": True, "odom0": "/odom", "odom0_config": [True] * 15, "odom0_differential": False,
        "imu0": "/imu", "pose0": "/pose", "twist0": "/twist", "process_noise_covariance": [0.05] * 15,
        "initial_state": [0.0] * 15}}}))
    kept = _write(tmp_path / "kept.yaml", "ekf_filter_node:\n  ros__parameters:\n    frequency: 30.0\n")
    proc = start_process(node_command(renamed, "--params-file", kept, "-p", "lga:=0.3"), DOMAIN, tmp_path, "node")
    try:
        expected = ["frequency", "sensor_timeout", "two_d_mode", "odom0", "odom0_config", "odom0_differential",
                    "imu0", "pose0", "twist0", "process_noise_covariance", "initial_state", "lga"]
        wait_until(lambda: "configured" in read_log(proc)[1] and all(f"'{k}'" in read_log(proc)[1] for k in expected),
                   START_TIMEOUT, what="the warnings", alive=proc)
        err = read_log(proc)[1]
    finally:
        code = stop_process(proc)
    assert code == 0, read_log(proc)[1][-3000:]
    warned = {m.group(1): line for line in err.splitlines() if "[WARN]" in line
              for m in [re.search(r"parameter '([^']+)'", line)] if m}
    assert sorted(warned) == sorted(expected), err
    assert "use odom_topic" in warned["odom0"] and "use publish_rate" in warned["frequency"]
    assert "did you mean 'lag'" in warned["lga"]
    assert f"params file {kept}: no section applies to this node (/localisation" in err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------------------------------------------
# Two nodes of one name
# ----------------------------------------------------------------------------------------------------------------
class _Log:
    def __init__(self):
        self.warnings = []

    def warning(self, text, **kw):
        self.warnings.append(text)

    def __getattr__(self, name):
        return lambda *a, **kw: None


def test_a_second_node_of_the_same_name_is_warned_about(context, monkeypatch):
    # a name of this test's own: a node of another test (one that died, say) can stay in the graph for a while
    monkeypatch.setattr(node_module, "NAME_CHECK_PERIOD", 0.1)
    name = f"localisation_twin_{os.getpid()}"
    first = _node(context, cli_args=["--ros-args", "-r", f"__node:={name}"])
    second = _node(context, cli_args=["--ros-args", "-r", f"__node:={name}"])
    other = _node(context, cli_args=["--ros-args", "-r", f"__node:={name}_other"])
    logs = {}
    executor = SingleThreadedExecutor(context=context)
    try:
        for n in (first, second, other):
            logs[n.get_name()] = logs.get(n.get_name(), []) + [_Log()]
            n.get_logger = lambda log=logs[n.get_name()][-1]: log  # the check's warnings land here
            executor.add_node(n)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not all(log.warnings for log in logs[name]):
            executor.spin_once(timeout_sec=0.1)
        for _ in range(10):  # the other node's checks run too
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        for n in (first, second, other):
            n.destroy_node()
    for log in logs[name]:
        assert len(log.warnings) == 1, log.warnings  # once, not every period
        assert f"2 nodes named /{name} run on ROS domain {DOMAIN}" in log.warnings[0]
        assert "__node:=" in log.warnings[0]
    assert logs[f"{name}_other"][0].warnings == []


def test_two_node_processes_of_the_same_name_warn(tmp_path):
    name = f"localisation_twin_process_{os.getpid()}"  # this test's own (see the test above)
    shipped = (REPO / "config" / "localisation.yaml").read_text()
    assert "\nlocalisation:\n" in shipped
    params = _write(tmp_path / "twin.yaml", shipped.replace("\nlocalisation:\n", f"\n{name}:\n", 1))
    a = start_process(node_command(params, "-r", f"__node:={name}"), DOMAIN, tmp_path, "a")
    b = start_process(node_command(params, "-r", f"__node:={name}"), DOMAIN, tmp_path, "b")
    try:
        for proc in (a, b):
            wait_until(lambda: f"2 nodes named /{name}" in read_log(proc)[1], START_TIMEOUT,
                       what="the duplicate-name warning", alive=proc)
    finally:
        codes = [stop_process(a), stop_process(b)]
    assert codes == [0, 0], read_log(a)[1][-2000:] + read_log(b)[1][-2000:]


# ----------------------------------------------------------------------------------------------------------------
# Ctrl-C while starting
# ----------------------------------------------------------------------------------------------------------------
INTERRUPT_AT = '''
"""interrupt_at.py MODULE ENTRY ARGS...: run ENTRY with SIGINT sent to itself when MODULE is first imported."""
import importlib.abc, os, runpy, signal, sys

target, entry, args = sys.argv[1], sys.argv[2], sys.argv[3:]


class Trigger(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target_module=None):
        if name == target:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None


if entry == "cli":
    from lie_estimation.cli import main  # (the localisation command's own imports come first)
sys.meta_path.insert(0, Trigger())
if entry == "module":
    sys.argv = ["localisation.node", *args]
    runpy.run_module("localisation.node", run_name="__main__", alter_sys=True)
elif entry == "script":
    sys.argv = ["node", *args]
    runpy.run_path(os.path.join("scripts", "node"), run_name="__main__")
else:
    sys.exit(main(["node", *args]))
'''


@pytest.mark.parametrize("entry, module", [
    ("module", "numpy"),      # python -m localisation.node, while node.py imports
    ("module", "rclpy"),
    ("script", "rclpy"),      # ros2 run localisation node (scripts/node)
    ("cli", "rclpy"),         # localisation node, while its command imports the node
    ("module", "tf2_ros"),    # after rclpy.init, while the node configures (rclpy's signal handler is installed)
])
def test_ctrl_c_during_start_up_is_a_quiet_exit_0(tmp_path, entry, module):
    script = tmp_path / "interrupt_at.py"
    script.write_text(INTERRUPT_AT)
    r = _run([str(script), module, entry, "--ros-args", "--params-file", "config/localisation.yaml"])
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr


def test_the_migration_guide_lists_every_robot_localization_key_the_node_knows():
    doc = (REPO / "docs" / "node.md").read_text()
    guide = doc[doc.index("## Migrating from robot_localization"):doc.index("## Parameters")]
    assert [k for k in node_params._RL_KEYS if f"`{k}`" not in guide] == []
    assert "`/odometry/filtered`" in guide and "`/localisation/odometry`" in guide
