"""armpose_ros: robot arm joint angles from one RGB camera, as a backup check of the encoders."""

__version__ = "0.1.0"
