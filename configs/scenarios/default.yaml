# Default scenario of the simulated robot (drivers/sim/robot.py; schema: drivers/sim/scenario.py).
#
# The paper's multi-segment experiment (docs/robot.md): both segments horizontal under gravity (the
# reference robot's default mounting), capstans holding 0°, and a contact on the distal 4th
# spacer disk from t = 1 s to t = 2.5 s, [20, −15] N (25 N) in the local disk frame: the
# segment latches STOP, and once the contact is gone the latch can be acknowledged.
# Units: SI, angles in degrees where a key says `_deg`; times are simulation (physics) time.
scenario:
  name: default
  description: distal 4th-disk contact from 1 s to 2.5 s, [20, -15] N, robot horizontal and holding
  duration_s: 3.0
  seed: 1
  physics:
    dt_s: 0.0025                   # 400 Hz: semi-implicit Euler is stable (fastest mode of the
                                   # linearized plant ~49 Hz: ω·dt = 0.77 < 2), and the robot
                                   # leaves the service room on two shared cores
    integrator: semi_implicit_euler
    with_friction: true
    gravity: true
    start: equilibrium             # at rest, sagging under gravity
    max_realtime_factor: 1.0
  sensors:
    rate_hz: 400.0                 # twice the service's 200 Hz loop (configs/service/sim.yaml)
    noise:
      string_encoder_m: 1.0e-4     # docs/robot.md: mean string-encoder error 0.1 mm (paper)
      motor_encoder_counts: 0.0
      motor_current_a: 0.002
  controller:
    kp_nm_per_rad: 20.0
    kd_nm_s_per_rad: 1.0
    compliance_max_displacement_m: 0.05
  capstans:
    proximal:
      - {angle_deg: {kind: constant, value: 0.0}}
      - {angle_deg: {kind: constant, value: 0.0}}
    distal:
      - {angle_deg: {kind: constant, value: 0.0}}
      - {angle_deg: {kind: constant, value: 0.0}}
  contacts:
    - {segment: distal, disk: 4, force_n: [20.0, -15.0], kind: step, start_s: 1.0, end_s: 2.5}
  skin:
    enabled: true
    rate_hz: 200.0                 # all disks every 2nd sensor cycle
    contact_threshold_n: 0.5
    force_noise_n: 0.1
    proximity_noise_m: 0.001
    latency_s: 0.0
    approach_s: 0.5
    approach_distance_m: 0.3
  heartbeat_timeout_s: null        # watchdog off in the simulation
