<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.42.0</version>
  <description>
    Stand-in for upstream tf2_msgs (TFMessage only, same definition, so wire-compatible), built by genie4d's
    make setup only when no tf2_msgs is importable (the PyPI wheels of ROS 2 do not package it).
  </description>
  <maintainer email="dev@genie4d.invalid">genie4d developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
