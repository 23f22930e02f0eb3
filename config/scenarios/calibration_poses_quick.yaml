description: "Ground calibration in a hurry, for `companion calibrate --link` against `companion sim` in real time: the calibration_poses vehicle and sensors, six poses held 2.2–2.4 s each and turned in 0.7–0.9 s (19 s), at 1 kHz, the accelerometer board's clock 2 s ahead of the flight controller's and 150 ppm fast. The calibrating config needs filter.sample_rate_hz: 1000 and `--hold-s 1.5`."
profile: calibration_poses
duration_s: 19
sample_rate_hz: 1000
start: flight
latitude_deg: 47.4
poses:
  hold_s: [2.2, 2.4]
  move_s: [0.7, 0.9]
clocks:
  array: {offset_s: 2.0, drift_ppm: 150.0, jitter_us: 40.0, rounding: floor}
truth:
  sensors:
    gyro:                            # as calibration_poses
      noise_density_rad_s_rthz: 8.7266e-5
      bias_sigma_rad_s: 8.7266e-3
      markov_sigma_rad_s: 8.7266e-4
      markov_tau_s: 100.0
      scale_factor_sigma: 0.01
      misalignment_sigma_rad: 0.002
      g_sensitivity_sigma_rad_s_per_m_s2: 1.78e-4
    accel:
      noise_density_m_s2_rthz: 9.80665e-4
      bias_sigma_m_s2: 0.0490333
      markov_sigma_m_s2: 0.00980665
      markov_tau_s: 300.0
      scale_factor_sigma: 0.01
      misalignment_sigma_rad: 0.01
