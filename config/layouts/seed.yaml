# The seed's layout (the default): pairs on the wings (y), fuselage (x) and yaw axis (z).

array:
  accelerometers:        # order = channel order everywhere (ACCEL_ARRAY, replay files)
    - {name: A, position_b_m: [0.0,  1.0, 0.0], axis_b: [0, 1, 0]}    # pair 1: wings, ±L1 on y
    - {name: B, position_b_m: [0.0, -1.0, 0.0], axis_b: [0, 1, 0]}
    - {name: C, position_b_m: [ 0.5, 0.0, 0.0], axis_b: [1, 0, 0]}    # pair 2: fuselage, ±L2 on x
    - {name: D, position_b_m: [-0.5, 0.0, 0.0], axis_b: [1, 0, 0]}
    - {name: E, position_b_m: [0.0, 0.0,  0.15], axis_b: [0, 0, 1]}   # pair 3: yaw axis, ±L3 on z
    - {name: F, position_b_m: [0.0, 0.0, -0.15], axis_b: [0, 0, 1]}

sensors:
  gyro:                  # MPU-6000 class: 0.005 deg/s/√Hz, 0.5 deg/s turn-on bias
    noise_density_rad_s_rthz: 8.7266e-5
    bias_sigma_rad_s: 8.7266e-3
    markov_sigma_rad_s: 8.7266e-4
    markov_tau_s: 100.0
    scale_factor_sigma: 0.01        # priors of the filter's gyro error states (filter.gyro_error_states):
    misalignment_sigma_rad: 0.002   # per-axis scale 1 %, cross-axis 2 mrad (1σ), MEMS class
  accel:                 # ICM-20602 class: 100 µg/√Hz, 5 mg turn-on bias
    noise_density_m_s2_rthz: 9.80665e-4
    bias_sigma_m_s2: 0.0490333
    markov_sigma_m_s2: 0.00980665
    markov_tau_s: 300.0

filter:
  method: ekf
  sample_rate_hz: 5000
