"""The rclpy layer of the ``localisation`` ROS 2 package.

This directory is installed as the Python package ``localisation``
(``package_dir={'localisation': 'nodes'}`` in ``setup.py``). It holds the ROS
nodes, which wrap the ROS-free ``lie_estimation`` library; only this layer may
import ``rclpy`` or ROS message types.
"""
