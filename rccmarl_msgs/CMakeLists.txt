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

# The Python helpers of the nodes (wire contract, signing, node lifecycle) are the package
# rccmarl_common (ament_python); this package holds the interfaces only.

if(BUILD_TESTING)
  # `colcon test` runs this package's tests with ctest: the suite's message tests (the one copy,
  # which `make test` runs too), from the repository root so that its pytest.ini applies.
  find_package(ament_cmake_pytest REQUIRED)
  ament_add_pytest_test(messages "${CMAKE_CURRENT_SOURCE_DIR}/../tests/workspace/test_messages.py"
    WORKING_DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}/.."
    TIMEOUT 300)
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
