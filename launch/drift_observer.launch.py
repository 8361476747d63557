"""Start one drift_observer node (one bench).

    ros2 launch drift_observer drift_observer.launch.py \
        namespace:=bench1 params_file:=/path/to/params.yaml use_sim_time:=true log_level:=debug

Arguments (the same, with the same defaults, as ``drift_observer.launch.xml``):
``params_file`` (default: the installed ``share/drift_observer/config/drift_observer.yaml``),
``namespace`` (default: none), ``node_name`` (default ``drift_observer``), ``use_sim_time``
(default ``false``; applied after the params file, so it wins over a value in the file),
``log_level`` (default ``info``), ``lifecycle`` (default ``false``: the plain node; ``true``:
the managed node, ``drift_observer_node --lifecycle``) and ``autostart`` (default ``true``;
with ``lifecycle:=true`` the node configures and activates itself at start-up, its
``autostart`` parameter; ``false`` leaves it unconfigured for a lifecycle manager or ``ros2
lifecycle set``). The shipped params file is keyed ``/**`` so that it applies under any
namespace and node name; a file of your own keyed by the node name applies only to a node of
that fully qualified name (the node WARNs when no section of a file applies to it).

A ``params_file`` that does not exist or cannot be read stops the launch before the node
starts, with one line: ``[ERROR] [launch]: Caught exception in launch (see debug for
traceback): params_file ...``.
"""

import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "drift_observer"
EXECUTABLE = "drift_observer_node"


def check_params_file(context, *args, **kwargs):
    """Refuse a params_file that cannot be read (one line from launch, no node started)."""
    path = LaunchConfiguration("params_file").perform(context)
    if not os.path.isfile(path):
        why = "no such file" if not os.path.exists(path) else "not a regular file"
        raise RuntimeError(f"params_file {path}: {why}")
    if not os.access(path, os.R_OK):
        raise RuntimeError(f"params_file {path}: not readable")
    return []


def generate_launch_description() -> LaunchDescription:
    """The launch arguments and the node they configure."""
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params_file",
                default_value=PathJoinSubstitution(
                    [FindPackageShare(PACKAGE), "config", "drift_observer.yaml"]
                ),
                description="ROS 2 params file (--params-file) of the node",
            ),
            DeclareLaunchArgument(
                "namespace",
                default_value="",
                description="namespace of the node and its relative topics (one per bench)",
            ),
            DeclareLaunchArgument(
                "node_name", default_value=PACKAGE, description="name of the node"
            ),
            DeclareLaunchArgument(
                "use_sim_time",
                default_value="false",
                description="true: run on /clock (a bag played with a clock)",
            ),
            DeclareLaunchArgument(
                "log_level",
                default_value="info",
                description="logger level: debug, info, warn, error or fatal",
            ),
            DeclareLaunchArgument(
                "lifecycle",
                default_value="false",
                description="true: the managed (lifecycle) node, drift_observer_node --lifecycle",
            ),
            DeclareLaunchArgument(
                "autostart",
                default_value="true",
                description="with lifecycle:=true: configure and activate at start-up "
                "(false: start unconfigured)",
            ),
            OpaqueFunction(function=check_params_file),
            Node(
                package=PACKAGE,
                executable=EXECUTABLE,
                name=LaunchConfiguration("node_name"),
                namespace=LaunchConfiguration("namespace"),
                parameters=[
                    LaunchConfiguration("params_file"),
                    {"use_sim_time": LaunchConfiguration("use_sim_time")},
                ],
                ros_arguments=["--log-level", LaunchConfiguration("log_level")],
                output="screen",
                emulate_tty=True,
                condition=UnlessCondition(LaunchConfiguration("lifecycle")),
            ),
            Node(
                package=PACKAGE,
                executable=EXECUTABLE,
                name=LaunchConfiguration("node_name"),
                namespace=LaunchConfiguration("namespace"),
                arguments=["--lifecycle"],
                parameters=[
                    LaunchConfiguration("params_file"),
                    {
                        "use_sim_time": LaunchConfiguration("use_sim_time"),
                        "autostart": LaunchConfiguration("autostart"),
                    },
                ],
                ros_arguments=["--log-level", LaunchConfiguration("log_level")],
                output="screen",
                emulate_tty=True,
                condition=IfCondition(LaunchConfiguration("lifecycle")),
            ),
        ]
    )
