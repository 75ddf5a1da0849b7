"""Start the IABC calibration node (executable calibration_node, node /iabc_calibration).

  ros2 launch iabc_ros calibration.launch.py calibration_dir:=/data/cell1/iabc \
      sphere_radius:=0.0099969 tool_frame:=tool0 sensor_frame:=lj_v7060

params_file (default: the installed share/iabc_ros/config/calibration.yaml, every parameter
with its default) is applied first; each launch argument that is given (not empty)
overrides its parameter. Calibrations go to <calibration_dir>/calibration_<UTC time>/ and
<calibration_dir>/latest points to the newest (parameter output_dir). Drive the node with
`ros2 service call /iabc_calibration/start_capture std_srvs/srv/Trigger` etc. (README.md).
"""
# This file repeats compensation.launch.py's argument handling (PARAM_ARGS, _launch_node, the
# common arguments) on purpose: `ros2 launch` loads each launch file by path from
# share/iabc_ros/launch, where setup.py installs only *.launch.py and no sibling module is
# importable, and test/test_config.py reads the Node and the arguments from each file
# itself. A launch file therefore stands alone; change both files together.
import os  # noqa: I001 - ruff takes launch/ (this folder) for the ROS package launch

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'iabc_ros'
EXECUTABLE = 'calibration_node'
NODE_NAME = 'iabc_calibration'

# launch argument -> (node parameter, type, description); '' = keep the params file's value
PARAM_ARGS = {
    'calibration_dir': ('output_dir', str,
                        'where calibrations (calibration_<time>/, latest) are written'),
    'sphere_radius': ('sphere_radius', float, 'calibration sphere radius, metres'),
    'base_frame': ('base_frame', str, 'TF frame of the machine base (the axes)'),
    'tool_frame': ('tool_frame', str, 'TF frame of the tool flange the sensor is on'),
    'sensor_frame': ('sensor_frame', str, 'TF frame of the sensor (the profiles\' frame_id)'),
    'workpiece_frame': ('workpiece_frame', str, 'TF frame of the workpiece'),
    'profile_topic': ('profile_topic', str, 'sensor_msgs/PointCloud2 laser profiles'),
    'encoder_topic': ('encoder_topic', str, 'sensor_msgs/JointState axis positions'),
}


def _launch_node(context):
    params = {}
    for arg, (param, kind, _) in PARAM_ARGS.items():
        value = LaunchConfiguration(arg).perform(context)
        if value != '':
            params[param] = kind(value)
    params['use_sim_time'] = LaunchConfiguration('use_sim_time').perform(context) == 'true'
    return [Node(
        package=PACKAGE, executable=EXECUTABLE, name=NODE_NAME, output='screen',
        emulate_tty=True,
        parameters=[LaunchConfiguration('params_file').perform(context), params],
        ros_arguments=['--log-level', LaunchConfiguration('log_level').perform(context)],
    )]


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config',
                                  'calibration.yaml')
    args = [DeclareLaunchArgument(arg, default_value='', description=desc)
            for arg, (_, _, desc) in PARAM_ARGS.items()]
    args += [
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              choices=['true', 'false'],
                              description='use the /clock topic (a bag played with --clock)'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS 2 parameters file of ' + NODE_NAME),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='debug, info, warn, error or fatal'),
    ]
    return LaunchDescription(args + [OpaqueFunction(function=_launch_node)])
