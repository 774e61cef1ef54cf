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
