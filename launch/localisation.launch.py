"""Launch the localisation node with the package's parameter file (real ROS 2 installs; launch_ros is needed).

    ros2 launch localisation localisation.launch.py
    ros2 launch localisation localisation.launch.py params_file:=/path/to/my.yaml use_sim_time:=true

The default parameter file is share/localisation/config/localisation.yaml; its landmark_map_file is relative, so
either run from a directory that holds it or pass a parameter file with an absolute path (docs/node.md).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory('localisation'), 'config', 'localisation.yaml')
    params_file = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter file of the localisation node'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='take the time from /clock (bag replay, simulation)'),
        Node(
            package='localisation',
            executable='node',
            name='localisation',
            output='screen',
            parameters=[params_file, {'use_sim_time': ParameterValue(use_sim_time, value_type=bool)}],
        ),
    ])
