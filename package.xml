<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>drift_observer</name>
  <version>0.3.0</version>
  <description>
    Steady-state Kalman drift observer fusing a fast, drifting NOx model with a slow,
    delayed, accurate NOx sensor (Guardiola et al., RIAI 2015), with exact closed-form gain.
  </description>
  <maintainer email="drift-observer@example.org">drift_observer developers</maintainer>
  <license>Apache-2.0</license>

  <!-- The node (drift_observer_node, drift-observer node/param/play) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>

  <!-- The launch files in share/drift_observer/launch (.py and .xml) and `ros2 launch` -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>launch_xml</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Every command: the estimator, parameters, params files -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Bags (replay, synth, play, identify, tune, plot): rosbags has the pip key
       python3-rosbags-pip (ros/rosdistro#37795). The MCAP reader `mcap` has no rosdep key
       (not in rosdistro's python.yaml, no Debian/Ubuntu package): install it with pip,
       `pip install 'mcap>=1.1,<2'` (setup.py's install_requires has it). -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- MCAP chunk compression (zstd, lz4) -->
  <exec_depend>python3-zstandard</exec_depend>
  <exec_depend>python3-lz4</exec_depend>
  <!-- progress bars of long work (fleet, replay) -->
  <exec_depend>python3-tqdm</exec_depend>
  <!-- `drift-observer convert/export` of MDF4/MDF3 recordings: `asammdf` has no rosdep key
       (not in rosdistro's python.yaml, no Debian/Ubuntu package): it is the optional pip
       extra `pip install 'drift_observer[mdf]'`, i.e. `pip install 'asammdf>=8,<9'`. -->
  <!-- `drift-observer fleet` runs on Dask: `dask` and `distributed` are the optional extra
       `pip install 'drift_observer[fleet]'`, i.e. `pip install 'dask[distributed]>=2024.1'`
       (`distributed` comes with it, as `pip install 'distributed>=2024.1'` would give it),
       installed the same way on every worker of the cluster; not an exec_depend, as the node and the other tools never import them. -->
  <!-- `drift-observer plot` -->
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
