"""Ahead-of-time compiled model functions (segments/aot.py) against the eager model.

Packages compile into a per-test directory except the coupled-chain evaluator, which uses the
default cache: it is the graph the service compiles, so the service tests later load it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from crguard.segments import dynamics as dyn
from crguard.segments import load_robot
from crguard.segments.aot import compile_function
from crguard.segments.evaluator import Evaluator, _geometry

F64 = torch.float64
REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"


@pytest.fixture(scope="module")
def robot():
    return load_robot(REFERENCE)


def _gravity_fn(p):
    def fn(q: torch.Tensor) -> torch.Tensor:
        return dyn.gravity_from_kinematics(p, dyn.kinematics(p, q))

    return fn


def _states(b: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (2 * (2 * torch.rand(b, n, generator=g, dtype=F64) - 1),
            2 * torch.rand(b, n, generator=g, dtype=F64) - 1)


def test_package_equals_eager_is_cached_and_refuses_other_layouts(robot, tmp_path):
    p = robot.segments["distal"].params
    q, _ = _states(3, 6, seed=1)
    first = compile_function(_gravity_fn(p), [q], "gravity", directory=tmp_path)
    assert not first.from_cache and first.path.is_file()
    ref = dyn.gravity_from_kinematics(p, dyn.kinematics(p, q))
    q2, _ = _states(3, 6, seed=2)
    for x in (q, q2):  # the package is a function of its input, not a recording of one call
        expect = dyn.gravity_from_kinematics(p, dyn.kinematics(p, x))
        assert torch.allclose(first(x), expect, rtol=1e-12, atol=1e-12)
    # a strided view is read as the values it shows
    wide = torch.zeros(3, 12, dtype=F64)
    wide[:, ::2] = q
    assert torch.allclose(first(wide[:, ::2]), ref, rtol=1e-12, atol=1e-12)

    again = compile_function(_gravity_fn(p), [q], "gravity", directory=tmp_path)
    assert again.from_cache and again.path == first.path
    assert torch.equal(again(q), first(q))

    # another parameter value is another graph: a new package, never the cached one
    heavier = dataclasses.replace(p, node_mass=2 * p.node_mass, node_mass_com=2 * p.node_mass_com)
    other = compile_function(_gravity_fn(heavier), [q], "gravity", directory=tmp_path)
    assert not other.from_cache and other.path != first.path
    assert torch.allclose(other(q), 2 * ref, rtol=1e-12, atol=1e-12)

    # a damaged cached file is compiled again, not loaded (and not a start-up failure)
    first.path.write_bytes(b"not a package")
    rebuilt = compile_function(_gravity_fn(p), [q], "gravity", directory=tmp_path)
    assert not rebuilt.from_cache and rebuilt.path == first.path
    assert torch.allclose(rebuilt(q), ref, rtol=1e-12, atol=1e-12)

    with pytest.raises(ValueError, match="built for torch.float64"):
        first(q.float())
    with pytest.raises(ValueError, match=r"\(3, 6\)"):
        first(q[:2])
    with pytest.raises(TypeError, match="takes 1 tensors"):
        first(q, q)


def test_aot_chain_evaluator_equals_eager_with_geometry(robot):
    """The service's default model path: the coupled chain, batch 1, frames and disk Jacobians
    from the same package, against the eager chain model."""
    chain = robot.chain()
    n, caps = chain.n_coords, int(chain.capstan_jac.shape[-2])
    aot = Evaluator(chain, 1, compile=True, geometry=True)
    assert aot.backend == "aot"
    aot.warm_up()
    eager = Evaluator(chain, 1, compile=False)
    for seed in (3, 4):
        q, qd = _states(1, n, seed)
        tau = 0.5 * torch.ones(1, caps, dtype=F64)
        got, ref = aot.cycle(q, qd, tau), eager.cycle(q, qd, tau)
        pairs = list(zip(got[:5] + (got.actuation,), ref[:5] + (ref.actuation,), strict=True))
        pairs += list(zip(got.friction[:3], ref.friction[:3], strict=True))
        for x, y in pairs:
            scale = max(float(y.abs().max()), 1e-9)
            assert torch.allclose(x, y, rtol=1e-10, atol=1e-11 * scale)
        assert torch.equal(got.friction.slack, ref.friction.slack)
        geo = aot.last_geometry
        assert geo is not None
        for x, y in zip(geo, _geometry(chain, q), strict=True):
            assert torch.allclose(x, y, rtol=1e-10, atol=1e-12)
    assert math.isfinite(aot.warmup_s)


def test_source_key_finds_the_package_without_tracing_and_follows_the_parameters(
        robot, tmp_path, monkeypatch):
    """A second build of the same function, closure and inputs loads the package the first
    trace named, without tracing (tracing is seconds, loading a fraction); other parameters
    or another input layout are another key; a closure value that cannot be digested, or
    CRGUARD_AOT_ALWAYS_TRACE=1, traces every time."""
    from torch.fx.experimental import proxy_tensor

    from crguard.segments import aot

    p = robot.segments["distal"].params

    def stiff(params):
        def fn(x: torch.Tensor) -> torch.Tensor:
            return x @ params.stiffness[0]

        return fn

    q, _ = _states(3, 6, seed=1)
    assert not aot.is_cached(stiff(p), [q], "stiff", directory=tmp_path)
    first = compile_function(stiff(p), [q], "stiff", directory=tmp_path)
    assert first.traced and not first.from_cache
    key = aot.source_key(stiff(p), [q], aot.AOT_OPTIONS)
    assert key is not None and (tmp_path / "aoti" / f"stiff-src-{key}.key").is_file()
    # what a replay asks before it chooses the compiled path: found without a trace
    assert aot.is_cached(stiff(p), [q], "stiff", directory=tmp_path)
    assert not aot.is_cached(stiff(p), [q[:2]], "stiff", directory=tmp_path)

    traces = []
    real = proxy_tensor.make_fx

    def counting(*args, **kwargs):
        traces.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(proxy_tensor, "make_fx", counting)
    again = compile_function(stiff(p), [q], "stiff", directory=tmp_path)
    assert not again.traced and again.from_cache and again.path == first.path
    assert not traces
    assert torch.allclose(again(q), q @ p.stiffness[0], rtol=1e-13, atol=1e-15)

    # parameters closed over byte for byte: one ulp in one node mass is another key (the
    # function never reads it: the key covers the whole closure, not what the graph uses)
    nudged = p.node_mass.clone()
    nudged[0, 3] = torch.nextafter(nudged[0, 3], torch.tensor(1.0, dtype=F64))
    assert aot.source_key(stiff(dataclasses.replace(p, node_mass=nudged)), [q],
                          aot.AOT_OPTIONS) not in (None, key)
    q4, _ = _states(4, 6, seed=1)  # another batch is another layout
    assert aot.source_key(stiff(p), [q4], aot.AOT_OPTIONS) not in (None, key)
    assert aot.source_key(stiff(p), [q], {"memory_planning": False}) not in (None, key)
    opaque = object()  # a value the key cannot digest: no key, so traced every time

    def with_opaque(x: torch.Tensor) -> torch.Tensor:
        assert opaque is not None
        return x @ p.stiffness[0]

    assert aot.source_key(with_opaque, [q], aot.AOT_OPTIONS) is None
    assert not aot.is_cached(with_opaque, [q], "stiff", directory=tmp_path)
    monkeypatch.setenv("CRGUARD_AOT_ALWAYS_TRACE", "1")
    forced = compile_function(stiff(p), [q], "stiff", directory=tmp_path)
    assert forced.traced and forced.from_cache and forced.path == first.path
    assert len(traces) == 1
    monkeypatch.delenv("CRGUARD_AOT_ALWAYS_TRACE")
    # an index that names a package that is gone: traced and compiled again, not a failure
    first.path.unlink()
    assert not aot.is_cached(stiff(p), [q], "stiff", directory=tmp_path)
    rebuilt = compile_function(stiff(p), [q], "stiff", directory=tmp_path)
    assert rebuilt.traced and not rebuilt.from_cache and rebuilt.path == first.path
    assert torch.allclose(rebuilt(q), q @ p.stiffness[0], rtol=1e-13, atol=1e-15)
