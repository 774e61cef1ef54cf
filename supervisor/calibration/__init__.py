"""Calibration from a chirp (docs/model.md §13, the paper's §10): ``crguard chirp`` writes the
excitation, ``crguard calibrate`` fits the robot file's stiffness, friction and masses to a
recording of it and writes a config overlay."""
