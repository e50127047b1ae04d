"""File formats without ROS: rosbag2 bags, ROS 2 parameter files."""
