<?xml version="1.0"?>
<!--
  lineslam: EKF-SLAM with a line map, on a recorded bag or on lineslam's simulated world.

    roslaunch lineslam_ros ekf_slam.launch                       # dataset3 (synthetic), rviz
    roslaunch lineslam_ros ekf_slam.launch dataset2:=true frequency:=2.0
    roslaunch lineslam_ros ekf_slam.launch pause:=true           # step the bag with 's'
    roslaunch lineslam_ros ekf_slam.launch simulator:=true       # drive with the keyboard
    roslaunch lineslam_ros ekf_slam.launch bagfile:=false        # a live robot: /odom, /scan

  The lab's arguments, with the lab's defaults: rviz, bagfile, frequency (rosbag play rate),
  pause, simulator, dataset1/2/3. More than one dataset set to true: the lowest number wins.
  See docs/ros.md for where the bags come from.
-->
<launch>
  <!-- The lab's arguments -->
  <arg name="rviz" default="true" doc="start rviz with lineslam.rviz"/>
  <arg name="bagfile" default="true" doc="play a recorded bag (ignored when simulator is true)"/>
  <arg name="frequency" default="1.0" doc="rosbag play rate (1.0: real time)"/>
  <arg name="pause" default="false" doc="start rosbag play paused; space toggles, s steps"/>
  <arg name="simulator" default="false" doc="lineslam's simulated world instead of a bag"/>
  <arg name="dataset1" default="false" doc="real bag with a reference: Intel Research Lab"/>
  <arg name="dataset2" default="false" doc="real bag without a reference: Mines ParisTech exp1"/>
  <arg name="dataset3" default="true" doc="synthetic bag with ground truth (lineslam export-bag)"/>

  <!-- Where the bags are -->
  <arg name="data_dir" default="$(eval optenv('LINESLAM_DATA', find('lineslam_ros') + '/../../../../../../shared/data'))"
       doc="the shared real-data folder (default: $LINESLAM_DATA, else ../shared/data next to the checkout)"/>
  <arg name="cache_dir" default="$(eval optenv('LINESLAM_CACHE', env('HOME') + '/.cache/lineslam'))"
       doc="where the converted and exported bags are (default: $LINESLAM_CACHE or ~/.cache/lineslam)"/>
  <arg name="dataset1_bag" default="$(arg cache_dir)/intel.bag"/>
  <arg name="dataset2_bag" default="$(arg data_dir)/mines/exp1.bag"/>
  <arg name="dataset3_bag" default="$(arg cache_dir)/sim.bag"/>
  <arg name="bag" default="" doc="any other bag: overrides the dataset choice"/>
  <arg name="play_delay" default="3.0" doc="seconds rosbag play waits for the node to start"/>
  <arg name="play_args" default="" doc="more rosbag play options, e.g. '--duration 30'"/>
  <arg name="play_prefix" default="" doc="e.g. 'xterm -e' to give rosbag play a keyboard"/>

  <!-- The node -->
  <arg name="config" default="" doc="a lineslam YAML config (empty: the defaults)"/>
  <arg name="profile" default="$(eval 'sim' if (arg('simulator') or (arg('dataset3') and not arg('dataset1') and not arg('dataset2') and not arg('bag'))) else 'rosbag')"
       doc="config defaults: sim (lineslam's simulated world) or rosbag (a real robot)"/>
  <arg name="odom_topic" default="/odom"/>
  <arg name="scan_topic" default="/scan"/>
  <arg name="base_frame" default="base_link"/>
  <arg name="node_prefix" default="" doc="launch-prefix of the node, e.g. 'nice'"/>

  <!-- The simulator -->
  <arg name="sim_rate" default="10.0" doc="simulator steps per second"/>
  <arg name="sim_seed" default="0"/>
  <arg name="autodrive" default="false" doc="simulator drives its built-in route when /cmd_vel is silent"/>
  <arg name="teleop" default="true" doc="keyboard teleop with the simulator"/>
  <arg name="teleop_prefix" default="" doc="e.g. 'xterm -e' when roslaunch has no terminal"/>

  <arg name="_play" value="$(eval arg('bagfile') and not arg('simulator'))"/>
  <arg name="_bag" value="$(eval arg('bag') if arg('bag') else (arg('dataset1_bag') if arg('dataset1') else (arg('dataset2_bag') if arg('dataset2') else arg('dataset3_bag'))))"/>
  <arg name="_pause" value="$(eval '--pause' if arg('pause') else '')"/>

  <!-- Bag time drives every node while a bag plays (rosbag play -\-clock). -->
  <param name="/use_sim_time" value="$(arg _play)"/>

  <node pkg="lineslam_ros" type="lineslam_node" name="lineslam" output="screen"
        required="true" launch-prefix="$(arg node_prefix)">
    <param name="odom_topic" value="$(arg odom_topic)"/>
    <param name="scan_topic" value="$(arg scan_topic)"/>
    <param name="base_frame" value="$(arg base_frame)"/>
    <param name="config" value="$(arg config)"/>
    <param name="profile" value="$(arg profile)"/>
  </node>

  <group if="$(arg _play)">
    <node pkg="rosbag" type="play" name="player" output="screen" required="false"
          launch-prefix="$(arg play_prefix)"
          args="--clock -d $(arg play_delay) -r $(arg frequency) $(arg _pause) $(arg play_args) $(arg _bag)"/>
  </group>

  <group if="$(arg simulator)">
    <node pkg="lineslam_ros" type="lineslam_sim" name="simulator" output="screen" required="true">
      <param name="rate" value="$(arg sim_rate)"/>
      <param name="seed" value="$(arg sim_seed)"/>
      <param name="autodrive" value="$(arg autodrive)"/>
    </node>
    <node if="$(arg teleop)" pkg="lineslam_ros" type="lineslam_teleop" name="teleop"
          output="screen" launch-prefix="$(arg teleop_prefix)"/>
  </group>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz"
        args="-d $(find lineslam_ros)/rviz/lineslam.rviz"/>
</launch>
