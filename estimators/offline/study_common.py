"""What the batched studies (:mod:`.studies`, :mod:`.study_uncertainty`) share: their result
type and CSV writer, the default robot, the GMO on a shared rigid-body model and the stepping
of an estimator over a batch of runs."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from crguard.configs import shipped
from crguard.segments import Robot, SegmentParams, load_robot
from crguard.segments import dynamics as dyn
from crguard.segments.evaluator import Evaluator
from crguard.segments.tensorops import tmv

from ..gmo import MomentumObserver
from ..jfd import RigidBodyModel
from ..model_terms import ObserverTerms, combine_terms

#: the robot a study runs on when none is given
DEFAULT_ROBOT = shipped("robots", "reference.yaml")


@dataclass
class StudyResult:
    """A study's summary rows, the files it wrote and its wall time."""

    name: str
    rows: list[dict[str, Any]]
    files: list[Path] = field(default_factory=list)
    elapsed_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def format_table(self) -> str:
        """The rows as a right-aligned text table (floats to three decimals)."""
        if not self.rows:
            return "(no rows)"
        keys = list(self.rows[0])
        cells = [[_fmt(r[k]) for k in keys] for r in self.rows]
        widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
        line = "  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True))
        body = ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
        return "\n".join([line, *body])


def _fmt(v: Any) -> str:
    """A table cell: a float to three decimals, anything else as text."""
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """``rows`` as a CSV at ``path`` (the first row's keys are the header); returns ``path``."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def _robot(robot: Robot | str | Path | None) -> Robot:
    """The robot given, or loaded from its file (default :data:`DEFAULT_ROBOT`)."""
    if isinstance(robot, Robot):
        return robot
    return load_robot(DEFAULT_ROBOT if robot is None else robot)


def rigid_body_model(params: SegmentParams, batch: int, compile: bool) -> RigidBodyModel:
    """The studies' model of ``batch`` rows: eager, or the AOTInductor package from the disk
    cache the service uses (built there once, minutes)."""
    return RigidBodyModel(params, batch, compile=compile, backend="aot")


def choose_compile(compile: bool | None, *models: RigidBodyModel | Evaluator) -> bool:
    """``compile`` as given; None: compiled when each of ``models`` (built compiled) would
    load its package from the disk cache, eager when one would have to be built."""
    if compile is not None:
        return compile
    return all(m.cycle_is_cached() if isinstance(m, Evaluator) else m.is_cached()
               for m in models)


def _bar(total: int, desc: str, progress: bool) -> tqdm:
    """A study phase's progress bar (hidden unless ``progress``)."""
    return tqdm(total=total, desc=desc, disable=not progress, leave=False)


class _ModelObserverTerms:
    """The GMO's model terms (``model_terms.TermsEvaluator``'s call) from a shared
    :class:`~.jfd.RigidBodyModel`, so the study's simulation, JFD and GMO evaluate the model
    through one (compiled or eager) function."""

    def __init__(self, model: RigidBodyModel, include_friction: bool,
                 include_damping: bool) -> None:
        self.model = model
        self.include_friction = include_friction
        self.include_damping = include_damping

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> ObserverTerms:
        p = self.model.params
        t = self.model(q, qd, tau)
        ct = dyn.CycleTerms(t.mass, t.coriolis_t, t.gravity, dyn.stiffness_force(p, q),
                            p.damping.unsqueeze(-1) * qd, t.friction, tmv(p.capstan_jac, tau))
        return combine_terms(ct, qd, self.include_friction, self.include_damping)


def _momentum_observer(params: SegmentParams, model: RigidBodyModel, config: dict[str, Any],
                       batch: int) -> MomentumObserver:
    """A GMO of ``batch`` rows whose model terms come from ``model`` (of ``params``)."""
    cfg = MomentumObserver.validate_config(config)
    return MomentumObserver(params, cfg, batch=batch, terms=_ModelObserverTerms(
        model, cfg.include_friction, cfg.include_damping))


def _run_estimator(est: Any, q: torch.Tensor, tau: torch.Tensor, t: np.ndarray,
                   qd: torch.Tensor | None, bar: tqdm) -> tuple[torch.Tensor, np.ndarray]:
    """Step an estimator over (T, R, n) inputs; return estimates (T, R, n) and a (T,) mask of
    the samples where every row's estimate is valid (warmed up, no fault)."""
    out = torch.empty_like(q)
    valid = np.empty(len(t), dtype=bool)
    for k in range(len(t)):
        res = est.step(float(t[k]), q[k], tau[k], qd=None if qd is None else qd[k])
        out[k] = res.force
        valid[k] = bool(res.valid.all())
        bar.update(1)
    return out, valid


def _direction_deg(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """The angle (degrees, 0…180) between estimated and true in-plane forces (…, 2)."""
    a = np.arctan2(est[..., 1], est[..., 0]) - np.arctan2(true[..., 1], true[..., 0])
    return np.degrees(np.abs((a + np.pi) % (2 * np.pi) - np.pi))
