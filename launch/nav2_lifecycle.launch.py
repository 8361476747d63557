"""The managed drift_observer under nav2's lifecycle manager (docs/node.md, "Under nav2's
lifecycle manager").

    ros2 launch drift_observer nav2_lifecycle.launch.py params_file:=/path/params.yaml

The node starts unconfigured (``--lifecycle``, ``autostart: false``: the manager drives it);
``nav2_lifecycle_manager`` with ``node_names: [drift_observer]`` and ``autostart: true``
configures and activates it, and on its shutdown deactivates, cleans up and shuts it down.
``bond_timeout: 0.0``: the node has no bond (bondpy is not on PyPI), and with a bond timeout
the manager would wait for a heartbeat that never comes and abort the bring-up.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "drift_observer"
EXECUTABLE = "drift_observer_node"
NODE_NAME = "drift_observer"


def generate_launch_description() -> LaunchDescription:
    """The node (unconfigured) and the lifecycle manager that brings it up."""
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
                "use_sim_time",
                default_value="false",
                description="true: the node and the manager run on /clock",
            ),
            Node(
                package=PACKAGE,
                executable=EXECUTABLE,
                name=NODE_NAME,
                arguments=["--lifecycle"],
                parameters=[
                    LaunchConfiguration("params_file"),
                    {"use_sim_time": LaunchConfiguration("use_sim_time"), "autostart": False},
                ],
                output="screen",
            ),
            Node(
                package="nav2_lifecycle_manager",
                executable="lifecycle_manager",
                name="lifecycle_manager_drift_observer",
                parameters=[
                    {
                        "use_sim_time": LaunchConfiguration("use_sim_time"),
                        "node_names": [NODE_NAME],
                        "autostart": True,
                        "bond_timeout": 0.0,
                    }
                ],
                output="screen",
            ),
        ]
    )
