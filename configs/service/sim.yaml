# `crguard sim`: the simulated robot (drivers/sim/robot.py) in-process beside the full service,
# on loopback UDP and an in-process `virtual` CAN bus. Units in the key names (SI).
# Check with `crguard config check configs/service/sim.yaml`; the schema is
# `crguard config schema --kind service`.
robot_file: ../robots/reference.yaml      # relative to this file
# model: {n_nodes: 12}                    # the service's own model resolution (the simulated
                                           # robot keeps the robot file's 24): cheaper per model
                                           # call, close to the full resolution's gravity; not
                                           # the default: the per-segment skin-fusion rig test
                                           # fails more often with it (docs/validation.md, "The
                                           # service's model resolution"; docs/known-issues.md)

loop:
  # The estimators run at this rate (dt = 1/rate_hz). The GMO needs it well above the
  # segments' modes (distal 8.5 and 49 Hz, proximal 15 and 89 Hz: `crguard model`): at 50 Hz
  # the 49 Hz mode aliases into the residual and the contact disk wanders. 1 kHz is the
  # robot's target (robot.yaml); 200 Hz keeps up with the simulated robot sharing the CPUs,
  # with the compiled model path (estimators.gmo.compile below).
  rate_hz: 200.0
  startup_timeout_s: 5.0

segments:                                  # evaluation order; names as in the robot file
  proximal:
    estimator: gmo
    strings: {bind_host: 127.0.0.1, bind_port: 0}   # 0: `crguard sim` picks free ports
    capstan_axes: [0, 1]                   # CAN motor axes of capstan 1, 2
  distal:
    estimator: gmo
    strings: {bind_host: 127.0.0.1, bind_port: 0}
    capstan_axes: [2, 3]

sensors:
  motors:
    bus: {interface: virtual, channel: crguard-sim}
    axes: [0, 1, 2, 3]

commands:
  udp: {target: {host: 127.0.0.1, port: 47802}}   # `crguard sim` points it at the sim robot
  can: null
  stop_repeat_s: 0.02
  heartbeat_period_s: 0.05

estimators:
  gmo:
    gain_per_s: 20.0                       # K_o, 1/s (docs/robot.md starting point)
    window: {kind: none}
    velocity: {source: backward}           # q̇ as the backward difference of the sensed q,
    residual_filter:                       # and the residual through two low-pass sections
      order: 2                             # of 15 ms (~30 ms delay). Beside the simulated
      time_constant_s: 0.015               # robot (benchmarks/first_detection.py): quieter
                                           # at rest than the Kalman velocity, and the step
                                           # contact's direction kept from its first cycles
                                           # (the Kalman's lag bends it toward the 5th disk
                                           # at first; docs/validation.md, "First detections
                                           # beside the simulated robot"). The Kalman filter:
                                           # velocity: {source: kalman}
    compile: true                          # compile the model at start-up (AOTInductor):
                                           # the first run takes minutes (cached afterwards),
                                           # then a cycle on the coupled chain costs an order
                                           # of magnitude less than eager (bench_dynamics.py;
                                           # docs/performance.md, "Model evaluation")
  state_estimator:                         # for estimators with velocity.source kalman
    noise: {string_std_m: 1.0e-4}          # AM4096-based string encoders (paper)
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
    force_lead: true                       # the reported force with the observer's and the
                                           # residual filter's lag (1/K_o + 2 × 15 ms = 80 ms)
                                           # taken out: a ramping contact is read whole, a
                                           # step a few % less exactly (docs/model.md §10)
    level_lead: true                       # the STOP threshold compared with the led force
                                           # too, capped below: a ≥ 25 N step stops at
                                           # 49 ms (p50, 1 kHz; 58 ms without) on the
                                           # held-out suite, detection and false alarms
                                           # unchanged (docs/validation.md, "The STOP level
                                           # with the force's lead")
    level_lead_cap: 1.3                    # the led force counts at most 1.3 × the level
                                           # (dimensionless): model error that drifts with
                                           # the pose stops only with its level at 9.2 N
                                           # (12 N / 1.3), not by its change; a segment whose
                                           # level is 0 gets no lead (docs/model.md §10)
  coupling: coupled                        # two segments: one observer on the coupled chain,
                                           # localization over both segments' disks (names the
                                           # touched one); per_segment: the paper's lumped model
  thresholds:
    model_uncertainty:                     # relative error of the model's terms left by
      stiffness: 0.12                      # calibration (EI ±10 %), masses (±5 %) and tendon
      gravity: 0.06                        # friction (μ ±50 %, pretension ±10 %): each
      friction: 1.0                        # coordinate's threshold adds f·|term| (through the
      inertia: 0.1                         # observer's own lag) to the floor so a robot that
                                           # differs from its file this much is not read as
                                           # touched; inertia: the disks' and the distal
                                           # unit's ±5 % while the robot accelerates
                                           # (docs/model.md §11; the record:
                                           # docs/validation.md)
    residual_noise:                        # N·m² per coordinate [x modes 1-3, y modes 1-3],
      proximal: [0.1, 0.08, 0.1, 0.1, 0.07, 0.1]     # the floor a contact must leave, per
      distal: [0.07, 0.03, 0.05, 0.07, 0.03, 0.05]   # segment, from its contact-free
                                           # residual on the training seed: where lowered,
                                           # that residual stays within 64 % of floor plus
                                           # model-error bound at 1 kHz and 200 Hz
                                           # (benchmarks/residual_noise.py). The proximal
                                           # first mode carries the distal segment and is the
                                           # noisiest (docs/validation.md, "Residual floors
                                           # per segment")

policy:
  unit: N                                  # thresholds on the estimated contact force
  default_thresholds: {low: 4.0, high: 12.0}   # N: CONTACT and STOP levels (low chosen by
                                           # `crguard study detection --tune`)
  reaction: stop
  debounce_cycles: 3                       # at 200 Hz: 15 ms over a threshold
  release_cycles: 40                       # 0.2 s below the release level
  stale_limit_s: 0.05                      # the robot's default is 5 ms (robot.yaml); here the
                                           # simulated robot shares the CPUs with the loop and
                                           # other programs
  overrun_streak: 20                       # 20 consecutive late cycles (0.1 s) fail safe

api:
  host: 127.0.0.1
  port: 8080

recording:
  enabled: true
  directory: recordings
  decimation: 4                            # at 200 Hz: 50 Hz in the recording
  block_samples: 25
  part_s: 60.0                             # s per file and writer process: the writer's
                                           # memory grows while one process writes (~6.5 MB/min)

eventlog:
  path: null                               # each run's own log beside its recording:
                                           # recordings/crguard-<UTC time>.events.sqlite3

sim:
  scenario: ../scenarios/default.yaml      # contact at the distal 4th disk, t = 1 s to 2.5 s
