"""rclpy nodes of iabc_ros (the only modules that import rclpy)."""
