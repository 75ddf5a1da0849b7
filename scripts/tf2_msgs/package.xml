<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- Only for a venv of ros-jazzy-* PyPI wheels, which has no tf2 packages: the subset
       msg/TFMessage.msg of ros2/geometry2 (branch jazzy) tf2_msgs, under the same package
       and type name, so the type hash is the real one (wire-compatible with a cell's tf2).
       scripts/build_tf2_msgs.sh builds it into .venv. Never build it on a ROS 2 install:
       ros-jazzy-tf2-msgs is the real package, and this subset would shadow it. -->
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>tf2_msgs (TFMessage only), for /tf_static from a PyPI-wheel venv</description>
  <maintainer email="alejandro@openrobotics.org">Alejandro Hernandez Cordero</maintainer>
  <license>BSD</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
