"""Ahead-of-time compiled model functions: trace, export, AOTInductor package, disk cache.

``torch.compile`` runs a compiled graph behind dynamo's guards and AOTAutograd's Python
wrappers. At the sizes of one real-time cycle that overhead is a large part of the call:
about 120 µs of the ~320 µs two-segment cycle on one core of a 2-core x86 machine (198 µs as a
package; both timed in interleaved rounds by ``benchmarks/bench_dynamics.py``). An
AOTInductor package runs the same
inductor kernel from C++ with the model parameters embedded as constants, so the Python side
of a call is one ``loader.run``.

Build: :func:`compile_function` traces the function into an aten graph (``make_fx``, with the
fused product forms of :mod:`.tensorops` switched on), keys it by the graph's code, its
constants, the example inputs' layout, the torch version and the inductor options, and loads
the package for that key from the cache directory, compiling it first when it is missing.
Changing the model, the parameters, the batch size or torch gives a new key; a cached package
never runs a graph other than the one just traced. Run: the returned callable takes tensors of
the example inputs' shapes and allocates only its outputs.

The cache lives in ``$CRGUARD_CACHE_DIR`` (default ``$XDG_CACHE_HOME/crguard`` or
``~/.cache/crguard``), under ``aoti/``. A robot computer compiles once (minutes, at its first
start-up) and later start-ups load the package in seconds.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from .tensorops import fused_products

log = logging.getLogger(__name__)

#: inductor options for the packages (see ``evaluator._COMPILE_OPTIONS`` for the reasons)
AOT_OPTIONS: dict[str, Any] = {"memory_planning": True, "realize_acc_reads_threshold": 64}

#: up to this batch the intermediates go into one planned pool per call; above it the pool
#: outgrows what malloc recycles and each call pays fresh pages. Measured on the distal cycle,
#: one core, per state: batch 2 → 91 µs planned, 117 µs unplanned; batch 128 → 19 µs planned
#: (21 µs with outliers), 17 µs unplanned.
PLANNED_MAX_BATCH = 16


def options_for_batch(batch: int) -> dict[str, Any]:
    """:data:`AOT_OPTIONS`, without memory planning above :data:`PLANNED_MAX_BATCH`."""
    opts = dict(AOT_OPTIONS)
    if batch > PLANNED_MAX_BATCH:
        opts.pop("memory_planning")
    return opts


def cache_dir() -> Path:
    """Where compiled packages are kept (created on first use)."""
    env = os.environ.get("CRGUARD_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "crguard"


def _quiet_torch_internals() -> None:
    """Inside ``catch_warnings``: torch's own deprecation notices from tracing and export
    (pytree specs, ``torch.jit.script_method`` at import) concern torch, not this package."""
    warnings.simplefilter("ignore", FutureWarning)
    warnings.simplefilter("ignore", DeprecationWarning)


def _graph_key(gm: torch.fx.GraphModule, examples: Sequence[torch.Tensor],
               options: dict[str, Any]) -> str:
    h = hashlib.sha256()
    h.update(torch.__version__.encode())
    h.update(repr(sorted(options.items())).encode())
    h.update(gm.code.encode())
    for x in examples:
        h.update(f"{x.dtype}{tuple(x.shape)}{x.stride()}{x.device.type}".encode())
    for name, buf in sorted(gm.named_buffers()) + sorted(
            (k, v) for k, v in vars(gm).items() if isinstance(v, torch.Tensor)):
        t = buf.detach().cpu().contiguous()
        h.update(f"{name}{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:24]


class CompiledFunction:
    """One AOTInductor package: call it like the traced function (tensors in, tensors out)."""

    def __init__(self, path: Path, examples: Sequence[torch.Tensor], single: bool,
                 seconds: float, cached: bool) -> None:
        self.path = path
        self.single = single  # the traced function returned one tensor, not a tuple
        self.build_s = seconds
        self.from_cache = cached
        self._layout = [(x.dtype, x.shape, x.device) for x in examples]
        self._run = torch._inductor.aoti_load_package(str(path)).loader.run

    def __call__(self, *args: torch.Tensor) -> Any:
        # the package reads raw buffers: a wrong dtype, shape or device would be misread, not
        # refused, and a strided view would be read as if it were contiguous
        if len(args) != len(self._layout):
            raise TypeError(f"{self.path.name} takes {len(self._layout)} tensors, not {len(args)}")
        for i, (a, (dtype, shape, device)) in enumerate(zip(args, self._layout, strict=True)):
            if a.dtype != dtype or a.shape != shape or a.device != device:
                raise ValueError(
                    f"{self.path.name}: argument {i} is {a.dtype} {tuple(a.shape)} on "
                    f"{a.device}; the package was built for {dtype} {tuple(shape)} on {device}")
        out = self._run([a if a.is_contiguous() else a.contiguous() for a in args])
        return out[0] if self.single else tuple(out)


def compile_function(fn: Callable[..., Any], examples: Sequence[torch.Tensor], name: str,
                     options: dict[str, Any] | None = None,
                     directory: Path | None = None) -> CompiledFunction:
    """Trace ``fn`` at ``examples`` and return its AOTInductor package, compiled or cached.

    ``fn`` must be a pure function of its tensor arguments (parameters are closed over and
    become constants of the package) returning a tensor or a tuple of tensors.
    """
    from torch.fx.experimental.proxy_tensor import make_fx

    t0 = time.perf_counter()
    examples = [x.contiguous() for x in examples]
    opts = dict(AOT_OPTIONS if options is None else options)
    with torch.no_grad(), fused_products(), warnings.catch_warnings():
        _quiet_torch_internals()
        gm = make_fx(fn)(*examples)
    single = isinstance(gm.graph.output_node().args[0], torch.fx.Node)
    key = _graph_key(gm, examples, opts)
    root = (cache_dir() if directory is None else directory) / "aoti"
    path = root / f"{name}-{key}.pt2"
    if path.is_file():
        try:
            return CompiledFunction(path, examples, single, time.perf_counter() - t0, True)
        except Exception as exc:  # a damaged file (disk, copy, kill mid-write elsewhere)
            log.warning("cached model package %s does not load (%s); compiling it again",
                        path, exc)
            path.unlink(missing_ok=True)
    _build_package(gm, examples, name, opts, root, path)
    return CompiledFunction(path, examples, single, time.perf_counter() - t0, False)


def _build_package(gm: torch.fx.GraphModule, examples: Sequence[torch.Tensor], name: str,
                   opts: dict[str, Any], root: Path, path: Path) -> None:
    """Export ``gm`` and compile it into ``path`` (atomically: a temporary file, then rename)."""
    root.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        _quiet_torch_internals()
        ep = torch.export.export(gm, tuple(examples), strict=False)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}-", suffix=".pt2", dir=root)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            _quiet_torch_internals()
            torch._inductor.aoti_compile_and_package(ep, package_path=tmp,
                                                     inductor_configs=opts)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; the service may run as another user
        os.replace(tmp, path)  # atomic: a concurrent reader sees a whole package or none
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class LazyCompiled:
    """Compiles ``fn`` at its first call, with that call's tensors as the examples."""

    def __init__(self, fn: Callable[..., Any], name: str,
                 options: dict[str, Any] | None = None) -> None:
        self.fn = fn
        self.name = name
        self.options = options
        self.compiled: CompiledFunction | None = None

    def __call__(self, *args: torch.Tensor) -> Any:
        if self.compiled is None:
            self.compiled = compile_function(self.fn, args, self.name, self.options)
        return self.compiled(*args)
