cmake_minimum_required(VERSION 3.16)
project(rccmarl_msgs)

find_package(ament_cmake REQUIRED)
find_package(ament_cmake_python REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/VehicleState.msg"
  "msg/VehicleControl.msg"
  "msg/EncodedFeatures.msg"
  "msg/StepInfo.msg"
  "msg/AttackReport.msg"
  "msg/TrafficState.msg"
  "srv/ResetEpisode.srv"
  "srv/ReloadCheckpoint.srv"
  DEPENDENCIES std_msgs
)

# rccmarl_ros: helpers shared by the nodes' ROS shells (parameters from configs, clean exit)
ament_python_install_package(rccmarl_ros)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
