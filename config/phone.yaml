# Phone preset (ros__parameters form). 640x360 rgb8 @ 30 Hz, IMU @ 400 Hz.
ingest:
  ros__parameters:
    rate: 1.0
    image_queue_depth: 6
    camera_frame: camera_optical_frame
    imu_frame: imu_link
