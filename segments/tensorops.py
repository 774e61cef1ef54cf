"""Small-matrix products written as broadcast multiply-and-sum.

For the 3×3 and 6×n blocks of this model, an explicit multiply-and-sum lets ``torch.compile``
fuse whole chains into one loop nest, where ``torch.matmul`` would call an external batched
GEMM per product (microseconds each, dominated by call overhead at these sizes).
"""

from __future__ import annotations

import torch


def mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for (..., i, k) × (..., k, j), broadcasting leading dims."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``a @ v`` for (..., i, k) × (..., k)."""
    return (a * v.unsqueeze(-2)).sum(-1)


def tmv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``aᵀ @ v`` for (..., k, i) × (..., k)."""
    return (a * v.unsqueeze(-1)).sum(-2)


def cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Cross product along ``dim`` (3 entries), broadcasting."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=dim)
