"""Small-matrix products: fused multiply-and-sum when compiled, BLAS calls when eager.

Under ``torch.compile`` an explicit multiply-and-sum lets inductor fuse whole chains of the
3×3 and 6×n products of this model into one loop nest, where ``torch.matmul`` would call an
external batched GEMM per product (microseconds each, call overhead at these sizes). In eager
mode the broadcast form would materialize large intermediates at big batches, so there the
products go to ``torch.matmul``. Both give the same numbers to rounding.
"""

from __future__ import annotations

import torch
from torch.compiler import is_compiling


def _promote(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """matmul does not promote dtypes (real parameters × complex-step states)."""
    if a.dtype == b.dtype:
        return a, b
    t = torch.promote_types(a.dtype, b.dtype)
    return a.to(t), b.to(t)


def mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for (..., i, k) × (..., k, j), broadcasting leading dims."""
    if is_compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return torch.matmul(*_promote(a, b))


def mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``a @ v`` for (..., i, k) × (..., k)."""
    if is_compiling():
        return (a * v.unsqueeze(-2)).sum(-1)
    a, v = _promote(a, v)
    return torch.matmul(a, v.unsqueeze(-1)).squeeze(-1)


def tmv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``aᵀ @ v`` for (..., k, i) × (..., k)."""
    if is_compiling():
        return (a * v.unsqueeze(-1)).sum(-2)
    a, v = _promote(a, v)
    return torch.matmul(a.transpose(-1, -2), v.unsqueeze(-1)).squeeze(-1)


def cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Cross product along ``dim`` (3 entries), broadcasting."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=dim)
