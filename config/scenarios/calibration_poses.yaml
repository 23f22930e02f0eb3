description: "Ground calibration: the vehicle set still in 24 poses (12 orientations twice, about 3 s each, turned by hand in between), 125 s at 47.4 deg N; array axes 10 mrad and scale factors 1 % off (1σ), gyro scale 1 %, cross-axis 2 mrad, g-sensitivity 0.1 deg/s/g (1σ). Write it with `companion sim-record --scenario calibration_poses --output cal.npz`."
profile: calibration_poses
duration_s: 125
sample_rate_hz: 5000
start: flight
latitude_deg: 47.4
truth:
  sensors:
    gyro:                            # 0.005 deg/s/√Hz, bias N(0, (0.5 deg/s)²), GM 0.05 deg/s τ 100 s
      noise_density_rad_s_rthz: 8.7266e-5
      bias_sigma_rad_s: 8.7266e-3
      markov_sigma_rad_s: 8.7266e-4
      markov_tau_s: 100.0
      scale_factor_sigma: 0.01
      misalignment_sigma_rad: 0.002
      g_sensitivity_sigma_rad_s_per_m_s2: 1.78e-4   # 0.1 deg/s per g
    accel:                           # 100 µg/√Hz, bias N(0, (5 mg)²), GM 1 mg τ 300 s
      noise_density_m_s2_rthz: 9.80665e-4
      bias_sigma_m_s2: 0.0490333
      markov_sigma_m_s2: 0.00980665
      markov_tau_s: 300.0
      scale_factor_sigma: 0.01
      misalignment_sigma_rad: 0.01
