"""The fit: Levenberg-Marquardt on the weighted residual, then covariance and result.

Method and equations: :mod:`jaxhydro.estimation`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..io._logs import Log
from ..plant._params import PLANT_FIELDS, PlantParams
from ._covariance import identifiability, sandwich_covariance
from ._problem import DEFAULT_FREE, _Consts, _prepare, _Problem, _Segments
from ._sensors import SensorNoise


@eqx.filter_jit
def _solve(problem: _Problem, seg: _Segments, c: _Consts, theta0, rtol, atol, max_steps):
    """Levenberg-Marquardt from ``theta0``: the optimum, its residual and Jacobian, status."""
    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=lx.Normal(lx.Cholesky())
    )
    sol = optx.least_squares(
        lambda th, args: problem.residual(th, *args),
        solver,
        theta0,
        args=(seg, c),
        max_steps=max_steps,
        throw=False,
    )
    # The Jacobian at the last accepted point, which is sol.value: its linearisation is in the
    # solver state, so materialising it costs no new compilation of the simulation.
    f_info = sol.state.f_info
    jac = f_info.jac.as_matrix()
    return sol.value, f_info.residual, jac, sol.result, sol.stats["num_steps"]


@dataclasses.dataclass(frozen=True)
class EstimationResult:
    """Outcome of :func:`estimate_parameters` (numpy values, SI units).

    - ``names``: the free parameters, in order; ``estimate``/``start``/``stderr``: values and
      standard errors [SI units of each field]; ``relative_stderr``: standard error relative
      to the value (the log-space standard error for log-parametrised fields);
    - ``correlation``: [p, p] correlations of the estimates (segment states marginalised);
    - ``identifiable``: per parameter: relative standard error <= ``max_relative_se`` and no
      large component in a near-null direction;
    - ``condition_number``: of the data-only information matrix in relative (log) units
      (Schur complement over the segment states); ``near_null``: ``(relative standard error
      of the direction, {parameter: component})`` for eigen-directions whose standard error
      exceeds ``max_relative_se``;
    - ``residual_variance``: ``s^2`` overall and per channel (``y``, ``p1``, ``p2``); 1 for a
      correct model and sensor noise model; ``correlation_factor``: per channel, the long-run
      variance factor ``kappa >= 1`` of the residuals' autocorrelation (1: white); the
      covariance uses both (sandwich form, :mod:`jaxhydro.estimation`);
    - ``plant``: the fitted plant with non-identifiable parameters kept at their start value
      (what to tune on); ``fitted_plant``: every free parameter at its fitted value;
    - ``simulated``: per log, ``{"y", "p1", "p2"}`` arrays of the fitted model's segment-wise
      replay at the log's samples (NaN where a dropped tail has no segment);
    - ``converged``, ``iterations``, ``wall_s`` (including compilation).
    """

    names: tuple[str, ...]
    estimate: dict[str, float]
    start: dict[str, float]
    stderr: dict[str, float]
    relative_stderr: dict[str, float]
    correlation: np.ndarray
    identifiable: dict[str, bool]
    condition_number: float
    near_null: list
    residual_variance: dict[str, float]
    correlation_factor: dict[str, float]
    plant: PlantParams
    fitted_plant: PlantParams
    simulated: list
    converged: bool
    iterations: int
    wall_s: float
    n_residuals: int
    n_segments: int
    segment_duration: float
    max_relative_se: float
    noise: SensorNoise
    sources: tuple[str, ...]

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        """Names of the parameters the data do not identify."""
        return tuple(n for n in self.names if not self.identifiable[n])

    def summary(self) -> str:
        """A plain-text table of the estimates."""
        lines = [f"{'parameter':<22}{'estimate':>14}{'std err':>12}{'rel':>9}  identifiable"]
        for n in self.names:
            lines.append(
                f"{n:<22}{self.estimate[n]:>14.5g}{self.stderr[n]:>12.3g}"
                f"{100 * self.relative_stderr[n]:>8.3f}%  "
                f"{'yes' if self.identifiable[n] else 'NO'}"
            )
        lines.append(
            f"condition number {self.condition_number:.3g}; s^2 = "
            + ", ".join(f"{k} {v:.3g}" for k, v in self.residual_variance.items())
            + f"; {self.iterations} iterations, {self.wall_s:.1f} s"
        )
        return "\n".join(lines)


def estimate_parameters(
    logs: Log | Sequence[Log],
    nominal: PlantParams,
    free: Sequence[str] = DEFAULT_FREE,
    *,
    noise: SensorNoise = SensorNoise(),
    initial: dict[str, float] | None = None,
    segment_duration: float = 1.0,
    prior_sigma: float | None = 1.0,
    max_relative_se: float = 0.25,
    substeps: int = 2,
    solver: str = "rk4",
    rtol: float = 1e-4,
    atol: float = 1e-4,
    max_steps: int = 100,
    max_lag: int = 100,
) -> EstimationResult:
    """Fit the ``free`` fields of ``nominal`` to logged experiments (:mod:`jaxhydro.estimation`).

    **Arguments:**

    - ``logs``: one :class:`~jaxhydro.io.Log` or several (same sampling interval), each validated
      (:func:`~jaxhydro.io.validate_log`); bad data raise ``ValueError`` before any fitting;
    - ``nominal``: the plant the fit starts from and that supplies every fixed field (geometry,
      supply pressure unless ``ps`` is logged, ...);
    - ``free``: fields to estimate (``ESTIMABLE``); default valve gain, bulk modulus, Coulomb and
      viscous friction, external load and mass;
    - ``noise``: the sensors' noise (weights ``1/std``);
    - ``initial``: start values overriding ``nominal`` (fields whose nominal is 0 start from
      built-in values otherwise);
    - ``segment_duration``: shooting segment length [s], at least 10 samples;
    - ``prior_sigma``: weak prior around the start values, in log units (``None``: none);
    - ``max_relative_se``: identifiability threshold on the relative standard error [-];
    - ``substeps``/``solver``: the integrator (as :class:`~jaxhydro.SimulationOptions`);
    - ``max_lag``: residual autocorrelation lags [samples] of the standard errors' correction
      for correlated residuals (0: assume white residuals);
    - ``rtol``/``atol``/``max_steps``: Levenberg-Marquardt termination (RMS norms of the
      step in fitted coordinates and of the change of the weighted residuals); a fit that
      stops at ``max_steps`` returns with ``converged = False``.

    Needs float64 (``jax.config.update("jax_enable_x64", True)``): pressure residuals of
    0.05 MPa on 10 MPa are near float32's resolution of a replay.

    Raises ``ValueError`` before any fitting for float32 mode, a log that fails
    :func:`~jaxhydro.io.validate_log`, logs with different sampling intervals, an empty,
    repeated or non-estimable ``free`` field, ``supply_pressure`` free with a logged ``ps``,
    an ``initial`` value for a field that is not free or outside its parametrisation's domain
    (> 0 for log fields, > 1 for ``stribeck_ratio``), ``segment_duration`` under 10 samples,
    or ``prior_sigma <= 0``.
    """
    t_start = time.perf_counter()
    logs, params, seg, problem, consts, theta0 = _prepare(
        logs, nominal, free, noise, initial, segment_duration, prior_sigma, substeps, solver
    )
    p = len(params)
    (z, a), r, jac, result, steps = _solve(
        problem, seg, consts, theta0, float(rtol), float(atol), int(max_steps)
    )
    z, r, jac = np.asarray(z), np.asarray(r), np.asarray(jac)
    n_prior = 0 if prior_sigma is None else p
    n_rows = r.shape[0] - n_prior
    r_data, j_data = r[:n_rows], jac[:n_rows]
    mask = np.asarray(seg.mask)
    n_data = 3 * int(mask.sum())
    cov_z, schur, s2, per, kappa = sandwich_covariance(
        r_data, j_data, mask, p, prior_sigma, max_lag
    )
    sd_z = np.sqrt(np.maximum(np.diag(cov_z), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_z / np.outer(sd_z, sd_z)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    names = tuple(pp.name for pp in params)
    est, start, se, rel, ident = {}, {}, {}, {}, {}
    for i, pp in enumerate(params):
        zi = jnp.asarray(z[i])
        v = float(pp.value(zi))
        dv = float(jax.grad(lambda zz, pp=pp: pp.value(zz))(zi))
        est[pp.name], start[pp.name] = v, pp.start
        se[pp.name] = float(abs(dv) * sd_z[i])
        rel[pp.name] = se[pp.name] / max(abs(v), pp.scale if pp.kind == "linear" else 0.0)
        ident[pp.name] = bool(rel[pp.name] <= max_relative_se)
    scale = np.array([pp.relative_scale(est[pp.name]) for pp in params])
    cond, near_null, flagged = identifiability(schur / s2, scale, names, max_relative_se)
    for nm in flagged:
        ident[nm] = False
    zj = jnp.asarray(z)
    fitted = problem.plant(zj, consts)
    kept = jnp.asarray([z[i] if ident[n] else 0.0 for i, n in enumerate(names)])
    plant = problem.plant(kept, consts)
    ys, p1s, p2s = (np.asarray(x) for x in jax.jit(problem.simulate)(zj, a, seg, consts))
    simulated = []
    for li, log in enumerate(logs):
        out = {k: np.full(log.n, np.nan) for k in ("y", "p1", "p2")}
        for si in np.flatnonzero(np.asarray(seg.log_index) == li):
            s0 = int(seg.start_index[si])
            m = int(np.asarray(seg.mask[si]).sum())
            for k, arr in (("y", ys), ("p1", p1s), ("p2", p2s)):
                out[k][s0 : s0 + m] = arr[si, :m]
        simulated.append(out)
    return EstimationResult(
        names=names,
        estimate=est,
        start=start,
        stderr=se,
        relative_stderr=rel,
        correlation=corr,
        identifiable=ident,
        condition_number=cond,
        near_null=near_null,
        residual_variance={"all": s2, **per},
        correlation_factor=kappa,
        plant=_concrete(plant),
        fitted_plant=_concrete(fitted),
        simulated=simulated,
        converged=bool(result == optx.RESULTS.successful),
        iterations=int(steps),
        wall_s=time.perf_counter() - t_start,
        n_residuals=n_data,
        n_segments=int(seg.x0.shape[0]),
        segment_duration=int(round(segment_duration / logs[0].dt)) * logs[0].dt,
        max_relative_se=float(max_relative_se),
        noise=noise,
        sources=tuple(log.source for log in logs),
    )


def _concrete(plant: PlantParams) -> PlantParams:
    return PlantParams(**{f: float(getattr(plant, f)) for f in PLANT_FIELDS})


def residual_function(
    logs: Log | Sequence[Log],
    nominal: PlantParams,
    free: Sequence[str] = DEFAULT_FREE,
    *,
    noise: SensorNoise = SensorNoise(),
    segment_duration: float = 1.0,
    prior_sigma: float | None = 1.0,
    substeps: int = 2,
):
    """The weighted residual ``fn(theta) -> r`` that :func:`estimate_parameters` minimises.

    ``theta = (z, a)``: ``z`` [p] the fitted coordinates of ``free`` (0 = the start values),
    ``a`` [S, 4] the segment initial states in sensor-noise units (0 = measured). Returns
    ``(fn, theta0)``; ``fn`` is jit-compatible and differentiable (for finite-difference
    checks of the Jacobian and for inspecting the objective).
    """
    _, _, seg, problem, consts, theta0 = _prepare(
        logs, nominal, free, noise, None, segment_duration, prior_sigma, substeps, "rk4"
    )
    return (lambda theta: problem.residual(theta, seg, consts)), theta0
