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
    map:                              # Gaussian map on genie4d/map (background thread, never blocks odometry)
      enable: true
      depth: landmarks                # or dense_ba (denser, ~10x the cost per keyframe)
      downscale: 8                    # mapping resolution = image / 8 (cost ~ linear in pixels)
      iters_per_keyframe: 2           # optimisation steps per mapped keyframe
      keyframe_stride: 2              # map every 2nd keyframe
      queue_depth: 2                  # keyframes waiting; oldest dropped (counted) when full
      publish_period_s: 2.0           # s, genie4d/map republished at most this often (transient local)
