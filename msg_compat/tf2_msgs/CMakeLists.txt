cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

# Upstream definition of tf2_msgs/msg/TFMessage (ros2/geometry2), so the type and its hash match a real install.
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

include(${CMAKE_CURRENT_LIST_DIR}/../../msg_defs/cmake/pypi_wheel_workaround.cmake)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
