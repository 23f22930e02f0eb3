# The seed's pairs as built rather than as drawn: every sensing axis 1-2 deg off its baseline and
# the reference point (the flight controller's IMU) 0.12 m forward, 0.05 m left and 0.03 m below
# the pairs' midpoints.  Given truthfully, the ekf method handles it (omega-dot enters, see DESIGN §4).
array:
  accelerometers:
    - {name: A, position_b_m: [0.120, 0.950, 0.030], axis_b: [-0.017452, 0.999848, -0.000078]}  # 1.0 deg off
    - {name: B, position_b_m: [0.120, -1.050, 0.030], axis_b: [-0.019476, 0.999657, 0.017491]}  # 1.5 deg off
    - {name: C, position_b_m: [0.620, -0.050, 0.030], axis_b: [0.999391, 0.012031, 0.032760]}  # 2.0 deg off
    - {name: D, position_b_m: [-0.380, -0.050, 0.030], axis_b: [0.999848, -0.010277, 0.014106]}  # 1.0 deg off
    - {name: E, position_b_m: [0.120, -0.050, 0.180], axis_b: [0.026011, 0.002947, 0.999657]}  # 1.5 deg off
    - {name: F, position_b_m: [0.120, -0.050, -0.120], axis_b: [0.030998, 0.016034, 0.999391]}  # 2.0 deg off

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
