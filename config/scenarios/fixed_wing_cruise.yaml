description: "Fixed wing cruising at 15 m/s, 300 s: straight legs in light turbulence, gentle climbs, coordinated turns at 20–45 deg of bank; the misaligned layout given truthfully to the filter (the reference for the fixed_wing_cruise_* rows)."
profile: fixed_wing_cruise
airspeed_m_s: 15
config: ../layouts/misaligned.yaml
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
    accel:                           # 100 µg/√Hz, bias N(0, (5 mg)²), GM 1 mg τ 300 s
      noise_density_m_s2_rthz: 9.80665e-4
      bias_sigma_m_s2: 0.0490333
      markov_sigma_m_s2: 0.00980665
      markov_tau_s: 300.0
