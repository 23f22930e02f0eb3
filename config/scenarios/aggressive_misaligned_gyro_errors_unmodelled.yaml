description: "aggressive_misaligned_gyro_errors (gyro scale 1 %, cross-axis 2 mrad, 1σ) flown with filter.gyro_error_states off: the gyro errors not modelled."
profile: aggressive
config: ../layouts/misaligned.yaml
config_overrides:
  filter: {gyro_error_states: false}
duration_s: 300
sample_rate_hz: 5000
start: flight
truth:
  sensors:
    gyro:                            # 0.005 deg/s/√Hz, bias N(0, (0.5 deg/s)²), GM 0.05 deg/s τ 100 s
      noise_density_rad_s_rthz: 8.7266e-5
      bias_sigma_rad_s: 8.7266e-3
      markov_sigma_rad_s: 8.7266e-4
      markov_tau_s: 100.0
      scale_factor_sigma: 0.01
      misalignment_sigma_rad: 0.002
    accel:                           # 100 µg/√Hz, bias N(0, (5 mg)²), GM 1 mg τ 300 s
      noise_density_m_s2_rthz: 9.80665e-4
      bias_sigma_m_s2: 0.0490333
      markov_sigma_m_s2: 0.00980665
      markov_tau_s: 300.0
