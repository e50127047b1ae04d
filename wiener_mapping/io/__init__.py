"""File formats without ROS: rosbag2 bags."""
