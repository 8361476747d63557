<!--
  Start one drift_observer node (one bench); the same arguments and defaults as
  drift_observer.launch.py:
    ros2 launch drift_observer drift_observer.launch.xml namespace:=bench1 params_file:=/path/p.yaml
  use_sim_time is applied after the params file, so it wins over a value in the file.
  lifecycle:=true starts the managed node (drift_observer_node with the lifecycle flag); with autostart:=true
  (the default) it configures and activates itself (its autostart parameter: the XML format
  has no lifecycle event handlers), autostart:=false leaves it unconfigured.
  The params file goes to the node as its own ros argument, not as a param from: element,
  because launch_ros drops a param file that does not exist with a warning and the node would
  silently run on defaults. This way the node stops at once with one line naming it
  ("drift_observer_node: error: cannot read params file ..."), exit code 2. use_sim_time is
  still applied after it (launch_ros passes its param elements after the ros arguments).
-->
<launch>
  <arg name="params_file" default="$(find-pkg-share drift_observer)/config/drift_observer.yaml"
       description="ROS 2 params file (--params-file) of the node"/>
  <arg name="namespace" default=""
       description="namespace of the node and its relative topics (one per bench)"/>
  <arg name="node_name" default="drift_observer" description="name of the node"/>
  <arg name="use_sim_time" default="false"
       description="true: run on /clock (a bag played with a clock)"/>
  <arg name="log_level" default="info"
       description="logger level: debug, info, warn, error or fatal"/>
  <arg name="lifecycle" default="false"
       description="true: the managed (lifecycle) node, drift_observer_node --lifecycle"/>
  <arg name="autostart" default="true"
       description="with lifecycle:=true: configure and activate at start-up (false: start unconfigured)"/>

  <node pkg="drift_observer" exec="drift_observer_node" name="$(var node_name)"
        namespace="$(var namespace)" output="screen" emulate_tty="true"
        ros_args="--log-level $(var log_level) --params-file $(var params_file)"
        unless="$(var lifecycle)">
    <param name="use_sim_time" value="$(var use_sim_time)"/>
  </node>
  <node pkg="drift_observer" exec="drift_observer_node" name="$(var node_name)"
        namespace="$(var namespace)" output="screen" emulate_tty="true"
        ros_args="--log-level $(var log_level) --params-file $(var params_file)"
        args="--lifecycle" if="$(var lifecycle)">
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <param name="autostart" value="$(var autostart)"/>
  </node>
</launch>
