# Example service configuration for the robot computer (`crguard run --config ...`).
# Sensors: the string-encoder microcontroller streams UDP to this host, one stream per segment;
# motor state and the sensory skin are on SocketCAN `can0` (see docs/deploy.md for the link).
# Commands (quick stop, compliance, heartbeat) go to the real-time motor computer over UDP and
# on CAN. Units in the key names (SI). Validate: `crguard config check configs/service/robot.yaml`.
robot_file: ../robots/reference.yaml
# model: {n_nodes: 12}                    # the service's own model resolution (robot file:
                                           # 24): a third less per model call; see sim.yaml

loop:
  rate_hz: 1000.0                          # the estimators' rate; lower it if `crguard run`
                                           # reports overruns (GET /v1/health → loop)
  startup_timeout_s: 10.0
  torch_threads: 1

segments:
  proximal:
    estimator: gmo
    strings: {bind_host: 0.0.0.0, bind_port: 47801}
    capstan_axes: [0, 1]
    skin_disks: [0, 1, 2, 3, 4, 5]
  distal:
    estimator: gmo
    strings: {bind_host: 0.0.0.0, bind_port: 47811}
    capstan_axes: [2, 3]
    skin_disks: [8, 9, 10, 11, 12, 13]

sensors:
  motors:
    # receive_filter: the kernel delivers only crguard's identifiers (the DBC's), not the
    # other nodes' frames; the same bus settings everywhere, so the three share one socket
    bus: {interface: socketcan, channel: can0, receive_filter: crguard}
    axes: [0, 1, 2, 3]
    counts_per_motor_rev: 4096             # calibrate (reference value)
    gearhead_ratio: 62.0                   # GPX22HP (paper)
    pinion_gear_ratio: 2.0
    torque_constant_nm_per_a: 0.0192       # DCX22L (reference value)
    efficiency: 0.75
    current_reading: period_mean           # each cycle's current: the mean of the frames since
                                           # the last cycle (the observer integrates the torque
                                           # over the period; one sample of it aliases): stream
                                           # the motor frames at the loop rate or faster
  skin:
    bus: {interface: socketcan, channel: can0, receive_filter: crguard}
    disks: [0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13]

commands:
  udp: {target: {host: 192.168.10.2, port: 47802}}   # the real-time motor computer
  can: {bus: {interface: socketcan, channel: can0, receive_filter: crguard}}
  stop_repeat_s: 0.01
  heartbeat_period_s: 0.02
  compliance: {virtual_mass_kg: 2.0, damping_ns_per_m: 40.0, stiffness_n_per_m: 0.0}

estimators:
  gmo:
    gain_per_s: 20.0
    window: {kind: none}
    velocity: {source: kalman}             # At 1 kHz on one segment with the robot's
                                           # encoder noise, it names the 4th disk of a step
                                           # contact sooner than a backward difference with
                                           # residual_filter {order: 2,
                                           # time_constant_s: 0.015}
                                           # (benchmarks/velocity_sources.py; figures in
                                           # docs/validation.md). The simulation config
                                           # (200 Hz, coupled chain) runs the latter: there
                                           # the Kalman's lag bends the first cycles toward
                                           # the 5th disk (benchmarks/first_detection.py).
                                           # Compare both on the robot's own logs
                                           # (`crguard replay --config`)
    compile: true                          # compile the model at start-up (AOTInductor;
                                           # minutes the first time, cached after; or at
                                           # install: `crguard run --build-only`): a cycle on
                                           # the coupled chain then costs an order of
                                           # magnitude less than eager (docs/performance.md)
  state_estimator:
    noise: {string_std_m: 1.0e-4, motor_counts: 1.0}
  thresholds:
    model_uncertainty:                     # relative error of the model's terms until the
      stiffness: 0.12                      # robot is calibrated (EI ±10 %, masses ±5 %,
      gravity: 0.06                        # friction μ ±50 % and pretension ±10 %); lower
      friction: 1.0                        # them to what calibration leaves (docs/model.md §11)
      inertia: 0.1                         # the disks' and the actuation unit's ±5 % while
                                           # the robot accelerates
  wrench:
    weighting: identity                    # the contact fit unweighted. model_error weighs it
                                           # by the model error's covariance (docs/model.md
                                           # §10): the right disk and force through a
                                           # stiffness or mass error, but a model error of
                                           # another shape (the simulated robot's linearized
                                           # plant) can move the disk to a neighbour
                                           # (docs/validation.md, docs/known-issues.md)
    baseline_lookback_s: 0.05              # s: the disk from the residual's change since
                                           # 50 ms before it crossed its threshold, so the
                                           # bias of a robot off its file cancels; the force
                                           # and the level (so the stop) from the residual
                                           # as it is (docs/model.md §10, docs/validation.md)
    force_lead: false                      # the force's lead (sim.yaml) is measured on the
                                           # backward difference + residual filter only; the
                                           # Kalman velocity's own lag is not in its T
  coupling: coupled                        # two segments: one observer on the coupled chain,
                                           # localization over both segments' disks (names the
                                           # touched one); per_segment: the paper's lumped model

policy:
  unit: N
  default_thresholds: {low: 5.0, high: 15.0}
  reaction: stop
  debounce_cycles: 3
  release_cycles: 200
  stale_limit_s: 0.005
  overrun_streak: 5

api:
  host: 127.0.0.1                          # loopback only; put a reverse proxy in front
  port: 8080
  token_file: /etc/crguard/token           # chmod 600, owned by the service user

recording:
  enabled: true
  directory: /var/lib/crguard/recordings
  decimation: 10
  block_samples: 50
  part_s: 60.0                             # s per file and writer process: the writer's
                                           # memory grows while one process writes (~6.5 MB/min)

eventlog:
  path: /var/lib/crguard/events.sqlite3
