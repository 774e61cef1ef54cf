"""Capstan Jacobian, string-encoder rows and shape sensing (docs/model.md §3).

Readings are ``[string length changes (m) …, capstan angles (rad) …]``; the solve ``A q = b``
uses a pseudo-inverse built once (``A`` is constant for a torsion-free, constant-pitch segment).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from .basis import cable_row

if TYPE_CHECKING:
    from .config import SegmentConfig


def capstan_jacobian(cfg: SegmentConfig) -> np.ndarray:
    """``J_θ`` (2×n): ``θ = J_θ q``, capstan angles in rad."""
    t = cfg.tendons
    rows = [
        -(t.legs_per_side * t.pitch_radius_m / t.capstan_radius_m)
        * cable_row(math.radians(a), 1.0, 0.0, cfg.length_m, cfg.length_m, cfg.n_modes)
        for a in t.loop_angles_deg
    ]
    return np.stack(rows)


def string_rows(cfg: SegmentConfig) -> np.ndarray:
    """Rows (n_strings×n) mapping ``q`` to string length changes, m."""
    rows = [
        cable_row(math.radians(e.angle_deg), e.radius_m, cfg.disks[e.from_disk - 1].s_m,
                  cfg.length_m, cfg.length_m, cfg.n_modes)
        for e in cfg.string_encoders
    ]
    return np.stack(rows) if rows else np.zeros((0, 2 * cfg.n_modes))


def sensing_matrix(cfg: SegmentConfig) -> np.ndarray:
    """Stacked ``A`` = [string rows; capstan Jacobian]."""
    return np.concatenate([string_rows(cfg), capstan_jacobian(cfg)], axis=0)


class ShapeSensor:
    """Readings → modal coefficients by least squares with a precomputed pseudo-inverse.

    ``weights`` (per reading, 1/σ) make it a weighted least squares when the sensors differ in
    noise: motor encoders resolve the capstan angle far more finely than the string encoders.
    """

    def __init__(self, cfg: SegmentConfig, weights: np.ndarray | None = None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> None:
        a = sensing_matrix(cfg)
        w = np.ones(a.shape[0]) if weights is None else np.asarray(weights, dtype=float)
        aw = a * w[:, None]
        self.matrix = a
        self.condition_number = float(np.linalg.cond(a))
        self.n_strings = len(cfg.string_encoders)
        pinv = np.linalg.pinv(aw) * w[None, :]  # q = pinv_w b
        self._pinv = torch.as_tensor(pinv, dtype=dtype, device=device)
        self._a = torch.as_tensor(a, dtype=dtype, device=device)

    def readings(self, q: torch.Tensor) -> torch.Tensor:
        """Ideal readings for modal coefficients ``q`` (…, n) → (…, n_strings + 2)."""
        return q @ self._a.T

    def solve(self, readings: torch.Tensor) -> torch.Tensor:
        """Modal coefficients (…, n) from readings (…, n_strings + 2)."""
        return readings @ self._pinv.T
