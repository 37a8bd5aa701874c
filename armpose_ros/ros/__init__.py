"""The rclpy layer of armpose_ros: the only modules that import rclpy or ROS message types."""
