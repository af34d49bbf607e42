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
import xml.etree.ElementTree as ET
from pathlib import Path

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


def test_every_ros_package_the_nodes_import_is_declared() -> None:
    # A ROS interface package is one whose import path has .msg/.srv/.action or
    # whose name is one of the ROS client libraries; each must be an exec_depend,
    # or `rosdep install` leaves it out of a real ROS deployment.
    declared = {e.text for e in _package_xml().findall('exec_depend')}
    needed: set[str] = set()
    for source in (REPO / 'nodes').rglob('*.py'):
        tree = ast.parse(source.read_text(), filename=str(source))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom)
                     and node.module and node.level == 0 else [])
            for name in names:
                parts = name.split('.')
                if parts[0] in ('rclpy', 'ament_index_python', 'tf2_ros') or (
                        len(parts) > 1 and parts[1] in ('msg', 'srv', 'action')):
                    needed.add(parts[0])
    assert needed <= declared, sorted(needed - declared)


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
