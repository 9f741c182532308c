# TUM RGB-D preset (ros__parameters form). Kinect 640x480 rgb8 @ 30 Hz with registered 32FC1 depth.
ingest:
  ros__parameters:
    rate: 1.0
    image_queue_depth: 6   # 30 Hz colour + depth
    camera_frame: camera_optical_frame
    imu_frame: imu_link
vigs_slam:
  ros__parameters:
    gyro_noise_density: 5.0e-4        # rad/s/sqrt(Hz), consumer MEMS (the tum-dynamic synthetic preset)
    gyro_random_walk: 2.0e-5          # rad/s^2/sqrt(Hz)
    accel_noise_density: 4.0e-3       # m/s^2/sqrt(Hz)
    accel_random_walk: 2.0e-4         # m/s^3/sqrt(Hz)
    imu_rate_hz: 200.0
    odometry_covariance: true         # Odometry covariance from the smoother marginals (false: -1 diagonal = unknown)
    map:                              # Gaussian map on genie4d/map (a niced child process, never blocks odometry);
      enable: true                    # the other map.* defaults are genie4d_core.config.MapSettings (benchmarked)
