"""Start the IABC compensation node (executable compensation_node, node /iabc_compensation).

  ros2 launch iabc_ros compensation.launch.py calibration_dir:=/data/cell1/iabc/latest \
      tool_frame:=tool0 sensor_frame:=lj_v7060 output_topic:=/iabc/points

params_file (default: the installed share/iabc_ros/config/compensation.yaml, every
parameter with its default) is applied first; each launch argument that is given (not
empty) overrides its parameter. With a calibration the node publishes the compensated
clouds on output_topic (frame workpiece_frame), the hand-eye on ~/hand_eye and on
/tf_static tool_frame -> sensor_frame and base_frame -> workpiece_frame (README.md).
"""
# This file repeats calibration.launch.py's argument handling (PARAM_ARGS, _launch_node, the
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
EXECUTABLE = 'compensation_node'
NODE_NAME = 'iabc_compensation'

# launch argument -> (node parameter, type, description); '' = keep the params file's value
PARAM_ARGS = {
    'calibration_dir': ('calibration', str,
                        'calibration directory to load (e.g. <output_dir>/latest)'),
    'base_frame': ('base_frame', str, 'TF frame of the machine base (the axes)'),
    'tool_frame': ('tool_frame', str, 'TF frame of the tool flange the sensor is on'),
    'sensor_frame': ('sensor_frame', str, 'TF frame of the sensor (the profiles\' frame_id)'),
    'workpiece_frame': ('workpiece_frame', str,
                        'TF frame of the workpiece: frame_id of the compensated clouds'),
    'profile_topic': ('profile_topic', str, 'sensor_msgs/PointCloud2 laser profiles'),
    'encoder_topic': ('encoder_topic', str, 'sensor_msgs/JointState axis positions'),
    'output_topic': ('output_topic', str, 'compensated sensor_msgs/PointCloud2 clouds'),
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
                                  'compensation.yaml')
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
