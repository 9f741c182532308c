# Phone preset (ros__parameters form). 640x360 rgb8 @ 30 Hz, IMU @ 400 Hz.
ingest:
  ros__parameters:
    rate: 1.0
    image_queue_depth: 6
    camera_frame: camera_optical_frame
    imu_frame: imu_link
vigs_slam:
  ros__parameters:
    gyro_noise_density: 2.0e-3        # rad/s/sqrt(Hz), phone-grade IMU
    gyro_random_walk: 5.0e-5          # rad/s^2/sqrt(Hz)
    accel_noise_density: 1.5e-2       # m/s^2/sqrt(Hz)
    accel_random_walk: 5.0e-4         # m/s^3/sqrt(Hz)
    imu_rate_hz: 400.0
    odometry_covariance: true         # Odometry covariance from the smoother marginals (false: -1 diagonal = unknown)
    map:                              # Gaussian map on genie4d/map (a niced child process, never blocks odometry);
      enable: true                    # the other map.* defaults are genie4d_core.config.MapSettings (benchmarked)
