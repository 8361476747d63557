"""Two benches side by side: one drift_observer per bench, in namespaces ``bench1`` and
``bench2`` (topics ``/bench1/nox/model`` ... ``/bench2/nox/drift``), each with its own
params file.

    ros2 launch drift_observer two_benches.launch.py \
        bench1_params:=/path/bench1.yaml bench2_params:=/path/bench2.yaml

Each bench is an include of ``drift_observer.launch.py`` in a scoped group that forwards
nothing but its own values; ``use_sim_time`` and ``log_level`` apply to both. Arguments this
file does not declare do not reach the nodes.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, GroupAction, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

PACKAGE = "drift_observer"
BENCHES = ("bench1", "bench2")


def generate_launch_description() -> LaunchDescription:
    """One params-file argument per bench, the shared arguments, and one include per bench."""
    share = FindPackageShare(PACKAGE)
    default_params = PathJoinSubstitution([share, "config", "drift_observer.yaml"])
    actions: list = [
        DeclareLaunchArgument(
            "use_sim_time", default_value="false", description="true: both run on /clock"
        ),
        DeclareLaunchArgument(
            "log_level", default_value="info", description="logger level of both nodes"
        ),
    ]
    for bench in BENCHES:
        actions.append(
            DeclareLaunchArgument(
                f"{bench}_params",
                default_value=default_params,
                description=f"params file of the {bench} node",
            )
        )
        # A scoped group that forwards nothing: the include sees exactly these values, so
        # neither another bench's arguments nor an argument this file does not declare
        # (node_name:=..., lifecycle:=... on the command line) reaches the nodes.
        include = IncludeLaunchDescription(
            PythonLaunchDescriptionSource(
                PathJoinSubstitution([share, "launch", "drift_observer.launch.py"])
            ),
            launch_arguments={
                "namespace": bench,
                "params_file": LaunchConfiguration("params_file"),
                "use_sim_time": LaunchConfiguration("use_sim_time"),
                "log_level": LaunchConfiguration("log_level"),
            }.items(),
        )
        actions.append(
            GroupAction(
                [include],
                scoped=True,
                forwarding=False,
                launch_configurations={
                    "params_file": LaunchConfiguration(f"{bench}_params"),
                    "use_sim_time": LaunchConfiguration("use_sim_time"),
                    "log_level": LaunchConfiguration("log_level"),
                },
            )
        )
    return LaunchDescription(actions)
