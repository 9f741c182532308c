# EuRoC MAV preset (ros__parameters form). Camera 752x480 mono8 @ 20 Hz, ADIS16448 IMU @ 200 Hz.
ingest:
  ros__parameters:
    rate: 1.0              # x real time
    image_queue_depth: 4   # images buffered before the oldest is dropped
    camera_frame: camera_optical_frame
    imu_frame: imu_link
