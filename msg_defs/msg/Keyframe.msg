# A keyframe selected by the VIGS-SLAM odometry, handed to the semantic-4D stage.

std_msgs/Header header
# Monotonically increasing id, unique within one odometry session (reset by ~/reset).
uint64 keyframe_id
sensor_msgs/Image image
# Depth in metres (32FC1) or millimetres (16UC1), same size as image; empty (width = height = 0) when not available.
sensor_msgs/Image depth
sensor_msgs/CameraInfo camera_info
# T_odom_camera: pose of camera_optical_frame in the odom frame.
geometry_msgs/PoseStamped pose
