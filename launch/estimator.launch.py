"""Launch the armpose_ros estimator with its parameters file.

    ros2 launch armpose_ros estimator.launch.py image:=/camera/image_raw joint_states:=/joint_states
    ros2 launch armpose_ros estimator.launch.py params_file:=/path/to/my_estimator.yaml
"""
import os  # noqa: I001 (ruff takes `launch` for this repository's launch/ folder)

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("armpose_ros"), "config", "estimator.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="parameters file of the armpose_estimator node"),
        DeclareLaunchArgument("image", default_value="image", description="camera image topic (sensor_msgs/Image)"),
        DeclareLaunchArgument("joint_states", default_value="joint_states",
                              description="encoder joint states topic (sensor_msgs/JointState)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        Node(
            package="armpose_ros",
            executable="estimator",
            name="armpose_estimator",
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            parameters=[LaunchConfiguration("params_file")],
            remappings=[("image", LaunchConfiguration("image")),
                        ("joint_states", LaunchConfiguration("joint_states"))],
        ),
    ])
