# TUM RGB-D preset (ros__parameters form). Kinect 640x480 rgb8 @ 30 Hz with registered 32FC1 depth.
ingest:
  ros__parameters:
    rate: 1.0
    image_queue_depth: 6   # 30 Hz colour + depth
    camera_frame: camera_optical_frame
    imu_frame: imu_link
