"""crguard.estimators.offline: the estimators run over whole logs and simulated batches.

- `replay`: `crguard replay` (a logged series through the estimators, thresholds and wrench);
- `series`: the batched model evaluation a replay's estimators step on;
- `studies`, `study_multisegment`: `crguard study` (the paper's uncertainty, noise and
  localization studies; the two-segment study);
- `scenarios`: batched simulated contact runs with the true generalized force;
- `signal_noise`: the white-noise estimate a replay and the calibration fit share.
"""
