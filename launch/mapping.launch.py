"""Launch the survey simulator and the estimator (needs a full ROS 2 install with launch_ros).

    ros2 launch wiener_mapping mapping.launch.py
    ros2 launch wiener_mapping mapping.launch.py use_sim_time:=true sim_delay:=5.0 \\
        estimator_params:=/path/to/estimator.yaml

Without launch (e.g. the PyPI wheels, which ship no launch_ros), start the two executables
directly::

    estimator_node --ros-args --params-file config/estimator.yaml &
    sim_node --ros-args --params-file config/sim.yaml

The simulator starts moving only once the estimator is subscribed to both of its topics
(``wait_for_subscribers: 1``, the same wait ``wiener-mapping demo`` uses): the estimator's
``initial_position`` prior applies to the first pair it receives, and discovery of a late joiner
can take 2.5 to 3.6 s, so a fixed delay alone began some runs with a burst of gated depths.
``sim_delay`` (default 0 s) only delays the simulator's process start.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, TimerAction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'wiener_mapping'


def generate_launch_description() -> LaunchDescription:
    """Estimator first; the simulator, which waits for the estimator's subscriptions."""
    config = os.path.join(get_package_share_directory(PACKAGE), 'config')
    use_sim_time = LaunchConfiguration('use_sim_time')
    estimator = Node(
        package=PACKAGE, executable='estimator_node', name='estimator_node', output='screen',
        parameters=[LaunchConfiguration('estimator_params'), {'use_sim_time': use_sim_time}])
    sim = Node(
        package=PACKAGE, executable='sim_node', name='sim_node', output='screen',
        parameters=[LaunchConfiguration('sim_params'),
                    {'publish_clock': use_sim_time, 'use_sim_time': False,
                     # no vehicle motion before the estimator listens on both input topics
                     'wait_for_subscribers': 1}])
    return LaunchDescription([
        DeclareLaunchArgument('estimator_params',
                              default_value=os.path.join(config, 'estimator.yaml'),
                              description='parameters file of estimator_node'),
        DeclareLaunchArgument('sim_params', default_value=os.path.join(config, 'sim.yaml'),
                              description='parameters file of sim_node'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='estimator on the simulator clock (/clock)'),
        DeclareLaunchArgument('sim_delay', default_value='0.0',
                              description='seconds between estimator and simulator process '
                              'start (the simulator waits for the estimator in any case)'),
        estimator,
        TimerAction(period=LaunchConfiguration('sim_delay'), actions=[sim]),
    ])
