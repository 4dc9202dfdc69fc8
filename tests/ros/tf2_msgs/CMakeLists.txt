# tf2_msgs' TFMessage (/tf, /tf_static), the part of ros2/geometry2 the node reads, built
# for the rclpy tests: tf2_msgs has no PyPI wheel. A robot's stack has the real package;
# this one is never installed there.
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
