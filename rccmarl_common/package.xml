<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rccmarl_common</name>
  <version>0.1.0</version>
  <description>rccmarl: the wire contract (topic names, QoS, frame ids, image codec, statuses, the raw/command mapping), message signing, and the helpers shared by the nodes' ROS shells.</description>
  <maintainer email="rccmarl@example.invalid">rccmarl team</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rccmarl_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
