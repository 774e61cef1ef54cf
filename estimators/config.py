"""Pydantic configuration models of the estimators; they refuse unsafe values at load.

Units are in the field names: ``_s`` seconds, ``_per_s`` 1/s, ``_n`` newtons, ``_m`` metres,
``_counts`` motor-encoder counts, ``_samples`` sample counts. Every model is frozen and forbids
unknown keys, so a misspelt option fails loudly instead of silently keeping a default.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, ClassVar, Literal

from pydantic import Field, model_validator

from crguard.configs import StrictFrozen

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class EstimatorConfig(StrictFrozen):
    """Settings every estimator has: its sample period and the timing tolerance."""

    #: sample period, s (1 kHz default, the service's target rate)
    dt_s: PositiveFloat = 1.0e-3
    #: a sample whose spacing differs from ``dt_s`` by more than this fraction is a timing
    #: fault: the estimator flags it and restarts (its discrete filters assume ``dt_s``)
    timing_tolerance: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.25
    #: include tendon friction ``Q_f`` and damping ``D q̇`` in the model terms (docs/model.md §§6–8)
    include_friction: bool = True
    include_damping: bool = True
    #: compile the segment model's cycle function at build (torch.compile: tens of seconds
    #: once, then well under a millisecond per cycle on CPU); False: eager evaluation
    compile: bool = False


class WindowConfig(StrictFrozen):
    """GMO integration window (docs/model.md §8): none, reset every or sliding over ``n_w``."""

    kind: Literal["none", "reset", "sliding"] = "none"
    #: window length in cycles (docs/robot.md starting point: 500 at 1 kHz)
    n_w: Annotated[int, Field(ge=2)] = 500


class SensorNoiseConfig(StrictFrozen):
    """Measurement noise at the sensors (not on ``q``) for the state estimator."""

    #: string-encoder noise, standard deviation in m (AM4096-based: mean error 0.1 mm, paper)
    string_std_m: PositiveFloat = 1.0e-4
    #: motor-encoder quantization in counts (1 count → uniform, std 1/√12 counts)
    motor_counts: PositiveFloat = 1.0
    #: counts per motor revolution and gear ratio motor → capstan (docs/robot.md: 4096, 62·2)
    counts_per_motor_rev: PositiveFloat = 4096.0
    motor_to_capstan_ratio: PositiveFloat = 124.0
    #: optional extra noise injected on the modal coefficients themselves, std in 1/m (for
    #: synthetic studies that add noise to ``q``; mapped through the sensing matrix)
    modal_std_per_m: NonNegFloat = 0.0


class StateEstimatorConfig(EstimatorConfig):
    """Model-based state estimator: extended Kalman filter on ``[q; p; d]`` (docs/model.md §8).

    ``p = M q̇`` is the generalized momentum and ``d`` the unknown generalized force (contact,
    model error), a random walk; the process model is ``ṗ = β(q, q̇, τ) + d``, ``q̇ = M⁻¹ p``.
    """

    noise: SensorNoiseConfig = SensorNoiseConfig()
    #: random-walk intensity of the unknown generalized force d, N·m²/√s
    force_walk: PositiveFloat = 1.0
    #: white generalized-force noise on ṗ (unmodelled dynamics), N·m²·√s
    force_noise: PositiveFloat = 1.0e-3
    #: cycles after a (re)start before the estimate is reported ready (filter convergence)
    settle_cycles: Annotated[int, Field(ge=0)] = 40
    #: initial standard deviations: q (1/m), p (N·m²·s), d (N·m²)
    initial_std: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1e-2, 1e-2, 1.0)


class VelocityConfig(StrictFrozen):
    """Where the GMO's ``q̇`` comes from.

    ``given``: the caller passes ``qd`` (e.g. from :class:`~crguard.estimators.state_estimation.
    KalmanStateEstimator`); ``backward``: backward difference of the sensed ``q`` (plain, the
    comparison baseline); ``kalman``: an internal model-based state estimator fed with the
    sensed ``q`` (its noise then specified by ``state_estimator``).
    """

    source: Literal["given", "backward", "kalman"] = "backward"
    #: settings of the internal state estimator for ``source = kalman``
    kalman: StateEstimatorConfig | None = None


class ResidualFilterConfig(StrictFrozen):
    """Low-pass filter on the GMO's reported residual, outside the observer's recursion.

    ``order`` first-order sections ``T ẏ = x − y`` in cascade, each discretized exactly for a
    sample-and-hold input (``y += (1 − e^{−dt/T})(x − y)``), unit DC gain: a settled contact
    force is reported unchanged. One scalar filter for every coordinate, so it keeps the
    direction of the generalized force, which localization reads; a velocity filter such as
    the Kalman filter's does not (its gain differs per direction). Its purpose: a
    backward-difference velocity passes encoder noise into the residual directly (the GMO is
    a high-pass on ``p``); two sections roll that off. Each section adds about ``T`` of delay.
    ``order = 0``: off.
    """

    order: Literal[0, 1, 2] = 0
    #: time constant T of each section, s
    time_constant_s: PositiveFloat = 0.01
    #: the largest delay the filter may add, order × T, s: a safety supervisor's detection
    #: budget (100 ms to a detected contact) must not go to a filter
    max_delay_s: ClassVar[float] = 0.05

    @model_validator(mode="after")
    def _delay(self) -> ResidualFilterConfig:
        if self.order * self.time_constant_s > self.max_delay_s:
            raise ValueError(
                f"residual_filter: order {self.order} × time_constant_s "
                f"{self.time_constant_s} s = {self.order * self.time_constant_s:.3g} s of "
                f"delay on every detection, over {self.max_delay_s} s. Lower time_constant_s "
                "or the order"
            )
        return self


class GmoConfig(EstimatorConfig):
    """Generalized momentum observer (docs/model.md §8)."""

    #: diagonal observer gain K_o, 1/s: one value for every coordinate or one per coordinate
    gain_per_s: PositiveFloat | tuple[PositiveFloat, ...] = 20.0
    window: WindowConfig = WindowConfig()
    velocity: VelocityConfig = VelocityConfig()
    residual_filter: ResidualFilterConfig = ResidualFilterConfig()

    @model_validator(mode="after")
    def _gain_against_period(self) -> GmoConfig:
        gains = self.gain_per_s if isinstance(self.gain_per_s, tuple) else (self.gain_per_s,)
        worst = max(gains)
        if worst * self.dt_s >= 1.0:
            raise ValueError(
                f"GMO gain {worst} 1/s with dt_s = {self.dt_s} s gives K_o·dt = "
                f"{worst * self.dt_s:.3g} ≥ 1: the discrete observer would overshoot or diverge "
                f"(docs/model.md §8). Lower gain_per_s below {1.0 / self.dt_s:.4g} or sample faster"
            )
        if self.window.kind != "none" and self.window.n_w * self.dt_s * worst < 1.0:
            raise ValueError(
                f"window n_w = {self.window.n_w} cycles is shorter than the observer time "
                f"constant 1/K_o = {1.0 / worst:.3g} s: the residual could never converge. "
                "Use n_w·dt_s·K_o ≥ 1 (better ≥ 5)"
            )
        return self


class FilterConfig(StrictFrozen):
    """Causal Gaussian FIR over the last ``length_samples`` samples (docs/model.md §9).

    Weight of lag ``j`` (0 = newest) is ``exp(−½((j − centre)/width)²)``, normalized. The
    default centres the Gaussian in the window (100 samples of delay at length 200), which was
    ~70× quieter than a half-Gaussian peaked at lag 0 in the same test (docs/model.md §9).
    """

    enabled: bool = True
    length_samples: Annotated[int, Field(ge=1, le=100_000)] = 200
    #: standard deviation in samples; default length/6
    width_samples: PositiveFloat | None = None
    #: lag of the peak in samples (0 = newest); default (length − 1)/2, the centred Gaussian
    centre_samples: NonNegFloat | None = None

    @model_validator(mode="after")
    def _centre_inside(self) -> FilterConfig:
        if self.centre_samples is not None and self.centre_samples > self.length_samples - 1:
            raise ValueError(
                f"filter centre {self.centre_samples} lies outside the kernel of "
                f"{self.length_samples} samples; use 0 … {self.length_samples - 1}"
            )
        return self

    @property
    def width(self) -> float:
        return self.width_samples if self.width_samples is not None else self.length_samples / 6.0

    @property
    def centre(self) -> float:
        return (self.centre_samples if self.centre_samples is not None
                else (self.length_samples - 1) / 2.0)


class JfdConfig(EstimatorConfig):
    """Joint force/torque deviation (docs/model.md §9)."""

    #: ``central``: q̇, q̈ by central differences, output time-aligned to sample k−1 (one sample
    #: of delay, exact to O(dt²)); ``backward``: newest sample, O(dt) error
    differences: Literal["central", "backward"] = "central"
    filter: FilterConfig = FilterConfig()


class ModelUncertainty(StrictFrozen):
    """Relative error of the model's terms that the robot's calibration leaves (fractions).

    A contact-free robot whose stiffness, masses and tendon friction differ from the model's
    shows a residual of about ``ΔK q + ΔG + ΔQ_f``; the contact stage's per-coordinate
    threshold adds ``stiffness·|Kq| + gravity·|G| + friction·|Q_f|`` (from the observer's own
    model call) to the noise floor, so that bias is not read as a contact (docs/model.md §11;
    the floor is `residual_noise`). ``inertia`` adds ``inertia·|m|``, where ``m`` is the
    residual the observer would show if its inertia ``M`` (and so ``C``) were off by 100 %
    (:class:`~crguard.estimators.thresholds.InertiaResponse`): the ``ΔM q̈ + ΔC q̇`` of a
    robot that accelerates. 0 (the default) leaves the floor alone.
    """

    stiffness: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    gravity: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    friction: Annotated[float, Field(ge=0.0, le=2.0, allow_inf_nan=False)] = 0.0
    inertia: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0

    @property
    def any(self) -> bool:
        return bool(self.stiffness or self.gravity or self.friction or self.inertia)


class ThresholdConfig(StrictFrozen):
    """Dynamic per-coordinate thresholds and detection logic (docs/model.md §11)."""

    #: characterized constant state error as a fraction of |x| for [q, q̇, q̈]
    state_error_fraction: tuple[NonNegFloat, NonNegFloat, NonNegFloat] = (0.05, 0.05, 0.05)
    #: absolute state-error floor for [q, q̇, q̈] (sensor noise), 1/m, 1/(m·s), 1/(m·s²)
    state_error_floor: tuple[NonNegFloat, NonNegFloat, NonNegFloat] = (1e-3, 1e-2, 1.0)
    #: residual noise floor per coordinate, N·m²: one value, one per coordinate, or one of
    #: those per segment by name (segments differ: a parent carries its child, and its
    #: first mode's residual is the noisiest; benchmarks/residual_noise.py measures each)
    residual_noise: (NonNegFloat | tuple[NonNegFloat, ...]
                     | dict[str, NonNegFloat | tuple[NonNegFloat, ...]]) = 0.05
    #: relative model-term errors added to the floor (the contact stage's threshold)
    model_uncertainty: ModelUncertainty = ModelUncertainty()
    #: contact declared after this many consecutive cycles over threshold (docs/robot.md: 3)
    consecutive: Annotated[int, Field(ge=1)] = 3
    #: contact released after this many consecutive cycles under threshold; ≥ the GMO
    #: re-convergence time when a reset window is used, so its dips do not end a contact
    release: Annotated[int, Field(ge=1)] = 3

    def floors(self, names: Sequence[str], n: int) -> tuple[tuple[float, ...], ...]:
        """The residual floor of each segment of ``names`` (P rows of ``n`` values, N·m²) from
        ``residual_noise``; refuses a segment without an entry and an entry of another
        length, naming the setting and the fix."""
        noise = self.residual_noise
        where = "estimators.thresholds.residual_noise"
        if isinstance(noise, dict):
            missing = [s for s in names if s not in noise]
            if missing:
                raise ValueError(
                    f"{where} gives floors by segment ({', '.join(noise)}) but none for "
                    f"{', '.join(missing)}: give one entry per watched segment, or one value "
                    "(or one per coordinate) for all")
            per = [(noise[s], f"{where}.{s}") for s in names]
        else:
            per = [(noise, where)] * len(names)
        out = []
        for value, key in per:
            row = (value,) * n if not isinstance(value, tuple) else value
            if len(row) != n:
                raise ValueError(f"{key} has {len(row)} values for {n} coordinates; give "
                                 "one or one per coordinate")
            out.append(tuple(float(x) for x in row))
        return tuple(out)


class WrenchConfig(StrictFrozen):
    """Wrench QP of docs/model.md §10 and the localization over candidate disks."""

    contact: Literal["point", "wrench", "normal"] = "point"
    #: known contact normal in the local disk frame for ``contact = normal`` (unit vector)
    normal: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (1.0, 0.0, 0.0)
    #: Coulomb friction coefficient of the cone |f_t| ≤ μ f_n for ``contact = normal``
    friction_coefficient: NonNegFloat = 0.5
    #: bound on every force component, N (and on moments, N·m, for the full wrench)
    force_bound_n: PositiveFloat = 200.0
    moment_bound_nm: PositiveFloat = 50.0
    #: Tikhonov weight ε of ½ε‖λ‖² (makes the QP strictly convex where J(s)ᵀS is weak)
    regularization: NonNegFloat = 1e-9
    #: residual weights W, one per generalized coordinate (default identity)
    weights: tuple[PositiveFloat, ...] | None = None
    #: how the loop's contact stage weighs the fit each cycle (docs/model.md §10):
    #: ``identity``: W as given; ``threshold``: W · (floor_i / threshold_i)², a coordinate whose
    #: threshold the model-uncertainty terms raise weighs less; ``model_error``: the
    #: generalized least-squares fit with the model error's covariance (stiffness and mass
    #: errors as directions of unknown size, estimators.error_covariance), W must be unset
    weighting: Literal["identity", "threshold", "model_error"] = "identity"
    #: the fit whose force magnitude is the policy's level (unit N): ``identity``: the
    #: unweighted fit's (a second localization on contact cycles), so a weighting changes
    #: where the contact is placed and the force reported, never when the robot is stopped;
    #: ``weighted``: the weighted fit's. A weighting that discounts the model error's
    #: directions reads a residual outside them (an error of a shape the model does not
    #: describe) as a larger force, so its level can stop a robot nothing touched
    #: (docs/validation.md, detection record)
    level_fit: Literal["identity", "weighted"] = "identity"
    #: s, or None: fit the residual as it is. Where set, the contact is placed and its force
    #: reported from the residual's change since the last contact-free cycles (the residual
    #: this long before the first cycle over threshold, held through the contact): the bias a
    #: robot off its model shows (``δ·Kq``, ``δ·G``) is mostly there before the contact and
    #: cancels. The policy's level stays the fit of the residual as it is, so detection and
    #: the stop are unchanged (docs/model.md §10). Longer than the residual's rise to its
    #: threshold keeps the contact out of the reference; shorter keeps the pose's drift out
    baseline_lookback_s: Annotated[float, Field(gt=0.0, le=2.0, allow_inf_nan=False)] | None = None
    #: report the contact force with the residual's lag taken out: the fit at the chosen disk
    #: of ``r + T ⊙ ṙ``, T per coordinate = 1/K_o plus the GMO residual filter's order × time
    #: constant, s (a ramp's force leads the residual by T). The level the policy compares, the
    #: detection and the disk are unchanged. GMO segments only; a Kalman velocity's own lag is
    #: not in T
    force_lead: bool = False
    #: the level the policy compares with its STOP threshold (unit N) is read with the lead:
    #: the larger of the level and the reported (led) force at the chosen disk; the CONTACT
    #: side keeps the level. A step reaches the STOP threshold about when its lagging
    #: residual reaches the CONTACT one; the lead's overshoot on a step (up to ~40 % in its
    #: first 0.1 s) can stop a contact somewhat under the STOP threshold. Needs
    #: ``force_lead``
    level_lead: bool = False
    #: with ``level_lead`` (inert without it, like the window): the led force counts at most
    #: this multiple of the level, i.e. the STOP level is ``max(level, min(|f_led|, cap ·
    #: level))`` (dimensionless, ≥ 1). A step's level at cap⁻¹ of the STOP threshold stops
    #: it; a residual that drifts with the pose (model error in motion, led by ×1.6) needs
    #: its level at that fraction too, not just its change; a segment whose level is 0 gets
    #: no lead. None: uncapped
    level_lead_cap: Annotated[float, Field(ge=1.0, allow_inf_nan=False)] | None = None
    #: the span of ṙ's backward difference, s: longer is quieter (noise × T / span) but
    #: takes that long after onset to see the rise
    force_lead_window_s: Annotated[float, Field(gt=0.0, le=0.5, allow_inf_nan=False)] = 0.05
    #: disks (1-based) allowed as candidates; default all
    candidate_disks: tuple[Annotated[int, Field(ge=1)], ...] | None = None
    #: switch to another disk only when its fit residual is below the current one's by this
    #: fraction (hysteresis)
    hysteresis: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.1
    #: once a segment holds a contact disk, solve only the candidates within this many places
    #: of it (a full sweep every ``full_sweep_every`` calls and whenever none is held); None:
    #: every candidate every call. Cuts the QPs per cycle from D to at most 2w + 1 (a real-time
    #: budget); a contact that jumps beyond the window is followed w disks a call, or found by
    #: the next full sweep, whichever comes first
    track_window: Annotated[int, Field(ge=1)] | None = None
    full_sweep_every: Annotated[int, Field(ge=1)] = 10
    eps_abs: PositiveFloat = 1e-12
    max_iter: Annotated[int, Field(ge=1)] = 200

    @model_validator(mode="after")
    def _weighting_alone(self) -> WrenchConfig:
        if self.weighting == "model_error" and self.weights is not None:
            raise ValueError("weighting: model_error sets the fit's weights from the model "
                             "error's covariance; remove `weights` or use weighting: identity")
        return self

    @model_validator(mode="after")
    def _baseline_level(self) -> WrenchConfig:
        if self.baseline_lookback_s is not None and self.level_fit == "weighted":
            raise ValueError("baseline_lookback_s: the policy's level is the fit of the residual "
                             "as it is; set level_fit: identity or remove baseline_lookback_s")
        return self

    @model_validator(mode="after")
    def _lead_for_level(self) -> WrenchConfig:
        if self.level_lead and not self.force_lead:
            raise ValueError("level_lead reads the STOP level with the force's lead; set "
                             "force_lead: true or level_lead: false")
        return self

    @model_validator(mode="after")
    def _unit_normal(self) -> WrenchConfig:
        nn = sum(v * v for v in self.normal) ** 0.5
        if self.contact == "normal" and abs(nn - 1.0) > 1e-6:
            raise ValueError(f"contact normal {self.normal} must be a unit vector (|n| = {nn})")
        return self


class SkinFusionConfig(GmoConfig):
    """GMO settings plus the fusion's noise levels and contact levels."""

    #: standard deviation of the skin's force magnitude, N
    skin_force_std_n: PositiveFloat = 2.0
    #: standard deviation of the residual-derived force magnitude (noise + model error), N
    residual_force_std_n: PositiveFloat = 3.0
    #: residual force magnitude above which the residual alone says "contact", N
    residual_contact_n: PositiveFloat = 5.0
    #: how long the residual must say "contact" with no disk feeling it before the diagnostic
    #: reads ``residual_without_skin``, s: the strings (UDP) and the skin (CAN) frames of one
    #: press reach the loop in different cycles, so one skin frame period plus its latency
    #: (100 Hz skin: 10 ms + a few ms of bus) is not a disagreement
    residual_without_skin_hold_s: NonNegFloat = 0.02
    wrench: WrenchConfig = WrenchConfig()
