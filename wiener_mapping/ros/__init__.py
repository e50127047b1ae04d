"""ROS 2 adapters of wiener_mapping: the only modules that import rclpy."""
