"""Registry: entry points merged over built-ins, lazy import, typed errors naming what's missing."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import EntryPoint

import pytest

from crguard.configs import plugins
from crguard.estimators import registry
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.registry import (
    EstimatorImportError,
    EstimatorNotFoundError,
    available_estimators,
    create_estimator,
    resolve_estimator,
)


def test_entry_points_declared() -> None:
    table = available_estimators()
    assert table["gmo"] == "crguard.estimators.gmo:MomentumObserver"
    assert table["jfd"] == "crguard.estimators.jfd:JointForceDeviation"


def test_resolve_and_create(robot) -> None:  # type: ignore[no-untyped-def]
    assert resolve_estimator("gmo") is MomentumObserver
    est = create_estimator("gmo", robot, ["proximal", "distal"], {"gain_per_s": 10.0})
    assert est.n_segments == 2 and est.segment_names == ["proximal", "distal"]


def test_unknown_name() -> None:
    with pytest.raises(EstimatorNotFoundError, match="no estimator named 'nope'.*gmo"):
        resolve_estimator("nope")


def test_missing_module_named(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A registered plugin whose module is absent (e.g. skin_fusion before it ships) fails
    with an error naming the module."""
    monkeypatch.setattr(plugins, "entry_points", lambda group: [EntryPoint(
        "ghost", "crguard.estimators.no_such_module:Ghost", group)])
    with pytest.raises(EstimatorImportError, match="crguard.estimators.no_such_module"):
        resolve_estimator("ghost")
    assert "ghost" not in registry.importable_estimators()


def test_skin_fusion_entry_point_reports_clearly() -> None:
    if "skin_fusion" not in available_estimators():
        pytest.skip("skin_fusion is not registered in this environment")
    try:
        cls = resolve_estimator("skin_fusion")
    except EstimatorImportError as exc:
        assert "crguard.estimators.skin_fusion" in str(exc)
    else:
        assert cls.name


def test_not_an_estimator(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(plugins, "entry_points", lambda group: [EntryPoint(
        "bad", "crguard.estimators.config:GmoConfig", group)])
    with pytest.raises(EstimatorImportError, match="not a crguard.estimators.base.Estimator"):
        resolve_estimator("bad")


def test_lazy_import() -> None:
    """Importing the package and listing the registry imports no plugin module (or torch)."""
    code = ("import sys, crguard.estimators.registry as r; r.available_estimators(); "
            "bad = [m for m in ('crguard.estimators.gmo', 'crguard.estimators.jfd', "
            "'crguard.estimators.wrench') if m in sys.modules]; print(bad); assert not bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
