"""Launch neuroloc_node with a parameters file and the camera remapped.

    ros2 launch neuroloc_ros neuroloc.launch.py image:=/camera/image_raw model_path:=/path/model.pt
        [params_file:=/path/neuroloc.yaml] [autostart:=false]

`image` remaps the node's `image` input; `image/compressed` follows it (the node derives it from
the resolved `image` name). With autostart false the node waits for a lifecycle manager, e.g. nav2's
with bond_timeout 0.0 (this node has no bond; README "Wiring into nav2").

The node's middleware reads the installed config/fastdds_images.xml (a shared-memory segment that
holds raw camera images; docs/node.md) unless FASTRTPS_DEFAULT_PROFILES_FILE or
FASTDDS_DEFAULT_PROFILES_FILE is already set. The camera driver's process needs it too: export the
same variable where it starts.
"""

import os
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription

# Fast DDS 2.x (ROS 2 Jazzy) reads the first, 3.x the second.
DDS_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def dds_profile_environment(share: Path) -> dict[str, str]:
    """The shipped Fast DDS profile for the node, unless the user named a profiles file of their own."""
    profile = share / "config" / "fastdds_images.xml"
    if any(os.environ.get(name) for name in DDS_PROFILE_VARIABLES) or not profile.is_file():
        return {}
    return dict.fromkeys(DDS_PROFILE_VARIABLES, str(profile))


def generate_launch_description() -> LaunchDescription:
    """The node as a lifecycle node, its parameters file, model and camera remap as arguments."""
    share = Path(get_package_share_directory("neuroloc_ros"))
    return LaunchDescription(
        [
            DeclareLaunchArgument("image", default_value="/camera/image_raw", description="camera topic"),
            DeclareLaunchArgument(
                "model_path", default_value=str(share / "models" / "demo.pt"), description="exported model"
            ),
            DeclareLaunchArgument(
                "params_file", default_value=str(share / "config" / "neuroloc.yaml"), description="parameters"
            ),
            DeclareLaunchArgument("autostart", default_value="true", description="configure and activate"),
            LifecycleNode(
                package="neuroloc_ros",
                executable="neuroloc_node",
                name="neuroloc",
                namespace="",
                output="screen",
                parameters=[
                    LaunchConfiguration("params_file"),
                    {
                        "model_path": LaunchConfiguration("model_path"),
                        "autostart": ParameterValue(LaunchConfiguration("autostart"), value_type=bool),
                    },
                ],
                remappings=[("image", LaunchConfiguration("image"))],
                additional_env=dds_profile_environment(share),
            ),
        ]
    )
