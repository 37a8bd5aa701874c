# Default fixed camera for armpose_ros, in the format that ROS camera_calibration writes
# (and camera_info_manager reads). Replace the intrinsics with your own calibration file's
# values and the extrinsics with the camera's pose in the robot base frame (see README).
image_width: 640
image_height: 480
camera_name: armpose_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [480.0, 0.0, 320.0, 0.0, 480.0, 240.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [480.0, 0.0, 320.0, 0.0, 0.0, 480.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
# Not part of camera_calibration's format (ROS tools ignore it): the pose of the camera's
# optical frame (z forward, x right, y down) in the robot base frame. Give either
#   look_at: {eye: [x, y, z], target: [x, y, z], up: [0, 0, 1]}   (metres)
# or translation: [x, y, z] with rotation_xyzw: [x, y, z, w], or T_base_camera (4x4).
extrinsics:
  frame_id: camera_optical_frame
  look_at:
    eye: [1.90, 1.30, 1.10]
    target: [0.15, 0.00, 0.55]
    up: [0.0, 0.0, 1.0]
