"""The detection suite's scenarios: motion × contact × model error, drawn per seed.

Each :class:`Scenario` is one run of the batched study: the robot follows a capstan-angle
motion (holding, the calibration chirp, minimum-jerk point-to-point moves at three speeds, or
a smooth multi-sine on both segments), on a horizontal or vertical base, while at most one
point contact acts on one disk of one segment (a force in the disk plane, random direction,
as a step, a 0.3 s ramp or a 50 ms impulse). The plant's parameters are the robot file's
scaled by the run's model-error factors (:mod:`crguard.segments.draws`); the first runs of
each suite use the exact parameters.

Units: angles rad, times s, forces N, rates Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from crguard.segments.draws import EXACT, ModelError

MOTIONS = ("hold", "chirp", "move_slow", "move_medium", "move_fast", "multisine")
#: minimum-jerk move durations, s (a full move of up to ±MOVE_AMPLITUDE_RAD on every capstan)
MOVE_DURATION_S = {"move_slow": 2.0, "move_medium": 1.0, "move_fast": 0.5}
#: largest capstan-angle excursion of a move or a multi-sine, rad (the chirp's 360°, 2π, is
#: ≈ 42° of bending on the reference robot; a move reaches up to half of it)
MOVE_AMPLITUDE_RAD = math.pi
SHAPES = ("step", "ramp", "impulse")
RAMP_S = 0.3
IMPULSE_S = 0.05
#: the multi-sine's fade-in, s
FADE_S = 0.5
BASES = ("horizontal", "vertical")


@dataclass(frozen=True)
class Scenario:
    """One run: its motion, base, contact (segment None: contact-free) and model error."""

    index: int
    seed: int
    motion: str
    base: str
    segment: str | None = None
    disk: int = 0  # 1…D on that segment, 0: none
    force_n: float = 0.0
    direction_rad: float = 0.0  # in the disk plane, from the local x axis
    shape: str = "step"
    onset_s: float = math.inf
    factors: dict[str, float] = field(default_factory=lambda: dict(EXACT))
    #: motion parameters: move targets / multi-sine amplitudes, frequencies, phases (4 capstans)
    motion_params: tuple[tuple[float, ...], ...] = ()

    @property
    def has_contact(self) -> bool:
        return self.segment is not None

    def contact_scale(self, t: np.ndarray | float) -> np.ndarray:
        """The contact force's fraction of ``force_n`` at times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        if not self.has_contact:
            return np.zeros_like(t)
        u = t - self.onset_s
        if self.shape == "step":
            return (u >= 0).astype(float)
        if self.shape == "ramp":
            return np.clip(u / RAMP_S, 0.0, 1.0)
        return ((u >= 0) & (u < IMPULSE_S)).astype(float)


@dataclass(frozen=True)
class SuiteSpec:
    """How many runs of each kind, and their ranges."""

    contact_free: int = 450
    with_contact: int = 600
    duration_s: float = 4.0
    force_range_n: tuple[float, float] = (3.0, 40.0)
    onset_range_s: tuple[float, float] = (1.0, 2.5)
    segments: tuple[str, ...] = ("proximal", "distal")
    n_disks: int = 6
    model_error: ModelError = ModelError()
    exact_runs: int = 0  # runs (of each kind) at the exact parameters; default: 1 in 20

    @property
    def runs(self) -> int:
        return self.contact_free + self.with_contact


def _motion_params(motion: str, rng: np.random.Generator) -> tuple[tuple[float, ...], ...]:
    if motion.startswith("move"):
        return (tuple(rng.uniform(-MOVE_AMPLITUDE_RAD, MOVE_AMPLITUDE_RAD, 4)),)
    if motion == "multisine":
        amp = rng.uniform(0.1, 0.4, (4, 3)) * MOVE_AMPLITUDE_RAD
        freq = rng.uniform(0.1, 1.0, (4, 3))
        phase = rng.uniform(0.0, 2 * math.pi, (4, 3))
        return (tuple(amp.ravel()), tuple(freq.ravel()), tuple(phase.ravel()))
    return ()


def build_suite(spec: SuiteSpec, seed: int) -> list[Scenario]:
    """The suite's scenarios for ``seed`` (reproducible; another seed, other draws)."""
    rng = np.random.default_rng(seed)
    exact = spec.exact_runs or max(1, spec.runs // 20)
    out: list[Scenario] = []
    for i in range(spec.runs):
        contact = i >= spec.contact_free
        motion = MOTIONS[int(rng.integers(len(MOTIONS)))]
        base = BASES[int(rng.integers(len(BASES)))] if motion == "hold" else "horizontal"
        params = _motion_params(motion, rng)
        first_of_kind = (i < exact) if not contact else (i - spec.contact_free < exact)
        factors = (dict(EXACT) if first_of_kind
                   else spec.model_error.draw(1, rng)[0])
        kw: dict[str, object] = {}
        if contact:
            j = i - spec.contact_free
            # every (segment, disk) pair in turn, so each disk gets its share of the runs
            pairs = [(s, d) for s in spec.segments for d in range(1, spec.n_disks + 1)]
            seg, disk = pairs[j % len(pairs)]
            lo, hi = spec.force_range_n
            kw = dict(segment=seg, disk=disk,
                      force_n=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
                      direction_rad=float(rng.uniform(0, 2 * math.pi)),
                      shape=SHAPES[int(rng.integers(len(SHAPES)))],
                      onset_s=float(rng.uniform(*spec.onset_range_s)))
        out.append(Scenario(index=i, seed=seed, motion=motion, base=base, factors=factors,
                            motion_params=params, **kw))  # type: ignore[arg-type]
    return out


def capstan_reference(scenarios: list[Scenario], t: float) -> tuple[np.ndarray, np.ndarray]:
    """Capstan-angle references θ_ref (B, 4) rad and rates (B, 4) rad/s at time ``t`` (s),
    capstans ordered [proximal 1, 2, distal 1, 2]."""
    b = len(scenarios)
    ref, rate = np.zeros((b, 4)), np.zeros((b, 4))
    for i, s in enumerate(scenarios):
        ref[i], rate[i] = _reference(s, t)
    return ref, rate


def _reference(s: Scenario, t: float) -> tuple[np.ndarray, np.ndarray]:
    ref, rate = np.zeros(4), np.zeros(4)
    if s.motion == "chirp":
        # the calibration chirp on the distal capstans (configs/scenarios/chirp.yaml), the
        # second a quarter period behind; starts at the first one's +amplitude
        amp, f1, f0, tf = 2 * math.pi, 0.01, 0.25, 6.0
        for j, phase in ((2, math.pi / 2), (3, 0.0)):
            arg = 2 * math.pi * (f1 * t + (f0 - f1) * t * t / (2 * tf)) + phase
            freq = f1 + (f0 - f1) * t / tf
            ref[j] = amp * math.sin(arg) - amp * math.sin(phase)
            rate[j] = amp * math.cos(arg) * 2 * math.pi * freq
    elif s.motion.startswith("move"):
        target = np.array(s.motion_params[0])
        dur = MOVE_DURATION_S[s.motion]
        t0 = 0.5  # the move starts after the observers settled
        u = min(max((t - t0) / dur, 0.0), 1.0)
        shape = 10 * u**3 - 15 * u**4 + 6 * u**5
        dshape = (30 * u**2 - 60 * u**3 + 30 * u**4) / dur if 0.0 < u < 1.0 else 0.0
        ref, rate = target * shape, target * dshape
    elif s.motion == "multisine":
        amps, freqs, phases = (np.array(x).reshape(4, 3) for x in s.motion_params)
        w = 2 * math.pi * freqs
        # faded in over FADE_S (smoothstep), so the motion starts from rest
        u = min(t / FADE_S, 1.0)
        fade, dfade = 3 * u**2 - 2 * u**3, (6 * u - 6 * u**2) / FADE_S if u < 1.0 else 0.0
        wave = (amps * (np.sin(w * t + phases) - np.sin(phases))).sum(1)
        dwave = (amps * w * np.cos(w * t + phases)).sum(1)
        ref, rate = fade * wave, fade * dwave + dfade * wave
    return ref, rate
