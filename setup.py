"""Packaging for the ``localisation`` ROS 2 ament_python package.

Two Python packages are installed: ``lie_estimation`` (the ROS-free Lie group
library, importable with numpy alone) and ``localisation`` (the rclpy nodes,
whose sources live in ``nodes/``). The ROS wheels and tool dependencies are
not listed here: ``requirements/*.txt`` and ``requirements/lock.txt`` pin them,
so that ``pip install lie_estimation`` alone never drags in a ROS install.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'localisation'
# Keep equal to <version> in package.xml (test/test_packaging.py checks it).
VERSION = '0.1.0'

setup(
    name=PACKAGE,
    version=VERSION,
    description='On-manifold state estimation (Lie groups) for ROS 2 Jazzy',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=(
        find_packages(include=['lie_estimation', 'lie_estimation.*'])
        + [PACKAGE]
        + [f'{PACKAGE}.{sub}' for sub in find_packages('nodes')]
    ),
    package_dir={PACKAGE: 'nodes'},
    data_files=[
        # colcon/ament discover installed packages through this marker file.
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', sorted(glob('config/*.yaml'))),
        (f'share/{PACKAGE}/launch', sorted(glob('launch/*.py'))),
        # The bundled bags' landmark maps: config/localisation.yaml names package://localisation/maps/... so that
        # the installed node starts from its own parameter file in any working directory.
        (f'share/{PACKAGE}/maps', sorted(glob('bags/*_map.yaml'))),
        # `ros2 run localisation node` looks for lib/localisation/node (a plain file: see scripts/node).
        (f'lib/{PACKAGE}', ['scripts/node']),
    ],
    install_requires=['numpy', 'pyyaml'],
    # `localisation evaluate --scheduler` on a Dask cluster; the local process pool needs nothing extra.
    extras_require={'cluster': ['dask[distributed]']},
    entry_points={
        # One command with subcommands (simulate, replay, ...). No script is named `node`: on the pip platform
        # it would shadow Node.js; the ROS executable for `ros2 run localisation node` is added with the node.
        'console_scripts': ['localisation = lie_estimation.cli:main'],
    },
)
