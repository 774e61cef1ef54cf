# A contact during motion (drivers/sim/robot.py; schema: drivers/sim/scenario.py): both segments
# swing on smooth capstan sines while a 25 N contact ([20, -15] N in the local disk frame) acts
# on the distal 4th disk from t = 2.0 s to 3.5 s. The supervisor should stop the robot at that
# disk, and report nothing before the contact. Units: SI, angles in degrees where a key says
# `_deg`; times are simulation (physics) time.
scenario:
  name: motion_contact
  description: both segments moving (capstan sines), distal 4th-disk contact 25 N from 2.0 s to 3.5 s
  duration_s: 4.0
  seed: 3
  physics:
    dt_s: 0.0025                   # 400 Hz, as the default scenario (stable, and light)
    integrator: semi_implicit_euler
    with_friction: true
    gravity: true
    start: equilibrium             # at rest at the sines' start (they start at zero)
    max_realtime_factor: 1.0
  sensors:
    rate_hz: 400.0
    noise:
      string_encoder_m: 1.0e-4     # docs/robot.md: mean string-encoder error 0.1 mm (paper)
      motor_encoder_counts: 0.0
      motor_current_a: 0.002
  controller:
    kp_nm_per_rad: 20.0
    kd_nm_s_per_rad: 1.0
  capstans:                        # peak capstan rates 0.2–0.4 rad/s, ≤ 5° of bending: a slow
    proximal:                      # working motion the simulated robot's linearized plant
      - {angle_deg: {kind: sine, amplitude: 30.0, frequency_hz: 0.3}}   # still represents
      - {angle_deg: {kind: sine, amplitude: 20.0, frequency_hz: 0.2}}
    distal:
      - {angle_deg: {kind: sine, amplitude: 45.0, frequency_hz: 0.25}}
      - {angle_deg: {kind: sine, amplitude: 30.0, frequency_hz: 0.35}}
  contacts:
    - {segment: distal, disk: 4, force_n: [20.0, -15.0], kind: step, start_s: 2.0, end_s: 3.5}
  skin:
    rate_hz: 200.0                 # every 2nd sensor cycle
  heartbeat_timeout_s: null        # watchdog off in the simulation
