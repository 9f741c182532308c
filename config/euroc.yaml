# EuRoC MAV preset (ros__parameters form). Camera 752x480 mono8 @ 20 Hz, ADIS16448 IMU @ 200 Hz.
ingest:
  ros__parameters:
    rate: 1.0              # x real time
    image_queue_depth: 4   # images buffered before the oldest is dropped
    camera_frame: camera_optical_frame
    imu_frame: imu_link
vigs_slam:
  ros__parameters:
    gyro_noise_density: 1.6968e-04    # rad/s/sqrt(Hz), ADIS16448 (EuRoC imu0/sensor.yaml)
    gyro_random_walk: 1.9393e-05      # rad/s^2/sqrt(Hz)
    accel_noise_density: 2.0e-3       # m/s^2/sqrt(Hz)
    accel_random_walk: 3.0e-3         # m/s^3/sqrt(Hz)
    imu_rate_hz: 200.0
    path_length: 2000                 # poses kept in genie4d/path
    odometry_covariance: true         # Odometry covariance from the smoother marginals (false: -1 diagonal = unknown)
    map:                              # Gaussian map on genie4d/map (a niced child process, never blocks odometry);
      enable: true                    # the other map.* defaults are genie4d_core.config.MapSettings (benchmarked)
