"""Trainable gains: log-parametrisation around the design-rule gains, inside a box.

Every gain is ``g = g_design exp(theta)``, so gains stay positive whatever the optimiser does,
``theta = 0`` is the untuned design-rule controller (:func:`jaxhydro.design_gains`) and a step
in ``theta`` is a relative change (gains spanning 1e-4 m to 1e6 N/s need no per-gain scaling).
After each optimiser update ``theta`` is projected onto the box
``log(lower) <= theta <= log(upper)`` (``optax.projections.projection_box``): the physical
bounds, as ratios to the design gains.

The trainable gains are split from the fixed ones with ``eqx.partition``: ``theta`` is a
:class:`~jaxhydro.Gains` pytree of log-ratios, and :meth:`GainParametrisation.partition`
returns ``(trainable, fixed)`` halves (``None`` where a gain belongs to the other half).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

import jaxhydro as jh

DEFAULT_TRAINABLE = ("K", "phi", "k_p", "k_v", "L1", "L2", "M")
# Box of each gain as (lower, upper) ratios to its design-rule value. The design rules put
# every loop at a deliberate margin (force-loop slope, bandwidth ratios); a factor of 10 either
# way leaves the optimiser room without letting it reach gains no design rule would consider.
DEFAULT_BOUNDS = (0.1, 10.0)
# Except the observer's switching gain M: the design rules size it so that the observer keeps
# sliding for velocity errors up to M/m (eq. 25; notes "Friction observer"), which the initial
# transient from arbitrary chamber pressures needs. Below it the loss is flat for typical
# plants (a smaller M passes less sensor noise) until the observer of a rare plant loses
# sliding and the loop diverges: a cliff the minibatch gradient can not see coming (measured:
# unbounded runs drifted to M = 0.4-0.7x design and then diverged on 0.1-10 % of the
# validation plants). So M may rise but not fall below its design value.
GAIN_BOUNDS = {"M": (1.0, 10.0)}


class GainParametrisation(eqx.Module):
    """``gains = design exp(theta)``, ``theta`` boxed, some gains trainable (module docstring).

    Static configuration (Python floats and names): hashable, safe to close over in ``jit``.
    """

    # Tuples in GAIN_NAMES order (hashable static fields); see the ``*_dict`` properties.
    design_values: tuple[float, ...] = eqx.field(static=True)  # design-rule gains
    bound_values: tuple[tuple[float, float], ...] = eqx.field(static=True)  # (lower, upper)
    trainable: tuple[str, ...] = eqx.field(static=True, default=DEFAULT_TRAINABLE)

    def __init__(self, design: jh.Gains | dict, trainable=DEFAULT_TRAINABLE, bounds=None):
        design = jh.gains_to_dict(design) if isinstance(design, jh.Gains) else dict(design)
        jh.gains_from_dict(design)  # ValueError naming a missing or bad gain
        unknown = [k for k in trainable if k not in jh.GAIN_NAMES]
        if unknown:
            raise ValueError(
                f"tuning.trainable: unknown gain(s) {', '.join(unknown)}; choose from "
                f"{', '.join(jh.GAIN_NAMES)}"
            )
        if len(trainable) == 0:
            raise ValueError("tuning.trainable: at least one gain must be trainable")
        if len(set(trainable)) != len(trainable):
            raise ValueError("tuning.trainable: a gain is listed twice")
        bounds = {} if bounds is None else dict(bounds)
        unknown = [k for k in bounds if k not in jh.GAIN_NAMES]
        if unknown:
            raise ValueError(f"tuning.bounds: unknown gain(s) {', '.join(unknown)}")
        full = {}
        for k in jh.GAIN_NAMES:
            lo, hi = bounds.get(k, GAIN_BOUNDS.get(k, DEFAULT_BOUNDS))
            lo, hi = float(lo), float(hi)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi):
                raise ValueError(
                    f"tuning.bounds.{k}: need 0 < lower <= 1 <= upper (ratios to the design "
                    f"gain, which must lie inside its box), got ({lo!r}, {hi!r})"
                )
            full[k] = (lo, hi)
        self.design_values = tuple(float(design[k]) for k in jh.GAIN_NAMES)
        self.bound_values = tuple(full[k] for k in jh.GAIN_NAMES)
        # Keep the order of GAIN_NAMES so the flat parameter vector has a fixed layout.
        self.trainable = tuple(k for k in jh.GAIN_NAMES if k in trainable)

    @property
    def design(self) -> dict[str, float]:
        """``{gain name: design-rule value}``."""
        return dict(zip(jh.GAIN_NAMES, self.design_values, strict=False))

    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        """``{gain name: (lower, upper)}`` ratios to the design value."""
        return dict(zip(jh.GAIN_NAMES, self.bound_values, strict=False))

    # -- theta pytrees -------------------------------------------------------------------

    def init(self, dtype=None) -> jh.Gains:
        """``theta = 0``: the design-rule gains."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return jh.Gains(**{k: jnp.zeros((), dtype) for k in jh.GAIN_NAMES})

    def mask(self) -> jh.Gains:
        """``True`` for trainable gains (the filter of ``eqx.partition``)."""
        return jh.Gains(**{k: k in self.trainable for k in jh.GAIN_NAMES})

    def partition(self, theta: jh.Gains) -> tuple[jh.Gains, jh.Gains]:
        """``(trainable, fixed)`` halves of ``theta``; recombine with ``eqx.combine``."""
        return eqx.partition(theta, self.mask())

    def box(self, theta_trainable: jh.Gains) -> tuple[jh.Gains, jh.Gains]:
        """Lower and upper bounds of the trainable half, in log-ratios, shaped like it."""

        def bound(i):
            def f(name, x):
                return None if x is None else jnp.asarray(math.log(self.bounds[name][i]), x.dtype)

            return jh.Gains(**{k: f(k, getattr(theta_trainable, k)) for k in jh.GAIN_NAMES})

        return bound(0), bound(1)

    def project(self, theta_trainable: jh.Gains) -> jh.Gains:
        """Project the trainable half onto its box (``optax.projections.projection_box``)."""
        lower, upper = self.box(theta_trainable)
        return optax.projections.projection_box(theta_trainable, lower, upper)

    def gains(self, theta: jh.Gains) -> jh.Gains:
        """The controller gains ``design exp(theta)`` (``theta`` complete, both halves)."""
        return jh.Gains(
            **{
                k: jnp.asarray(self.design[k], jnp.result_type(getattr(theta, k)))
                * jnp.exp(getattr(theta, k))
                for k in jh.GAIN_NAMES
            }
        )

    # -- flat vectors (CMA-ES, forward-mode Jacobians) ------------------------------------

    def flatten(self, theta_trainable: jh.Gains):
        """``(vector, unflatten)`` of the trainable half, in :attr:`trainable` order."""
        return ravel_pytree(theta_trainable)

    def theta_from_vector(self, vector, dtype=None) -> jh.Gains:
        """Complete ``theta`` from a vector of the trainable log-ratios (fixed ones at 0)."""
        vector = jnp.asarray(vector, dtype)
        values = {k: jnp.zeros((), vector.dtype) for k in jh.GAIN_NAMES}
        for i, k in enumerate(self.trainable):
            values[k] = vector[i]
        return jh.Gains(**values)

    def vector_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of the trainable log-ratios as two vectors."""
        lo = np.array([math.log(self.bounds[k][0]) for k in self.trainable])
        hi = np.array([math.log(self.bounds[k][1]) for k in self.trainable])
        return lo, hi

    def gains_dict(self, theta: jh.Gains) -> dict[str, float]:
        """``{name: value}`` of the gains for ``theta`` (the ``gains.json`` content)."""
        # In float64 (NumPy) so that a float32 run's gains.json holds design * exp(theta)
        # without float32 rounding of the design values.
        values = {}
        for k in jh.GAIN_NAMES:
            values[k] = float(self.design[k] * np.exp(np.float64(np.asarray(getattr(theta, k)))))
        return values
