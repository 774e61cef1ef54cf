# Skin and model disagree: the real contact on the distal 4th disk (from t = 1 s, [20, −15] N)
# is not seen by that disk's skin (stuck off), while the distal 2nd disk's skin reports a
# phantom contact from 1.5 s to 2.5 s (stuck on, 12 N) with nothing there. A fusion estimator
# must trust the momentum observer where they disagree, and flag the skin.
scenario:
  name: skin_disagree
  description: distal disk 4 contact unseen by its skin; phantom skin contact on distal disk 2
  duration_s: 3.0
  seed: 4
  contacts:
    - {segment: distal, disk: 4, force_n: [20.0, -15.0], kind: step, start_s: 1.0}
  skin:
    latency_s: 0.005
    faults:
      - {segment: distal, disk: 4, mode: stuck_off, start_s: 0.0}
      - {segment: distal, disk: 2, mode: stuck_on, start_s: 1.5, end_s: 2.5, stuck_force_n: 12.0}
