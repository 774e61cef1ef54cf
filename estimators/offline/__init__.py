"""crguard.estimators.offline: the estimators run over whole logs and simulated batches.

- `replay`: `crguard replay` (a logged series through the estimators, thresholds and wrench);
  `replay_input`: its CSV reader and checks; `replay_output`: its detection, localization and
  output CSV;
- `series`: the batched model evaluation a replay's estimators step on;
- `studies`, `study_uncertainty`, `study_multisegment`: `crguard study` (the paper's
  uncertainty, noise and localization studies; the two-segment study); `study_common`: what
  the studies share;
- `scenarios`: batched simulated contact runs with the true generalized force;
- `signal_noise`: the white-noise estimate a replay and the calibration fit share.
"""
