"""White-noise level of a logged signal, read from the log itself.

White noise of standard deviation σ on samples ``x_k`` gives second differences
``Δ²x_k = x_{k+1} − 2x_k + x_{k−1}`` of variance 6σ², while a smooth signal's own second
differences are ``ẍ·dt²``, small at a sensor's rate. Their median absolute deviation
(× 1.4826 for a normal law) ignores bursts of the signal's fast content, such as a PD-driven
torque while the robot moves fast, which a plain standard deviation would read as noise.
"""

from __future__ import annotations

import math

import numpy as np

#: the median absolute deviation of a normal law, in standard deviations
_MAD_TO_STD = 1.482602218505602


def white_noise_std(x: np.ndarray) -> np.ndarray:
    """σ per column of a record (T, m) (T ≥ 3), in the record's unit."""
    d2 = np.diff(x, n=2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return np.asarray(_MAD_TO_STD * mad / math.sqrt(6.0))
