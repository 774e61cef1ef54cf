"""Ahead-of-time compiled model functions: trace, export, AOTInductor package, disk cache.

``torch.compile`` runs a compiled graph behind dynamo's guards and AOTAutograd's Python
wrappers. At the sizes of one real-time cycle that overhead is a large part of the call
(``benchmarks/bench_dynamics.py`` times both forms; docs/performance.md, "Model evaluation",
has the figures). An AOTInductor package runs the same
inductor kernel from C++ with the model parameters embedded as constants, so the Python side
of a call is one ``loader.run``.

Build: :func:`compile_function` traces the function into an aten graph (``make_fx``, with the
fused product forms of :mod:`.tensorops` switched on), keys it by the graph's code, its
constants, the example inputs' layout, the torch version and the inductor options, and loads
the package for that key from the cache directory, compiling it first when it is missing.
Changing the model, the parameters, the batch size or torch gives a new key. Run: the returned
callable takes tensors of the example inputs' shapes and allocates only its outputs.

Tracing costs seconds, many times what loading the package costs (docs/performance.md,
"Start-up and pauses"), so each traced package also gets a *source key*:
a digest of what the trace is a function of — the Python source of the function's packages
(every ``.py`` file beside its module and beside this one), its code object, the values it
closes over (tensors byte for byte, dataclasses, scalars, nested functions), its defaults, the
example layout, torch's version and default dtype and the inductor options. A later build with
the same source key loads the package the earlier trace named without tracing again. A
closure holding a value this cannot digest (:func:`source_key` returns None) is traced every
time, as is everything when ``CRGUARD_AOT_ALWAYS_TRACE=1``.

The cache lives in ``$CRGUARD_CACHE_DIR`` (default ``$XDG_CACHE_HOME/crguard`` or
``~/.cache/crguard``), under ``aoti/``. A robot computer compiles once (minutes, at its first
start-up) and later start-ups load the package in seconds.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import logging
import os
import sys
import tempfile
import time
import types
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
#: outgrows what malloc recycles and each call pays fresh pages: on the distal cycle planning
#: is clearly cheaper at small batches and slightly dearer at large ones.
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


class _NoKey(Exception):
    """A value in the function's closure that the source key cannot digest."""


@functools.cache
def _package_source(directory: Path) -> bytes:
    """Digest of every ``.py`` file directly in ``directory`` (names and contents)."""
    h = hashlib.sha256()
    for f in sorted(directory.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.digest()


def _feed(h: Any, obj: Any, dirs: set[Path], depth: int = 0) -> None:
    """Add ``obj`` to the digest ``h``; the directories of functions met go into ``dirs``."""
    if depth > 32:
        raise _NoKey("nested too deeply")
    h.update(type(obj).__qualname__.encode())
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes, enum.Enum)):
        h.update(repr(obj).encode())
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"{t.dtype}{tuple(t.shape)}{obj.device.type}{obj.requires_grad}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, (tuple, list)):
        h.update(str(len(obj)).encode())
        for x in obj:
            _feed(h, x, dirs, depth + 1)
    elif isinstance(obj, dict):
        h.update(str(len(obj)).encode())
        for k in sorted(obj, key=repr):
            _feed(h, k, dirs, depth + 1)
            _feed(h, obj[k], dirs, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__module__.encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _feed(h, getattr(obj, f.name), dirs, depth + 1)
    elif isinstance(obj, types.FunctionType):
        module = sys.modules.get(obj.__module__)
        file = getattr(module, "__file__", None)
        if file is None:
            raise _NoKey(f"function {obj.__qualname__} has no source file")
        dirs.add(Path(file).resolve().parent)
        h.update(f"{obj.__module__}.{obj.__qualname__}".encode())
        _feed_code(h, obj.__code__)
        _feed(h, obj.__defaults__, dirs, depth + 1)
        _feed(h, obj.__kwdefaults__, dirs, depth + 1)
        for cell in obj.__closure__ or ():
            try:
                value = cell.cell_contents
            except ValueError:  # a cell not yet filled
                raise _NoKey("empty closure cell") from None
            _feed(h, value, dirs, depth + 1)
    elif isinstance(obj, types.ModuleType):
        h.update(obj.__name__.encode())
    else:
        raise _NoKey(f"a {type(obj).__qualname__} in the closure")


def _feed_code(h: Any, code: types.CodeType) -> None:
    h.update(code.co_code)
    h.update(repr(code.co_names).encode())
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            _feed_code(h, c)
        else:
            h.update(repr(c).encode())


def source_key(fn: Callable[..., Any], examples: Sequence[torch.Tensor],
               options: dict[str, Any]) -> str | None:
    """The digest of what tracing ``fn`` at ``examples`` depends on (module docstring), or
    None when its closure holds a value that cannot be digested."""
    h = hashlib.sha256()
    h.update(f"{torch.__version__}{torch.get_default_dtype()}".encode())
    h.update(repr(sorted(options.items())).encode())
    for x in examples:
        h.update(f"{x.dtype}{tuple(x.shape)}{x.stride()}{x.device.type}".encode())
    dirs = {Path(__file__).resolve().parent}
    try:
        _feed(h, fn, dirs)
    except _NoKey as exc:
        log.debug("no source key for %s: %s", getattr(fn, "__qualname__", fn), exc)
        return None
    for d in sorted(dirs):
        h.update(str(d).encode())
        h.update(_package_source(d))
    return h.hexdigest()[:24]


class CompiledFunction:
    """One AOTInductor package: call it like the traced function (tensors in, tensors out)."""

    def __init__(self, path: Path, examples: Sequence[torch.Tensor], single: bool,
                 seconds: float, cached: bool, traced: bool = True) -> None:
        self.path = path
        self.single = single  # the traced function returned one tensor, not a tuple
        self.build_s = seconds
        self.from_cache = cached
        self.traced = traced  # False: found by its source key, without tracing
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
    root = (cache_dir() if directory is None else directory) / "aoti"
    src = None if os.environ.get("CRGUARD_AOT_ALWAYS_TRACE") == "1" else source_key(
        fn, examples, opts)
    index = None if src is None else root / f"{name}-src-{src}.key"
    if index is not None and index.is_file():
        try:
            key, kind = index.read_text().split()
            return CompiledFunction(root / f"{name}-{key}.pt2", examples, kind == "single",
                                    time.perf_counter() - t0, True, traced=False)
        except Exception as exc:  # no package under that name, a damaged index or package
            log.info("source key of %s does not lead to a loadable package (%s); tracing",
                     name, exc)
    with torch.no_grad(), fused_products(), warnings.catch_warnings():
        _quiet_torch_internals()
        gm = make_fx(fn)(*examples)
    single = isinstance(gm.graph.output_node().args[0], torch.fx.Node)
    key = _graph_key(gm, examples, opts)
    path = root / f"{name}-{key}.pt2"
    compiled = None
    if path.is_file():
        try:
            compiled = CompiledFunction(path, examples, single, time.perf_counter() - t0, True)
        except Exception as exc:  # a damaged file (disk, copy, kill mid-write elsewhere)
            log.warning("cached model package %s does not load (%s); compiling it again",
                        path, exc)
            path.unlink(missing_ok=True)
    if compiled is None:
        _build_package(gm, examples, name, opts, root, path)
        compiled = CompiledFunction(path, examples, single, time.perf_counter() - t0, False)
    if index is not None:
        _write_atomic(index, f"{key} {'single' if single else 'tuple'}\n")
    return compiled


def is_cached(fn: Callable[..., Any], examples: Sequence[torch.Tensor], name: str,
              options: dict[str, Any] | None = None, directory: Path | None = None) -> bool:
    """Whether :func:`compile_function` would load ``fn``'s package at ``examples`` from the
    cache by its source key (no trace, no build): its index and the package it names are
    there. False where ``fn`` has no source key (it would be traced to find out)."""
    if os.environ.get("CRGUARD_AOT_ALWAYS_TRACE") == "1":
        return False
    opts = dict(AOT_OPTIONS if options is None else options)
    src = source_key(fn, [x.contiguous() for x in examples], opts)
    if src is None:
        return False
    root = (cache_dir() if directory is None else directory) / "aoti"
    index = root / f"{name}-src-{src}.key"
    try:
        key = index.read_text().split()[0]
    except (OSError, IndexError):
        return False
    return (root / f"{name}-{key}.pt2").is_file()


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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

    def is_cached(self, *examples: torch.Tensor) -> bool:
        """Whether the first call with tensors like ``examples`` would load the package
        from the cache without building it (True once compiled)."""
        return self.compiled is not None or is_cached(self.fn, examples, self.name,
                                                      self.options)
