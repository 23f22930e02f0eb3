description: "Fixed wing at 15 m/s, 300 s, Earth rate at 47.4 deg N; the misaligned layout as built: every sensing axis 10 mrad off the config, scale factors 1 % off. The same vehicle's ground calibration is calibration_poses_fixed_wing."
profile: fixed_wing
airspeed_m_s: 15
latitude_deg: 47.4
config: ../layouts/misaligned.yaml
duration_s: 300
sample_rate_hz: 5000
start: flight
truth:
  array:                             # every axis 10 mrad off the config, scale factors ±1 %, offsets of a few mg
    accelerometers:
      - {name: A, position_b_m: [0.120, 0.950, 0.030], axis_b: [-0.021291119, 0.999729961, -0.009310899], scale: 1.0100, bias_m_s2: -0.0145}
      - {name: B, position_b_m: [0.120, -1.050, 0.030], axis_b: [-0.026412078, 0.999346245, 0.024687763], scale: 0.9900, bias_m_s2: -0.0202}
      - {name: C, position_b_m: [0.620, -0.050, 0.030], axis_b: [0.999278322, 0.021882691, 0.031048081], scale: 1.0100, bias_m_s2: 0.0015}
      - {name: D, position_b_m: [-0.380, -0.050, 0.030], axis_b: [0.999623177, -0.016204647, 0.022156569], scale: 0.9900, bias_m_s2: -0.0274}
      - {name: E, position_b_m: [0.120, -0.050, 0.180], axis_b: [0.020186111, 0.011074960, 0.999734898], scale: 1.0100, bias_m_s2: -0.0052}
      - {name: F, position_b_m: [0.120, -0.050, -0.120], axis_b: [0.040237103, 0.012217949, 0.999115457], scale: 0.9900, bias_m_s2: -0.0200}
  sensors:
    gyro:                            # 0.005 deg/s/√Hz, bias N(0, (0.5 deg/s)²), GM 0.05 deg/s τ 100 s
      noise_density_rad_s_rthz: 8.7266e-5
      bias_sigma_rad_s: 8.7266e-3
      markov_sigma_rad_s: 8.7266e-4
      markov_tau_s: 100.0
    accel:                           # 100 µg/√Hz, bias N(0, (5 mg)²), GM 1 mg τ 300 s
      noise_density_m_s2_rthz: 9.80665e-4
      bias_sigma_m_s2: 0.0490333
      markov_sigma_m_s2: 0.00980665
      markov_tau_s: 300.0
