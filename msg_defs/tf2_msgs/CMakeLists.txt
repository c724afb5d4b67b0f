cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

# Only TFMessage: the backend broadcasts /tf and the loop-closure node reads
# /tf_static. On a real ROS install the system's tf2_msgs is used instead.
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
