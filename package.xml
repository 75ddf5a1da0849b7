<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>iabc_ros</name>
  <version>0.1.0</version>
  <description>
    IABC hand-eye and error-model calibration of a laser-line sensor (LDS) on a 3-axis
    Cartesian measuring cell: calibration and compensation nodes (TF of the calibration,
    launch and parameter files) plus the offline `iabc` command line (rosbag2 in,
    calibration directory and compensated point clouds out).
  </description>
  <maintainer email="maintainers@iabc-ros.invalid">iabc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every third-party import of iabc_ros/ and launch/ has a dependency here
       (test/test_package.py checks it). -->

  <!-- ROS packages (the nodes, the launch files; the library and the CLI are ROS-free). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <!-- /tf_static: `import tf2_ros` is the Python package tf2_ros_py (not the C++ tf2_ros) -->
  <exec_depend>tf2_ros_py</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <!-- Python libraries: rosdep keys of rosdistro rosdep/python.yaml. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-sklearn</exec_depend>
  <exec_depend>python3-joblib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- compiled normals kernels (iabc_ros/compensation/normals_jit.py); NumPy path without -->
  <exec_depend>python3-numba</exec_depend>
  <!-- pip-only keys of rosdistro (fine for source builds, not for buildfarm releases);
       python3-open3d has no apt package on Ubuntu noble (Jazzy's platform) -->
  <exec_depend>python3-open3d-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- No rosdistro key: threadpoolctl, skops (the error model's safe serialisation), dask
       and distributed (Kernel 2 on a cluster). requirements.txt pins them (scripts/setup.sh,
       or pip install -r requirements.txt); rosdep/iabc_ros.yaml defines pip keys for them,
       which rosdep resolves once that file is registered and IABC_ROSDEP_PIP_KEYS=1. -->
  <exec_depend condition="$IABC_ROSDEP_PIP_KEYS == 1">python3-threadpoolctl-pip</exec_depend>
  <exec_depend condition="$IABC_ROSDEP_PIP_KEYS == 1">python3-skops-pip</exec_depend>
  <exec_depend condition="$IABC_ROSDEP_PIP_KEYS == 1">python3-dask-pip</exec_depend>
  <exec_depend condition="$IABC_ROSDEP_PIP_KEYS == 1">python3-distributed-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
