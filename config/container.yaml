# companion configuration inside the container image, installed there as
# /etc/companion/default.yaml.  It is config/default.yaml with the files the service writes put
# in the image's volume /var/lib/companion (tests/test_dockerfile.py checks that nothing else differs).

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
  method: ekf            # ekf | paper | off (raw gyro, no compensation)
  sample_rate_hz: 5000
  window_s: 0.05
  derivative_half_window_s: 0.025
  nis_gate_probability: 0.999999
  align_s: 2.0
  paper_nominal_rate_rad_s: 0.3
  gyro_error_states: true  # ekf: estimate the gyro scale and cross-axis errors (priors: sensors.gyro)

link:
  url: "udpin:0.0.0.0:14550"
  baud: 921600
  system_id: 1           # the vehicle's system id (outputs are sent from it)
  component_id: 191      # MAV_COMP_ID_ONBOARD_COMPUTER
  signing_key_hex: null  # 64 hex chars (quoted) enables MAVLink 2 signing
  signing_key_file: null # or: a file of 64 hex chars / 32 bytes, chmod 600
  signing_passphrase: null  # or: a passphrase, hashed as MAVProxy's "signing setup" does
  signing_timestamp_file: /var/lib/companion/signing_timestamp  # kept across restarts
  gcs_system_ids: [255]  # without signing, PARAM_SET only from these systems (255: MAVProxy/QGC)
  tlog: /var/lib/companion/companion.tlog   # everything in and out (rewritten at each start)

inputs:
  gyro: {message: HIGHRES_IMU, system_id: 1, component_id: 1, imu_id: 0}
  accel: {message: ACCEL_ARRAY, system_id: 1, component_id: null}

outputs:
  rate_hz: 50.0
  attitude_quaternion: true
  attitude: true
  highres_imu: true
  highres_imu_id: 9
  drift_estimate: true
  drift_estimate_rate_hz: 10.0
  odometry: true         # ODOMETRY: our attitude and its covariance as external yaw for the autopilot
  odometry_rate_hz: 25.0 # at most 50 (ArduPilot keeps one sample per 20 ms); 25 rides the 50 Hz outputs' ticks
  autopilot: ardupilot   # ardupilot | px4 | none: frames and fields of ODOMETRY (none: not sent)

service:
  tick_hz: 200.0
  stale_timeout_s: 0.5
  state_file: /var/lib/companion/state.json    # the drift estimate, resumed on restart
  status_file: /var/lib/companion/status.json  # health for `companion health` (HEALTHCHECK)
  state_max_age_s: 604800.0   # a saved estimate older than this (7 days) is not resumed
  state_save_interval_s: 10.0
  max_rejections: 25         # NIS-gate rejections in a row before DEGRADED
  recover_s: 1.0             # DEGRADED -> RUNNING after this long without a problem
  max_drop_fraction: 0.05    # more than this of the last second's samples dropped: DEGRADED
  max_gap_fill_s: 0.02       # accel gaps up to this are bridged; longer: gyro only across them
  drain_on_arrival: false    # true: drain each datagram on arrival between ticks (more CPU)
  drain_before_outputs: true # after a tick's filter window: drain again, so the outputs carry what came in meanwhile
  early_drain_s: 0.0         # s: > 0 also drains (and runs a complete filter window) this long before each tick (more CPU)
  early_drain_every_tick: true  # with early_drain_s: false only before the ticks a filter window completes by
  skip_idle_ticks: true      # sleep through ticks at which nothing is due (less CPU)
