"""Chebyshev modal basis of the curvature (docs/model.md §1) and its closed-form integrals.

``u_x(s) = ψ(s)ᵀ q_x``, ``u_y(s) = ψ(s)ᵀ q_y`` with ``ψ_k(s) = T_k(2s/L − 1)``. Modal
coefficients are curvatures in 1/m; arc lengths in m. NumPy only: everything here is evaluated
once at build time.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import chebyshev as C


def psi(s: np.ndarray, length: float, n_modes: int) -> np.ndarray:
    """Basis values ``ψ(s)``, shape ``s.shape + (n_modes,)``."""
    sigma = 2.0 * np.asarray(s, dtype=float) / length - 1.0
    return np.stack([C.chebval(sigma, np.eye(n_modes)[k]) for k in range(n_modes)], axis=-1)


def psi_integral(s_a: float, s_b: float, length: float, n_modes: int) -> np.ndarray:
    """``∫_{s_a}^{s_b} ψ(s) ds`` in closed form, shape ``(n_modes,)``."""
    out = np.empty(n_modes)
    sa, sb = 2.0 * s_a / length - 1.0, 2.0 * s_b / length - 1.0
    for k in range(n_modes):
        antideriv = C.chebint(np.eye(n_modes)[k])
        out[k] = 0.5 * length * (C.chebval(sb, antideriv) - C.chebval(sa, antideriv))
    return out


def cable_row(angle: float, radius: float, s_a: float, s_b: float, length: float,
              n_modes: int) -> np.ndarray:
    """Row ``a`` with ``Δℓ = aᵀ q`` for a cable at (angle rad, radius m) from s_a to s_b (§3)."""
    integral = psi_integral(s_a, s_b, length, n_modes)
    return radius * np.concatenate([np.sin(angle) * integral, -np.cos(angle) * integral])
