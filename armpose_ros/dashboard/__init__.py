"""The operator's web dashboard, without ROS: the diagnostics read into what the page shows (:mod:`.state`) and the
web server (:mod:`.server`); the rclpy node that feeds them is ``armpose_ros/ros/dashboard_node.py``."""
