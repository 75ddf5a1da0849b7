<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>iabc_ros</name>
  <version>0.1.0</version>
  <description>
    IABC hand-eye and error-model calibration of a laser-line sensor (LDS) on a 3-axis
    Cartesian measuring cell: calibration and compensation nodes plus the offline `iabc`
    command line (rosbag2 in, calibration directory and compensated point clouds out).
  </description>
  <maintainer email="maintainers@iabc-ros.invalid">iabc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS message / client libraries (nodes/ only; the library and the CLI are ROS-free). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>

  <!-- Python libraries: rosdep keys (rosdistro rosdep/python.yaml). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-sklearn</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- optional: compiled normals kernels (iabc_ros/normals_jit.py); NumPy path without it -->
  <exec_depend>python3-numba</exec_depend>
  <!-- A pip-only rosdep key (fine for source builds, not for buildfarm releases). -->
  <exec_depend>python3-open3d-pip</exec_depend>
  <!--
    No rosdep key exists (yet) for these; they come from pip, pinned in requirements.txt
    (`bash scripts/setup.sh` installs them):
      rosbags  (rosbag2 sqlite3 + mcap reader/writer used by the offline CLI)
      skops    (safe, non-pickle serialisation of the error model)
  -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
