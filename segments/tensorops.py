"""Small-matrix products: fused multiply-and-sum when compiled, BLAS calls when eager.

Two layouts: :func:`mm`, :func:`mv`, :func:`tmv` take batch dims first and components last
(the public layout); :func:`mm_bl`, :func:`mv_bl`, :func:`tmv_bl` take components first and
batch dims last (the model's internal layout, see :func:`batch_last`).

Under ``torch.compile`` an explicit multiply-and-sum lets inductor fuse whole chains of the
3×3 and 6×n products of this model into one loop nest, where ``torch.matmul`` would call an
external batched GEMM per product (microseconds each, call overhead at these sizes). In eager
mode the broadcast form would materialize large intermediates at big batches, so there the
products go to ``torch.matmul``. Both give the same numbers to rounding. Ahead-of-time traces
(:mod:`.aot`) select the fused forms with :func:`fused_products`.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import torch
from torch.compiler import is_compiling as _dynamo_compiling

_TRACE = threading.local()


@contextlib.contextmanager
def fused_products() -> Iterator[None]:
    """Use the fused (compiled) product forms while tracing a graph outside dynamo."""
    prev = getattr(_TRACE, "on", False)
    _TRACE.on = True
    try:
        yield
    finally:
        _TRACE.on = prev


def is_compiling() -> bool:
    """True under ``torch.compile`` and inside :func:`fused_products` (ahead-of-time traces)."""
    return _dynamo_compiling() or getattr(_TRACE, "on", False)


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


# --- batch-last (component-first) layout ----------------------------------------------------
#
# The model's internals keep components first and batch dimensions last, in reversed order:
# a field that the public functions show as (B, K, 3, 3) is (3, 3, K, B) inside. The innermost
# (contiguous) dimension is then the state batch (with the nodes next to it), so compiled loops
# vectorize over states and nodes instead of over 3 or 6 components. Batch dimensions broadcast
# from the right, as numpy does; component dimensions lead.


def batch_last(x: torch.Tensor, comp: int) -> torch.Tensor:
    """View of ``x`` (*batch, *comp) as (*comp, *reversed(batch)); ``comp`` component dims."""
    d = x.dim()
    return x.permute(*range(d - comp, d), *range(d - comp - 1, -1, -1))


def batch_first(x: torch.Tensor, comp: int) -> torch.Tensor:
    """Inverse of :func:`batch_last` (a view): (*comp, *reversed(batch)) → (*batch, *comp)."""
    d = x.dim()
    return x.permute(*range(d - 1, comp - 1, -1), *range(comp))


def _pad_batch(x: torch.Tensor, comp: int, nb: int) -> torch.Tensor:
    """Insert singleton batch dims after the components so ``x`` has ``nb`` batch dims."""
    extra = nb - (x.dim() - comp)
    return x[(slice(None),) * comp + (None,) * extra] if extra > 0 else x


def _lead(x: torch.Tensor, comp: int) -> torch.Tensor:
    """(*comp, *batch) → (*batch, *comp) view for BLAS calls (batch order kept)."""
    return x.movedim(tuple(range(comp)), tuple(range(-comp, 0)))


def _trail(x: torch.Tensor, comp: int) -> torch.Tensor:
    return x.movedim(tuple(range(-comp, 0)), tuple(range(comp)))


def mm_bl(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for (i, k, ...) × (k, j, ...), batch dims last (broadcast from the right)."""
    if is_compiling():
        nb = max(a.dim(), b.dim()) - 2
        return (_pad_batch(a, 2, nb).unsqueeze(2) * _pad_batch(b, 2, nb).unsqueeze(0)).sum(1)
    a, b = _promote(a, b)
    return _trail(torch.matmul(_lead(a, 2), _lead(b, 2)), 2)


def mv_bl(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``a @ v`` for (i, k, ...) × (k, ...), batch dims last."""
    if is_compiling():
        nb = max(a.dim() - 2, v.dim() - 1)
        return (_pad_batch(a, 2, nb) * _pad_batch(v, 1, nb).unsqueeze(0)).sum(1)
    a, v = _promote(a, v)
    return _trail(torch.matmul(_lead(a, 2), _lead(v, 1).unsqueeze(-1)).squeeze(-1), 1)


def tmv_bl(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``aᵀ @ v`` for (k, i, ...) × (k, ...), batch dims last."""
    return mv_bl(a.transpose(0, 1), v)
