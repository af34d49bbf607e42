"""Packaging checks: the colcon build, the ROS-free import, metadata and pins.

These guard the promises that the rest of the project relies on: that the
package builds as a ROS 2 ament_python package without a ROS install, that
``lie_estimation`` stays importable with numpy alone, and that package.xml,
setup.py and the requirement files agree with each other.
"""

from __future__ import annotations

import ast
import json
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = 'localisation'
REQUIREMENTS = REPO / 'requirements'
# Heavy or ROS-side modules that the library must never pull in on import.
FORBIDDEN_IN_LIBRARY = ('rclpy', 'scipy', 'yaml', 'matplotlib', 'rosbags', 'mcap',
                        'jax', 'gtsam', 'hypothesis', 'mpmath', 'ament_index_python')


def _package_xml() -> ET.Element:
    return ET.parse(REPO / 'package.xml').getroot()


def _colcon() -> str | None:
    """colcon from the interpreter's own environment first, then PATH."""
    beside = Path(sys.executable).with_name('colcon')
    return str(beside) if beside.exists() else shutil.which('colcon')


# (a) colcon build ----------------------------------------------------------------

def test_colcon_build_installs_marker_manifest_and_library(tmp_path: Path) -> None:
    colcon = _colcon()
    if colcon is None:
        pytest.skip('colcon is not installed (pip install -c requirements/lock.txt '
                    '-r requirements/dev.txt)')
    install = tmp_path / 'install'
    # Logs, build and install trees all go to tmp_path so the source tree stays clean.
    result = subprocess.run(
        [colcon, '--log-base', str(tmp_path / 'log'), 'build',
         '--base-paths', str(REPO),
         '--build-base', str(tmp_path / 'build'),
         '--install-base', str(install)],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'Summary: 1 package finished' in result.stdout, result.stdout

    prefix = install / PACKAGE  # colcon's default isolated layout: one prefix per package
    assert (prefix / 'share/ament_index/resource_index/packages' / PACKAGE).is_file()
    manifest = prefix / 'share' / PACKAGE / 'package.xml'
    assert manifest.read_bytes() == (REPO / 'package.xml').read_bytes()

    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / 'site-packages'
    assert site.is_dir(), sorted(p.relative_to(install).as_posix() for p in install.rglob('*'))
    # The import must come from the install tree, not from the repo or an editable install.
    probe = textwrap.dedent("""
        import sys, lie_estimation, localisation
        print(lie_estimation.__file__)
        print(localisation.__file__)
    """)
    env = dict(os.environ, PYTHONPATH=str(site))
    run = subprocess.run([sys.executable, '-c', probe], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120,
                         stdin=subprocess.DEVNULL)
    assert run.returncode == 0, run.stderr
    lib_file, nodes_file = (Path(p) for p in run.stdout.split())
    assert lib_file.is_relative_to(site), lib_file
    assert nodes_file.is_relative_to(site), nodes_file
    assert nodes_file.read_bytes() == (REPO / 'nodes' / '__init__.py').read_bytes()

    # `ros2 run localisation node` runs lib/localisation/node: it must be there, executable, and start the node
    # from the install tree (a bad parameter makes it stop at validation, before any spinning).
    exe = prefix / 'lib' / PACKAGE / 'node'
    assert exe.is_file() and os.access(exe, os.X_OK), sorted(p.name for p in (prefix / 'lib' / PACKAGE).iterdir())
    if importlib.util.find_spec('rclpy') is None:
        pytest.skip('rclpy is not installed: the executable was not started')
    env = dict(os.environ, PYTHONPATH=str(site), ROS_DOMAIN_ID=str(100 + os.getpid() % 100),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    run = subprocess.run([sys.executable, str(exe), '--ros-args', '-p', 'mode:=se4'], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert run.returncode == 2, run.stdout + run.stderr
    assert 'mode' in run.stderr + run.stdout and 'se4' in run.stderr + run.stdout, run.stdout + run.stderr

    # The installed default configuration starts the node as it is, from a directory that is neither the source
    # tree nor the install: its map is the installed example map (package://localisation/maps/...).
    share = prefix / 'share' / PACKAGE
    for name in ('se2_circle_map.yaml', 'se3_figure8_map.yaml'):
        assert (share / 'maps' / name).read_bytes() == (REPO / 'bags' / name).read_bytes(), name
    config = share / 'config' / 'localisation.yaml'
    assert config.read_bytes() == (REPO / 'config' / 'localisation.yaml').read_bytes()
    _installed_node_runs_from_its_own_config(install, exe, config, tmp_path / 'elsewhere')


def _installed_node_runs_from_its_own_config(install: Path, exe: Path, config: Path, cwd: Path) -> None:
    """Start lib/localisation/node as a user of the colcon install does (the venv's ROS, then the install's
    setup.bash), with the installed parameter file only; it must stay up, report diagnostics, republish the map
    for a late VOLATILE subscriber and turn odometry into poses, then exit 0 on SIGINT."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from lie_estimation.io import messages as M
    from ros_player import stop_process  # test/ros_player.py: SIGINT to the process group, bounded waits

    cwd.mkdir()
    domain = 150 + os.getpid() % 80
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', VENV=sys.prefix,
               INSTALL=str(install), EXE=str(exe), CONFIG=str(config))
    script = ('. "$VENV/bin/activate" && export AMENT_PREFIX_PATH="$VENV" && . "$INSTALL/setup.bash" && '
              'exec "$EXE" --ros-args --params-file "$CONFIG" -p global_localisation:=false')  # poses from odometry alone
    log = cwd / 'node.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen(['bash', '-c', script], cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        peer = rclpy.create_node('packaging_probe', context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(peer)
        got: dict[str, list] = {'diag': [], 'map': [], 'pose': []}
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        volatile = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        peer.create_subscription(DiagnosticArray, '/diagnostics', got['diag'].append, reliable)
        peer.create_subscription(PointCloud2, '/localisation/landmark_map', got['map'].append, volatile)
        peer.create_subscription(PoseWithCovarianceStamped, '/localisation/pose', got['pose'].append, reliable)
        odom = peer.create_publisher(Odometry, '/odom', reliable)

        def spin_until(cond, what, timeout=90.0):
            deadline = time.monotonic() + timeout
            while not cond():
                assert proc.poll() is None, f'the installed node exited ({proc.returncode}) waiting for {what}:\n' \
                    + log.read_text()
                assert time.monotonic() < deadline, f'timed out waiting for {what}:\n' + log.read_text()
                executor.spin_once(timeout_sec=0.05)

        spin_until(lambda: got['diag'] and got['map'], 'diagnostics and the (republished) map')
        cloud = got['map'][-1]
        assert cloud.width == 30 and [f.datatype for f in cloud.fields[:3]] == [7, 7, 7]  # FLOAT32 x y z
        spin_until(lambda: odom.get_subscription_count() > 0, 'the node to subscribe to /odom')
        cov = np.diag([0.01] * 6)
        sent = 0

        def send_and_check() -> bool:
            nonlocal sent
            stamp = peer.get_clock().now().nanoseconds
            odom.publish(M.odometry_message(stamp, [0.5, 0, 0, 0, 0, 0.1], cov, types=M.MessageTypes.rclpy()))
            sent += 1
            executor.spin_once(timeout_sec=0.05)
            return len(got['pose']) >= 3

        spin_until(send_and_check, 'poses from odometry')
        n = len(got['diag'])
        # odometry keeps coming for two whole diagnostics periods: the status covers a working node
        spin_until(lambda: send_and_check() and len(got['diag']) > n + 1, 'diagnostics while odometry arrives')
        status = got['diag'][-1].status[0]
        assert status.name == 'localisation: filter', status
        if importlib.util.find_spec('tf2_ros') is None:  # as here: the one problem is the missing TF
            assert status.level == b'\x01' and status.message.startswith('no TF map->odom: tf2_ros cannot be '
                                                                          'imported'), status.message
            assert ';' not in status.message, status.message
        else:
            assert status.level == b'\x00' and status.message == 'localising', status.message
        time.sleep(1.0)
        assert proc.poll() is None, log.read_text()
    finally:
        code = stop_process(proc, timeout=30)
        rclpy.shutdown(context=ctx)
    text = log.read_text()
    assert code == 0, text
    assert 'Traceback' not in text, text
    # the map that was loaded is the installed one, found through package:// in the installed parameter file
    assert f"{install / PACKAGE / 'share' / PACKAGE / 'maps' / 'se2_circle_map.yaml'}" in text, text


def test_ament_index_of_the_dev_venv_finds_the_package() -> None:
    # `make test` links the package's share/ tree into the venv and points
    # AMENT_PREFIX_PATH at it; launch files and nodes look themselves up this way.
    ament = pytest.importorskip('ament_index_python.packages',
                                reason='ament_index_python (a ROS wheel) is not installed')
    if not os.environ.get('AMENT_PREFIX_PATH'):
        pytest.skip('AMENT_PREFIX_PATH is not set (run through `make test`)')
    share = Path(ament.get_package_share_directory(PACKAGE))
    assert (share / 'package.xml').read_bytes() == (REPO / 'package.xml').read_bytes()


# (b) lie_estimation needs numpy only -----------------------------------------------

def _numpy_only_path(tmp_path: Path) -> Path:
    """A directory holding only numpy (and its bundled shared libraries)."""
    import numpy

    numpy_dir = Path(numpy.__file__).resolve().parent
    only = tmp_path / 'numpy_only'
    only.mkdir()
    for sibling in numpy_dir.parent.iterdir():
        # numpy.libs carries the OpenBLAS that the extension modules link to.
        if sibling.name == 'numpy' or sibling.name.startswith('numpy.libs'):
            (only / sibling.name).symlink_to(sibling, target_is_directory=True)
    return only


# The Lie groups and the modules `import lie_estimation` loads must need numpy alone; the tool modules (bag I/O,
# plots, the CLI, ...) may import their own dependencies, but only when they themselves are imported.
_IMPORT_ALL = """
import json, sys
import lie_estimation
from lie_estimation import SO2, SE2, SO3, SE3, Rn, Bundle, covariance, jacobians
X = SE3.exp([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) @ SE3.random(0, (3,))
assert covariance.to_ros_covariance(X, [__import__('numpy').eye(6)] * 3).shape == (3, 6, 6)
print(json.dumps({'file': lie_estimation.__file__, 'modules': sorted(sys.modules)}))
"""


def _run_import_all(args: list[str], prelude: str, cwd: Path) -> dict:
    run = subprocess.run([sys.executable, *args, '-c', prelude + _IMPORT_ALL], cwd=cwd,
                         capture_output=True, text=True, timeout=120,
                         stdin=subprocess.DEVNULL)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert Path(report['file']).resolve().is_relative_to(REPO / 'lie_estimation'), report['file']
    return report


def test_lie_estimation_imports_with_numpy_alone(tmp_path: Path) -> None:
    only = _numpy_only_path(tmp_path)
    # -I -S: no site-packages, no .pth hooks, no user site, no PYTHONPATH; the
    # only third-party code reachable is numpy and the repository itself, so
    # any hard import of another distribution fails here.
    prelude = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(REPO)!r}, {str(only)!r}]
        try:
            import yaml
        except ImportError:
            pass
        else:
            raise SystemExit('sandbox leak: yaml is importable')
    """)
    _run_import_all(['-I', '-S'], prelude, tmp_path)


def test_lie_estimation_import_loads_no_optional_dependency() -> None:
    # With the whole environment importable, a guarded `try: import scipy` (or
    # rclpy, yaml, ...) at import time would go unnoticed in the sandbox above;
    # here it shows up in sys.modules. Runs from the repo so that the working
    # tree, not some installed copy, is what gets imported.
    report = _run_import_all([], 'import sys; sys.path.insert(0, ".")\n', REPO)
    loaded = {name.split('.')[0] for name in report['modules']}
    assert not loaded & set(FORBIDDEN_IN_LIBRARY), sorted(loaded & set(FORBIDDEN_IN_LIBRARY))


# (c) metadata agrees --------------------------------------------------------------

def test_package_xml_is_format3_ament_python_and_matches_setup_version() -> None:
    root = _package_xml()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == PACKAGE
    assert root.findtext('license') == 'Apache-2.0'
    assert root.findtext('export/build_type') == 'ament_python'

    result = subprocess.run([sys.executable, 'setup.py', '--version'], cwd=REPO,
                            capture_output=True, text=True, timeout=120,
                            stdin=subprocess.DEVNULL)
    assert result.returncode == 0, result.stderr
    setup_version = result.stdout.strip().splitlines()[-1]
    assert root.findtext('version') == setup_version
    assert re.fullmatch(r'\d+\.\d+\.\d+', setup_version), setup_version


# What the installed code imports -> the rosdep key that provides it (checked against rosdistro's
# rosdep/python.yaml and jazzy/distribution.yaml: tf2_ros the Python module is package tf2_ros_py in Jazzy, rosbags
# is the pip key python3-rosbags-pip). ROS interface packages (*_msgs, *_srvs, ...) are their own keys.
ROSDEP_KEYS = {
    'rclpy': 'rclpy',
    'tf2_ros': 'tf2_ros_py',
    'launch': 'launch',
    'launch_ros': 'launch_ros',
    'ament_index_python': 'ament_index_python',
    'numpy': 'python3-numpy',
    'yaml': 'python3-yaml',
    'scipy': 'python3-scipy',
    'matplotlib': 'python3-matplotlib',
    'rosbags': 'python3-rosbags-pip',
    # mcap has no key of its own: the pip key mcap-ros2-support installs it, and mcap requires lz4 and zstandard
    'mcap': 'mcap-ros2-support',
    'lz4': 'mcap-ros2-support',
    'zstandard': 'mcap-ros2-support',
}
# Imported by installed code (on first use only) but without a key in rosdistro's rosdep/python.yaml (README says
# how to get them).
NO_ROSDEP_KEY = {
    'qdldl': 'optional: the smoother falls back to scipy SuperLU without it',
    'mpmath': 'localisation simulate (machine-independent sin/cos/exp); pip install mpmath',
    'fsspec': 'optional: remote (s3://, gs://, ...) bags in localisation evaluate',
    'dask': 'optional: localisation evaluate --scheduler (pip install localisation[cluster])',
}
OWN = {'lie_estimation', 'localisation'}


def _installed_sources() -> list[Path]:
    """Every Python file setup.py installs: the two packages, the launch files and the ROS executable."""
    return sorted([*(REPO / 'lie_estimation').rglob('*.py'), *(REPO / 'nodes').rglob('*.py'),
                   *(REPO / 'launch').glob('*.py'), REPO / 'scripts' / 'node'])


def _imported_modules(sources: list[Path]) -> dict[str, set[str]]:
    """Top-level name of every absolute import -> the files importing it (stdlib and own packages left out)."""
    found: dict[str, set[str]] = {}
    for source in sources:
        tree = ast.parse(source.read_text(), filename=str(source))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom)
                     and node.module and node.level == 0 else [])
            for name in names:
                top = name.split('.')[0]
                if top not in sys.stdlib_module_names and top not in OWN and top != '__future__':
                    where = source.relative_to(REPO) if source.is_relative_to(REPO) else source
                    found.setdefault(top, set()).add(Path(where).as_posix())
    return found


def _rosdep_key(module: str) -> str | None:
    if module in ROSDEP_KEYS:
        return ROSDEP_KEYS[module]
    if module.endswith(('_msgs', '_srvs', '_interfaces')):
        return module
    return None


def test_every_module_the_installed_code_imports_has_its_rosdep_key_declared() -> None:
    # `rosdep install` reads package.xml only: a module imported by nodes/, launch/ or the library without its
    # key is missing from a real ROS deployment.
    root = _package_xml()
    declared = {e.text for e in root.findall('exec_depend')} | {e.text for e in root.findall('depend')}
    imported = _imported_modules(_installed_sources())
    assert {'rclpy', 'launch', 'launch_ros', 'ament_index_python', 'tf2_ros', 'rosbags'} <= set(imported)
    unknown = {m: sorted(f) for m, f in imported.items() if _rosdep_key(m) is None and m not in NO_ROSDEP_KEY}
    assert not unknown, f'no rosdep key known for {unknown}: add it to ROSDEP_KEYS (and package.xml)'
    missing = {_rosdep_key(m): sorted(f) for m, f in imported.items()
               if m not in NO_ROSDEP_KEY and _rosdep_key(m) not in declared}
    assert not missing, f'imported but not an exec_depend of package.xml: {missing}'
    # tf2_ros (C++) does not bring the Python module in Jazzy
    assert 'tf2_ros' not in declared


def test_the_import_scan_sees_launch_files_and_maps_modules_to_keys(tmp_path: Path) -> None:
    # the scanner itself: imports in a launch file and in a function body are found, stdlib ones are not
    src = tmp_path / 'x.launch.py'
    src.write_text('import os\nfrom launch_ros.actions import Node\n'
                   'def f():\n    import tf2_ros\n    from geometry_msgs.msg import Pose\n')
    assert {m: _rosdep_key(m) for m in _imported_modules([src])} == {
        'launch_ros': 'launch_ros', 'tf2_ros': 'tf2_ros_py', 'geometry_msgs': 'geometry_msgs'}


# Requirement pins agree with the lock -----------------------------------------------

def _canonical(name: str) -> str:
    return re.sub(r'[-_.]+', '-', name).lower()


def _pins(path: Path) -> dict[str, str]:
    pins: dict[str, str] = {}
    for raw in path.read_text().splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r'([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;,]+)', line)
        assert match, f'{path.name}: not an exact pin: {raw!r}'
        name = _canonical(match.group(1))
        assert name not in pins, f'{path.name}: {name} listed twice'
        pins[name] = match.group(2)
    return pins


def test_lock_pins_every_direct_requirement_at_the_same_version() -> None:
    # Catches a requirement file edited without `make lock`.
    lock = _pins(REQUIREMENTS / 'lock.txt')
    for source in ('runtime.txt', 'test.txt', 'cluster.txt', 'bench.txt', 'dev.txt'):
        for name, version in _pins(REQUIREMENTS / source).items():
            assert lock.get(name) == version, f'{source}: {name}=={version}, lock has {lock.get(name)}'


def test_ros_wheels_are_jazzy_not_kilted() -> None:
    lock = _pins(REQUIREMENTS / 'lock.txt')
    # Jazzy's release lines; Kilted ships rclpy 9.x and interfaces 2.3.x.
    assert lock['ros-rclpy'].startswith('7.1.')
    for interfaces in ('ros-builtin-interfaces', 'ros-rcl-interfaces', 'ros-lifecycle-msgs',
                       'ros-rosgraph-msgs'):
        assert lock[interfaces].startswith('2.0.'), (interfaces, lock[interfaces])
    for common in ('ros-geometry-msgs', 'ros-nav-msgs', 'ros-sensor-msgs', 'ros-std-msgs',
                   'ros-std-srvs', 'ros-visualization-msgs', 'ros-diagnostic-msgs'):
        assert lock[common].startswith('5.3.'), (common, lock[common])


def test_setup_py_runtime_requirements_are_numpy_and_yaml_only() -> None:
    # The library must stay installable without ROS: install_requires is parsed
    # statically so this also holds when setup.py's imports are unavailable.
    tree = ast.parse((REPO / 'setup.py').read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
             and getattr(n.func, 'id', None) == 'setup']
    assert len(calls) == 1
    keywords = {k.arg: k.value for k in calls[0].keywords}
    requires = {_canonical(re.split(r'[<>=!~ ;\[]', r)[0])
                for r in ast.literal_eval(keywords['install_requires'])}
    assert requires == {'numpy', 'pyyaml'}


# (d) the launch file, against stand-ins of launch / launch_ros -----------------------------------------------------
# launch and launch_ros have no wheels here. The stand-ins record what the launch file builds; the constructor
# keywords used were checked against the Jazzy sources (ros2/launch and ros2/launch_ros, branch jazzy): Node
# (ros_arguments), LifecycleNode (name and namespace required), OnStateTransition(target_lifecycle_node,
# goal_state, entities), ChangeState(lifecycle_node_matcher, transition_id), OpaqueFunction(function), and
# LaunchContext.launch_configurations (a dict).

class _Recorded:
    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


def _load_launch_file(monkeypatch: pytest.MonkeyPatch, share: Path):
    import types

    def module(name: str, **attrs) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)
        return m

    classes = {n: type(n, (_Recorded,), {}) for n in (
        'DeclareLaunchArgument', 'EmitEvent', 'LogInfo', 'OpaqueFunction', 'RegisterEventHandler', 'Node',
        'OnStateTransition', 'ChangeState')}
    classes['LifecycleNode'] = type('LifecycleNode', (classes['Node'],), {})
    module('launch', LaunchDescription=lambda entities: list(entities))
    module('launch.actions', **{n: classes[n] for n in (
        'DeclareLaunchArgument', 'EmitEvent', 'LogInfo', 'OpaqueFunction', 'RegisterEventHandler')})
    module('launch.events', matches_action=lambda action: ('matches', action))
    module('launch_ros')
    module('launch_ros.actions', Node=classes['Node'], LifecycleNode=classes['LifecycleNode'])
    module('launch_ros.event_handlers', OnStateTransition=classes['OnStateTransition'])
    module('launch_ros.events')
    module('launch_ros.events.lifecycle', ChangeState=classes['ChangeState'])
    module('ament_index_python')
    module('ament_index_python.packages', get_package_share_directory=lambda pkg: str(share))
    spec = importlib.util.spec_from_file_location('localisation_launch', REPO / 'launch' / 'localisation.launch.py')
    launch_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_module)
    return launch_module, classes


def test_launch_file_arguments_and_the_node_it_starts(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    pytest.importorskip('yaml')
    Transition = pytest.importorskip('lifecycle_msgs.msg', reason='lifecycle_msgs (a ROS wheel)').Transition
    launch, cls = _load_launch_file(monkeypatch, tmp_path / 'share')
    entities = launch.generate_launch_description()
    declared = {e.args[0]: e.kwargs['default_value'] for e in entities if isinstance(e, cls['DeclareLaunchArgument'])}
    assert declared == {'params_file': str(tmp_path / 'share' / 'config' / 'localisation.yaml'), 'namespace': '',
                        'log_level': 'info', 'use_sim_time': '', 'lifecycle': '', 'autostart': 'true'}
    opaque = entities[-1]
    assert isinstance(opaque, cls['OpaqueFunction'])

    def run(params_file: Path = REPO / 'config' / 'localisation.yaml', **given: str) -> list:
        configurations = dict(declared, params_file=str(params_file), **given)
        return opaque.kwargs['function'](type('Context', (), {'launch_configurations': configurations})())

    # defaults: a plain node, the parameter file alone (its use_sim_time holds), no namespace, log level info
    (node,) = run()
    assert type(node) is cls['Node']
    assert node.kwargs['parameters'] == [str(REPO / 'config' / 'localisation.yaml')]
    assert node.kwargs['namespace'] == '' and node.kwargs['name'] == 'localisation'
    assert node.kwargs['ros_arguments'] == ['--log-level', 'info']
    assert node.kwargs['package'] == 'localisation' and node.kwargs['executable'] == 'node'
    # given arguments are passed on
    (node,) = run(use_sim_time='true', namespace='robot1', log_level='DEBUG')
    assert node.kwargs['parameters'][1:] == [{'use_sim_time': True}]
    assert node.kwargs['namespace'] == 'robot1' and node.kwargs['ros_arguments'] == ['--log-level', 'debug']
    (node,) = run(use_sim_time='false')
    assert node.kwargs['parameters'][1:] == [{'use_sim_time': False}]
    with pytest.raises(ValueError, match='log_level'):
        run(log_level='loud')
    with pytest.raises(ValueError, match='use_sim_time'):
        run(use_sim_time='maybe')

    # lifecycle: a LifecycleNode, configured on start and activated once inactive
    def check_autostart(entities: list, node_params_extra: list) -> None:
        handler, node, configure = entities
        assert type(node) is cls['LifecycleNode'] and node.kwargs['parameters'][1:] == node_params_extra
        assert isinstance(configure, cls['EmitEvent'])
        event = configure.kwargs['event']
        assert event.kwargs == {'lifecycle_node_matcher': ('matches', node),
                                'transition_id': Transition.TRANSITION_CONFIGURE}
        on = handler.args[0]
        assert isinstance(on, cls['OnStateTransition'])
        assert on.kwargs['target_lifecycle_node'] is node and on.kwargs['goal_state'] == 'inactive'
        activate = [e for e in on.kwargs['entities'] if isinstance(e, cls['EmitEvent'])]
        assert [a.kwargs['event'].kwargs['transition_id'] for a in activate] == [Transition.TRANSITION_ACTIVATE]

    check_autostart(run(lifecycle='true'), [{'lifecycle': True}])
    # the parameter file's own `lifecycle: true` is honoured when the argument is not given
    managed = tmp_path / 'managed.yaml'
    managed.write_text('localisation:\n  ros__parameters:\n    lifecycle: true\n')
    check_autostart(run(managed), [])
    (node,) = run(managed, autostart='false')
    assert type(node) is cls['LifecycleNode']
    (node,) = run(managed, lifecycle='false')
    assert type(node) is cls['Node'] and node.kwargs['parameters'][1:] == [{'lifecycle': False}]


# (e) map paths as a ROS user writes them ---------------------------------------------------------------------------

def _prefix_with_package(root: Path, package: str, files: dict[str, str]) -> Path:
    """An ament prefix holding ``package`` (marker file and share/ files), as a colcon install has."""
    (root / 'share/ament_index/resource_index/packages').mkdir(parents=True, exist_ok=True)
    (root / 'share/ament_index/resource_index/packages' / package).write_text('')
    for rel, text in files.items():
        path = root / 'share' / package / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_map_paths_resolve_package_urls_then_cwd_then_the_share_directory(monkeypatch: pytest.MonkeyPatch,
                                                                           tmp_path: Path) -> None:
    pytest.importorskip('ament_index_python', reason='ament_index_python (a ROS wheel) is not installed')
    from localisation.paths import PackagePathError, resolve_file
    prefix = _prefix_with_package(tmp_path / 'install', 'localisation', {'maps/m.yaml': 'installed'})
    other = _prefix_with_package(tmp_path / 'other', 'my_robot', {'maps/site.yaml': 'robot'})
    monkeypatch.setenv('AMENT_PREFIX_PATH', os.pathsep.join([str(prefix), str(other)]))
    cwd = tmp_path / 'cwd'
    (cwd / 'maps').mkdir(parents=True)
    monkeypatch.chdir(cwd)
    share = prefix / 'share' / 'localisation'
    assert resolve_file('package://localisation/maps/m.yaml') == share / 'maps' / 'm.yaml'
    assert resolve_file('package://my_robot/maps/site.yaml') == other / 'share' / 'my_robot' / 'maps' / 'site.yaml'
    # relative: the share directory when the working directory has no such file ...
    assert resolve_file('maps/m.yaml') == share / 'maps' / 'm.yaml'
    # ... and the working directory first when it has one
    (cwd / 'maps' / 'm.yaml').write_text('local')
    assert resolve_file('maps/m.yaml').read_text() == 'local'
    assert resolve_file(str(share / 'maps' / 'm.yaml')) == share / 'maps' / 'm.yaml'
    for value, words in (('package://nobody/m.yaml', ["package 'nobody' not found", 'AMENT_PREFIX_PATH']),
                         ('package://localisation/maps/none.yaml', ['no such file', str(share)]),
                         ('package://localisation', ['package://<package>/<path>']),
                         ('maps/none.yaml', ['no such file', str(cwd), str(share)]),
                         (str(tmp_path / 'none.yaml'), ['no such file'])):
        with pytest.raises(PackagePathError) as err:
            resolve_file(value)
        assert all(w in str(err.value) for w in words), (value, str(err.value))
