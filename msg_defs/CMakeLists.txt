cmake_minimum_required(VERSION 3.16)
project(genie4d_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ActionToken.msg"
  "msg/Keyframe.msg"
  "srv/SaveMap.srv"
  DEPENDENCIES std_msgs sensor_msgs geometry_msgs
)

# ROS 2 from PyPI wheels: see cmake/pypi_wheel_workaround.cmake (no-op on a real ROS install).
include(${CMAKE_CURRENT_LIST_DIR}/cmake/pypi_wheel_workaround.cmake)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
