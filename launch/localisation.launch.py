"""Launch the localisation node with the package's parameter file (real ROS 2 installs; launch_ros is needed).

    ros2 launch localisation localisation.launch.py
    ros2 launch localisation localisation.launch.py params_file:=/path/to/my.yaml use_sim_time:=true
    ros2 launch localisation localisation.launch.py namespace:=robot1 log_level:=debug
    ros2 launch localisation localisation.launch.py lifecycle:=true             # configured and activated here
    ros2 launch localisation localisation.launch.py lifecycle:=true autostart:=false  # left unconfigured

Arguments (docs/node.md):

* ``params_file``: default share/localisation/config/localisation.yaml, whose map is the installed example map
  (``package://localisation/maps/se2_circle_map.yaml``), so the default launch starts the node as installed.
* ``namespace``: pushes the node (and its ``~/`` topics) into a namespace; empty by default.
* ``log_level``: the node's ``--log-level`` (debug, info, warn, error, fatal); default info.
* ``use_sim_time``: empty by default, and then NOT passed, so the parameter file's ``use_sim_time`` holds; ``true``
  or ``false`` overrides it.
* ``lifecycle``: empty by default: the parameter file's ``lifecycle`` decides; ``true``/``false`` overrides it.
  For a managed node the launch file starts a ``launch_ros`` LifecycleNode and, with ``autostart`` (default
  true), requests configure on start and activate once the node reaches ``inactive`` (the launch_ros lifecycle
  events, as Nav2's lifecycle manager would do); ``autostart:=false`` leaves it unconfigured for your own manager.
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, LogInfo, OpaqueFunction, RegisterEventHandler
from launch.events import matches_action
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

NODE_NAME = 'localisation'
TRUE, FALSE = ('true', '1', 'yes', 'on'), ('false', '0', 'no', 'off')
LOG_LEVELS = ('debug', 'info', 'warn', 'error', 'fatal')


def _flag(name: str, text: str) -> bool:
    value = text.strip().lower()
    if value in TRUE:
        return True
    if value in FALSE:
        return False
    raise ValueError(f'launch argument {name}:={text!r}: expected true or false')


def _params_file_says(params_file: str, key: str):
    """The value ``key`` has in the parameter file for this node (``localisation``, ``/ns/localisation`` or
    ``/**``), or None."""
    try:
        with open(params_file, encoding='utf-8') as f:
            data = yaml.safe_load(f) or {}
    except (OSError, yaml.YAMLError):
        return None  # the node itself reports a bad parameter file
    found = None
    for node, section in data.items() if isinstance(data, dict) else ():
        params = section.get('ros__parameters') if isinstance(section, dict) else None
        if not isinstance(params, dict) or key not in params:
            continue
        name = str(node)
        if name == '/**' and found is None:
            found = params[key]
        elif name.lstrip('/').split('/')[-1] == NODE_NAME:
            found = params[key]
    return found


def _node_actions(context, *args, **kwargs):
    cfg = context.launch_configurations
    params_file = cfg['params_file']
    log_level = cfg.get('log_level', 'info').strip().lower()
    if log_level not in LOG_LEVELS:
        raise ValueError(f'launch argument log_level:={log_level!r}: expected one of {", ".join(LOG_LEVELS)}')
    overrides = {}
    # only when given: a default here would override the parameter file's own value
    if cfg.get('use_sim_time', '').strip():
        overrides['use_sim_time'] = _flag('use_sim_time', cfg['use_sim_time'])
    lifecycle_arg = cfg.get('lifecycle', '').strip()
    if lifecycle_arg:
        lifecycle = _flag('lifecycle', lifecycle_arg)
        overrides['lifecycle'] = lifecycle
    else:
        lifecycle = _params_file_says(params_file, 'lifecycle') is True
    common = dict(
        package='localisation',
        executable='node',
        name=NODE_NAME,
        namespace=cfg.get('namespace', ''),
        output='screen',
        parameters=[params_file] + ([overrides] if overrides else []),
        ros_arguments=['--log-level', log_level],
    )
    if not lifecycle:
        return [Node(**common)]
    node = LifecycleNode(**common)
    if not _flag('autostart', cfg.get('autostart', 'true')):
        return [node]
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=node, goal_state='inactive',
        entities=[
            LogInfo(msg='localisation configured: activating'),
            EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node),
                                        transition_id=Transition.TRANSITION_ACTIVATE)),
        ]))
    configure = EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node),
                                            transition_id=Transition.TRANSITION_CONFIGURE))
    # the handler first, so that it is in place when the node reaches inactive
    return [activate, node, configure]


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory('localisation'), 'config', 'localisation.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter file of the localisation node'),
        DeclareLaunchArgument('namespace', default_value='', description='namespace of the node'),
        DeclareLaunchArgument('log_level', default_value='info', description='log level: ' + ', '.join(LOG_LEVELS)),
        DeclareLaunchArgument('use_sim_time', default_value='',
                              description='true/false: take the time from /clock; empty: as the parameter file says'),
        DeclareLaunchArgument('lifecycle', default_value='',
                              description='true/false: run as a managed node; empty: as the parameter file says'),
        DeclareLaunchArgument('autostart', default_value='true',
                              description='managed node: configure and activate it on start'),
        OpaqueFunction(function=_node_actions),
    ])
