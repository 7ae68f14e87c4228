"""ROS-free core: plain functions and small classes on numpy arrays. Never imports rclpy."""
