"""Bounded nonlinear least squares of robot-file parameters on a recorded chirp.

The unknowns are the ratios ``x = value / reference`` of the chosen :class:`Parameter` s. The
residual is the simulated minus the measured modal coefficients, both averaged over a window
of :data:`WINDOW_S` and taken every half window (:func:`smooth`), each coordinate divided by
its measurement noise (estimated from the recording's second differences, :func:`noise_std`;
the chirp's own curvature is negligible at the sensor rate), so coordinates of different
size weigh alike.

Why averaged: the chain's fast modes (the smooth-Coulomb tendon friction chatters near zero
sliding speed, tens of Hz, in the robot as in the model) respond to every parameter so
sensitively that a sample-by-sample cost is rough: its local derivatives point away from the
minimum (a Gauss–Newton step from a start a few percent off can predict a cost rise where the
cost in fact falls, and the fit crawls). The chirp's quasi-static response (≤ 0.25 Hz), which
holds the stiffness and friction, passes the 40 ms average unchanged; with it, Gauss–Newton
converges in a few steps.
scipy's ``least_squares`` (trust-region reflective, within the bounds) is given a
forward-difference Jacobian computed in the same batched simulation as the residual: one call
simulates ``x`` and the ``p`` perturbed sets together.

**Confidence intervals.** The residuals are not independent in time: noise on the recorded
torques drives the simulated chain, and the chain filters it. The parameter covariance is
therefore the heteroscedasticity-and-autocorrelation-consistent sandwich
``(JᵀJ)⁻¹ S (JᵀJ)⁻¹`` with ``S`` the Newey–West (Bartlett-weighted) long-run covariance of the
per-sample scores ``g_t = Σ_c J_tc r_tc`` up to a lag where the residuals' autocorrelation has
decayed (:func:`hac_covariance`). 95 % intervals are ``±1.96 σ``.

**What is never reported as good** (:attr:`FitResult.problems`): a fit that stopped on its
evaluation budget, a parameter within 0.1 % of a bound, a Jacobian whose column-scaled
condition number exceeds :data:`MAX_CONDITION`, or two parameters correlated beyond
:data:`MAX_CORRELATION` (the data cannot tell them apart).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from crguard.estimators.offline.signal_noise import white_noise_std

from .parameters import Parameter

#: column-scaled condition number of the weighted Jacobian beyond which a fit is refused
MAX_CONDITION = 1.0e6
#: |correlation| of two fitted parameters beyond which they are not separately identified
MAX_CORRELATION = 0.995
#: relative distance to a bound at which a parameter counts as "at its bound"
AT_BOUND = 1.0e-3
#: averaging window of the compared trajectories, s (see the module docstring)
WINDOW_S = 0.04
#: least_squares' stopping tolerances: a relative cost change of 1e-5 is ~0.01 of χ² on a
#: chirp's ~5000 weighted residuals, and a ratio step of 1e-5 is far inside any interval
FTOL, XTOL, GTOL = 1.0e-5, 1.0e-5, 1.0e-8
#: two-sided 95 % normal quantile
Z95 = 1.959963984540054

Simulate = Callable[[np.ndarray], np.ndarray]  # ratios (R, p) -> modal coefficients (R, T, n)


def noise_std(x: np.ndarray, floor: float = 1.0e-9) -> np.ndarray:
    """Per-coordinate white-noise σ of a record (T, n) from its second differences, robustly
    (:func:`crguard.estimators.offline.signal_noise.white_noise_std`: the median absolute deviation
    reads the holding capstans' motor-current noise where a plain standard deviation reads the
    moving ones' PD-driven torque, several times larger), at least ``floor``."""
    return np.maximum(white_noise_std(x), floor)


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Means of ``window`` consecutive samples along axis −2 of ``x`` (…, T, n), every
    ``window // 2`` samples (…, (T − window) // (window // 2) + 1, n)."""
    if window <= 1:
        return x
    c = np.cumsum(x, axis=-2)
    c = np.concatenate([np.zeros_like(c[..., :1, :]), c], axis=-2)
    means = (c[..., window:, :] - c[..., :-window, :]) / window
    return means[..., ::max(1, window // 2), :]


def window_samples(t: np.ndarray) -> int:
    """Samples in :data:`WINDOW_S` for sample times ``t`` (s; their median period)."""
    return max(2, int(round(WINDOW_S / float(np.median(np.diff(t))))))


def newey_west_lag(r: np.ndarray, below: float = 0.1) -> int:
    """Lag (samples) where the mean autocorrelation of the residual series ``r`` (T, n)
    first falls below ``below``; at least Newey–West's rule ``4 (T/100)^(2/9)``, at most
    T/5."""
    n_t = r.shape[0]
    rule = int(math.ceil(4.0 * (n_t / 100.0) ** (2.0 / 9.0)))
    x = r - r.mean(axis=0)
    var = (x * x).sum(axis=0)
    ok = var > 0
    if not ok.any():
        return rule
    limit = max(rule, n_t // 5)
    for lag in range(1, limit):
        rho = ((x[lag:, ok] * x[:-lag, ok]).sum(axis=0) / var[ok]).mean()
        if rho < below:
            return max(rule, lag)
    return limit


def hac_covariance(jac: np.ndarray, r: np.ndarray, n_t: int) -> tuple[np.ndarray, int]:
    """Sandwich covariance of the ratios (p, p) and the lag used, from the weighted Jacobian
    (T·n, p) and residuals (T·n,) laid out sample-major."""
    p = jac.shape[1]
    j3 = jac.reshape(n_t, -1, p)
    r2 = r.reshape(n_t, -1)
    scores = np.einsum("tcp,tc->tp", j3, r2)
    lag = newey_west_lag(r2)
    meat = scores.T @ scores
    for k in range(1, lag + 1):
        g = scores[k:].T @ scores[:-k]
        meat += (1.0 - k / (lag + 1.0)) * (g + g.T)
    bread = np.linalg.pinv(jac.T @ jac)
    return bread @ meat @ bread * (n_t / max(n_t - p, 1)), lag


@dataclass
class FitResult:
    params: list[Parameter]
    ratios: np.ndarray  # (p,) fitted value / reference
    ratio_std: np.ndarray  # (p,)
    correlation: np.ndarray  # (p, p)
    rms_before: float  # 1/m, unweighted, every sample and coordinate
    rms_after: float
    nfev: int
    status: int
    message: str
    condition: float
    lag: int  # samples, of the long-run covariance
    q_before: np.ndarray  # (T, n) simulated at the reference
    q_after: np.ndarray  # (T, n) simulated at the fit
    problems: list[str] = field(default_factory=list)
    jac: np.ndarray | None = None  # (N, p) weighted residuals' Jacobian at the fit
    weight: np.ndarray | None = None  # (n,) 1/σ of each coordinate
    window: int = 1  # samples averaged (:func:`smooth`)
    #: mean ratio shift of the re-noised fits (:func:`with_input_noise`; reported only)
    input_shift: np.ndarray | None = None
    draws: int = 0  # re-noised simulations behind input_shift

    @property
    def values(self) -> np.ndarray:
        return np.array([p.value(r) for p, r in zip(self.params, self.ratios, strict=True)])

    @property
    def value_std(self) -> np.ndarray:
        return np.array([s if p.every_disk else s * p.reference
                         for p, s in zip(self.params, self.ratio_std, strict=True)])

    def interval(self) -> tuple[np.ndarray, np.ndarray]:
        """95 % confidence interval of each value."""
        v, s = self.values, self.value_std
        return v - Z95 * s, v + Z95 * s

    @property
    def good(self) -> bool:
        return not self.problems

    def table(self) -> str:
        lo, hi = self.interval()
        rows = [f"{'parameter':<22}{'file':>11}{'fitted':>11}{'95% interval':>25}  unit"]
        for i, p in enumerate(self.params):
            ref = 1.0 if p.every_disk else p.reference
            rows.append(f"{p.name:<22}{ref:>11.5g}{self.values[i]:>11.5g}"
                        f"{f'[{lo[i]:.5g}, {hi[i]:.5g}]':>25}  {p.unit}")
        if len(self.params) > 1:
            rows.append("correlations:")
            for i in range(len(self.params)):
                rows.append(f"  {self.params[i].name:<20}" + "".join(
                    f"{self.correlation[i, j]:>8.3f}" for j in range(len(self.params))))
        if self.input_shift is not None:
            shift = ", ".join(f"{100 * x:+.3f}" for x in self.input_shift)
            rows.append(f"input noise (torques, start state): spread of {self.draws} re-noised "
                        f"fits included in the intervals; their mean shift ({shift}) %")
        rows.append(f"RMS modal-coefficient error {self.rms_before:.4g} -> {self.rms_after:.4g}"
                    f" 1/m; {self.nfev} simulations; Jacobian condition {self.condition:.3g}; "
                    f"residual correlation lag {self.lag} samples")
        return "\n".join(rows)


def fit(params: Sequence[Parameter], simulate: Simulate, measured: np.ndarray,
        window: int = 16, rel_step: float = 1.0e-4, max_nfev: int = 30,
        on_simulation: Callable[[], None] | None = None) -> FitResult:
    """Fit ``params`` so that ``simulate`` matches ``measured`` (T, n); see the module
    docstring (``window``: samples in :data:`WINDOW_S`). ``simulate`` takes (1 + p, p) ratio
    rows (the point, then one perturbation per parameter) and returns their trajectories
    (1 + p, T, n), its first sample the recording's."""
    params = list(params)
    p = len(params)
    lb = np.array([q.lower for q in params])
    ub = np.array([q.upper for q in params])
    x0 = np.clip(np.ones(p), lb, ub)
    weight = 1.0 / noise_std(measured)
    target = smooth(measured[1:], window)
    n_t = target.shape[0]
    cache: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    count = [0]

    def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = np.asarray(x, dtype=float).tobytes()
        if key in cache:
            return cache[key]
        steps = rel_step * np.maximum(1.0, np.abs(x))
        steps = np.where(x + steps > ub, -steps, steps)
        rows = np.repeat(x[None, :], p + 1, axis=0)
        rows[1:] += np.diag(steps)
        traj = simulate(rows)
        count[0] += 1
        if on_simulation is not None:
            on_simulation()
        res = ((smooth(traj[:, 1:], window) - target[None]) * weight).reshape(p + 1, -1)
        jac = ((res[1:] - res[0]) / steps[:, None]).T
        cache[key] = (res[0], jac, traj[0])
        return cache[key]

    sol = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1],
                        bounds=(lb, ub), method="trf", x_scale="jac", ftol=FTOL, xtol=XTOL,
                        gtol=GTOL, max_nfev=max_nfev)
    r, jac, q_after = evaluate(sol.x)
    before = evaluate(x0)[2]  # cached: least_squares starts at x0
    cov, lag = hac_covariance(jac, r, n_t)
    std, corr = _std_corr(cov)
    norms = np.linalg.norm(jac, axis=0)
    sv = np.linalg.svd(jac / np.where(norms > 0, norms, 1.0), compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    result = FitResult(params=params, ratios=sol.x.copy(), ratio_std=std, correlation=corr,
                       rms_before=_rms(before[1:] - measured[1:]),
                       rms_after=_rms(q_after[1:] - measured[1:]),
                       nfev=count[0], status=int(sol.status), message=str(sol.message),
                       condition=condition, lag=lag, q_before=before, q_after=q_after,
                       jac=jac, weight=weight, window=window)
    result.problems = _problems(result)
    return result


def with_input_noise(result: FitResult, renoised: np.ndarray) -> FitResult:
    """``result`` with the spread that the noise on its inputs causes added to its intervals.

    The fit drives the model with the *measured* torques and starts it from the *measured*
    first sample, both noisy; the chain filters that noise into slow trajectory errors that
    move the estimate, and the residual statistics (:func:`hac_covariance`) do not resolve
    them (on the simulated robot's chirp their intervals are several times narrower than the
    errors; docs/validation.md, "Calibration from a chirp").
    ``renoised`` (M, T, n) are simulations at the fit with fresh noise of the same size added
    to those inputs (``ChirpSimulator.run(noise_seed=…)``). Each draw moves the least-squares
    solution by ``Δx_m = −J⁺ w·(smooth(q_m) − smooth(q_fit))`` (linearized at the fit): the
    draws' covariance is what the input noise does to the estimate, and is added to the
    residual covariance. Their mean (a bias estimate, as in SIMEX) is reported, not removed:
    with M = 16 draws its own uncertainty is larger than the bias it would remove."""
    if result.jac is None or result.weight is None:
        raise ValueError("with_input_noise: the result carries no Jacobian")
    finite = np.isfinite(renoised).all(axis=(1, 2))  # a diverged draw is NaN
    renoised = renoised[finite]
    m = renoised.shape[0]
    if m < 2:
        out = FitResult(**{**result.__dict__, "draws": 0, "problems": []})
        out.problems = [*_problems(out), f"the re-noised simulations diverged ({m} of "
                        f"{len(finite)} finite): the input noise's effect is unknown"]
        return out
    base = smooth(result.q_after[1:], result.window)
    moved = (smooth(renoised[:, 1:], result.window) - base[None]) * result.weight
    shifts = -np.linalg.lstsq(result.jac, moved.reshape(m, -1).T, rcond=None)[0].T  # (M, p)
    cov_in = np.atleast_2d(np.cov(shifts, rowvar=False))
    cov = np.outer(result.ratio_std, result.ratio_std) * result.correlation + cov_in
    std, corr = _std_corr(cov)
    out = FitResult(**{**result.__dict__, "ratio_std": std, "correlation": corr,
                       "input_shift": shifts.mean(axis=0), "draws": m, "problems": []})
    out.problems = _problems(out)
    return out


def _std_corr(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    denom = np.outer(std, std)
    corr = np.divide(cov, denom, out=np.eye(len(std)), where=denom > 0)
    return std, corr


def _problems(r: FitResult) -> list[str]:
    """What keeps ``r`` from being reported as good (see the module docstring)."""
    problems: list[str] = []
    if r.status <= 0:
        problems.append(f"the fit did not converge ({r.message.strip()}; {r.nfev} "
                        "evaluations)")
    for i, q in enumerate(r.params):
        x = r.ratios[i]
        if x - q.lower <= AT_BOUND * q.lower or q.upper - x <= AT_BOUND * q.upper:
            problems.append(f"{q.name} is at its bound ({q.value(x):.4g} {q.unit}): the "
                            "data call for a value outside the fit's range")
    if not r.condition < MAX_CONDITION:
        problems.append(f"the Jacobian is ill-conditioned (condition {r.condition:.3g}): the "
                        "chirp does not excite these parameters separately")
    p = len(r.params)
    for i in range(p):
        for j in range(i + 1, p):
            if abs(r.correlation[i, j]) > MAX_CORRELATION:
                problems.append(f"{r.params[i].name} and {r.params[j].name} are correlated at "
                                f"{r.correlation[i, j]:.4f}: fit one of them")
    return problems


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))
