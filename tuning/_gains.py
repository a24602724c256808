"""Trainable gains: log-parametrisation around the design-rule gains, inside a box.

Every gain is ``g = g_design exp(theta)``, so gains stay positive whatever the optimiser does,
``theta = 0`` is the untuned design-rule controller (:func:`jaxhydro.design_gains`) and a step
in ``theta`` is a relative change (gains spanning 1e-4 m to 1e6 N/s need no per-gain scaling).
After each optimiser update ``theta`` is projected onto the box
``log(lower) <= theta <= log(upper)`` (``optax.projections.projection_box``): the physical
bounds, as ratios to the design gains.

**Any gains pytree.** The design gains may be any pytree (an ``eqx.Module`` such as
:class:`jaxhydro.Gains`, or a module with direction-dependent gains ``k_p_extend``,
``k_p_retract``, ..., or nested modules) whose leaves are positive scalars. Each leaf is named by
its key path (``"K"``, ``"position.k_p_extend"``); ``theta`` is a pytree of the same structure
holding log-ratios; bounds are looked up by name (an exact name, else the longest prefix
``p`` with ``name.startswith(p + "_")``, so ``M_extend`` gets ``M``'s bound); the trainable
leaves are chosen by names, by a boolean filter pytree of the same structure, or by a callable
``name -> bool``. ``gains.json`` is the flat ``{name: value}`` dict (:meth:`gains_dict`,
:meth:`gains_from_dict`). :class:`jaxhydro.Gains` is the default.

The trainable gains are split from the fixed ones with ``eqx.partition``:
:meth:`GainParametrisation.partition` returns ``(trainable, fixed)`` halves (``None`` where a
gain belongs to the other half).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

import jaxhydro as jh

# Gains not trained by default (names or prefixes, see the module docstring): the observer's
# boundary layer gamma is a noise/precision choice, not a loop gain.
DEFAULT_FIXED = ("gamma",)
DEFAULT_TRAINABLE = tuple(k for k in jh.control.GAIN_NAMES if k not in DEFAULT_FIXED)
# Box of each gain as (lower, upper) ratios to its design-rule value. The design rules put
# every loop at a deliberate margin (force-loop slope, bandwidth ratios); a factor of 10 either
# way leaves the optimiser room without letting it reach gains no design rule would consider.
DEFAULT_BOUNDS = (0.1, 10.0)
# Except the observer's switching gain M, which may rise but not fall below its design value:
# the design rules size it so that the observer keeps sliding for velocity errors up to M/m
# (eq. 25), which the initial transient from arbitrary chamber pressures needs. See
# docs/design.md, Lower bound of M.
GAIN_BOUNDS = {"M": (1.0, 10.0)}


def leaf_names(tree) -> tuple[str, ...]:
    """Names of the leaves of a gains pytree, from their key paths (``"K"``, ``"a.k_p"``)."""
    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    names = []
    for path, _ in paths:
        parts = []
        for key in path:
            if isinstance(key, jax.tree_util.GetAttrKey):
                parts.append(key.name)
            elif isinstance(key, jax.tree_util.DictKey):
                parts.append(str(key.key))
            elif isinstance(key, jax.tree_util.SequenceKey):
                parts.append(str(key.idx))
            else:
                parts.append(str(key))
        names.append(".".join(parts))
    return tuple(names)


def _lookup(table: dict, name: str):
    """Exact name, else the longest ``prefix`` with ``name.startswith(prefix + "_")``."""
    if name in table:
        return table[name]
    hits = [k for k in table if name.startswith(k + "_") or name.endswith("." + k)]
    return table[max(hits, key=len)] if hits else None


def _matches(name: str, keys) -> bool:
    return _lookup(dict.fromkeys(keys, True), name) is not None


class GainParametrisation(eqx.Module):
    """``gains = design exp(theta)``, ``theta`` boxed, some gains trainable (module docstring).

    Static configuration (Python floats, names and a tree structure): hashable, safe to close
    over in ``jit``.
    """

    names: tuple[str, ...] = eqx.field(static=True)  # leaf names, in tree-flatten order
    design_values: tuple[float, ...] = eqx.field(static=True)  # design-rule gains
    bound_values: tuple[tuple[float, float], ...] = eqx.field(static=True)  # (lower, upper)
    trainable: tuple[str, ...] = eqx.field(static=True)
    treedef: object = eqx.field(static=True)

    def __init__(self, design, trainable=None, bounds=None):
        if isinstance(design, dict):
            design = jh.control.gains_from_dict(design)  # ValueError naming a missing or bad gain
        leaves, treedef = jax.tree.flatten(design)
        names = leaf_names(design)
        if not names:
            raise ValueError("gains: the design gains pytree has no leaves")
        values = []
        for name, x in zip(names, leaves, strict=True):
            if np.ndim(x) != 0:
                raise ValueError(f"gains.{name}: must be a scalar, got shape {np.shape(x)}")
            v = float(x)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"gains.{name}: must be finite and > 0, got {v!r}")
            values.append(v)
        if trainable is None:
            selected = [k for k in names if not _matches(k, DEFAULT_FIXED)]
        elif callable(trainable):
            selected = [k for k in names if trainable(k)]
        elif isinstance(trainable, (list, tuple)) and all(isinstance(k, str) for k in trainable):
            unknown = [k for k in trainable if k not in names]
            if unknown:
                raise ValueError(
                    f"tuning.trainable: unknown gain(s) {', '.join(unknown)}; choose from "
                    f"{', '.join(names)}"
                )
            if len(set(trainable)) != len(trainable):
                raise ValueError("tuning.trainable: a gain is listed twice")
            selected = list(trainable)
        else:  # a filter pytree of booleans, shaped like the design gains
            flags = jax.tree.leaves(trainable)
            if len(flags) != len(names):
                raise ValueError("tuning.trainable: the filter pytree must match the gains")
            selected = [k for k, f in zip(names, flags, strict=True) if bool(f)]
        if len(selected) == 0:
            raise ValueError("tuning.trainable: at least one gain must be trainable")
        bounds = {} if bounds is None else dict(bounds)
        unknown = [k for k in bounds if not any(_matches(n, (k,)) for n in names)]
        if unknown:
            raise ValueError(f"tuning.bounds: unknown gain(s) {', '.join(unknown)}")
        full = []
        for k in names:
            pair = _lookup(bounds, k) or _lookup(GAIN_BOUNDS, k) or DEFAULT_BOUNDS
            lo, hi = float(pair[0]), float(pair[1])
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi):
                raise ValueError(
                    f"tuning.bounds.{k}: need 0 < lower <= 1 <= upper (ratios to the design "
                    f"gain, which must lie inside its box), got ({lo!r}, {hi!r})"
                )
            full.append((lo, hi))
        self.names = names
        self.design_values = tuple(values)
        self.bound_values = tuple(full)
        # Keep the tree order so the flat parameter vector has a fixed layout.
        self.trainable = tuple(k for k in names if k in selected)
        self.treedef = treedef

    @property
    def design(self) -> dict[str, float]:
        """``{gain name: design-rule value}``."""
        return dict(zip(self.names, self.design_values, strict=True))

    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        """``{gain name: (lower, upper)}`` ratios to the design value."""
        return dict(zip(self.names, self.bound_values, strict=True))

    def _tree(self, values):
        return jax.tree.unflatten(self.treedef, list(values))

    # -- theta pytrees -------------------------------------------------------------------

    def init(self, dtype=None):
        """``theta = 0``: the design-rule gains."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return self._tree(jnp.zeros((), dtype) for _ in self.names)

    def mask(self):
        """``True`` for trainable gains (the filter of ``eqx.partition``)."""
        return self._tree(k in self.trainable for k in self.names)

    def partition(self, theta):
        """``(trainable, fixed)`` halves of ``theta``; recombine with ``eqx.combine``."""
        return eqx.partition(theta, self.mask())

    def _named_leaves(self, tree):
        """``{name: leaf or None}`` of a (possibly partitioned) theta pytree."""
        leaves = jax.tree.leaves(tree, is_leaf=lambda x: x is None)
        return dict(zip(self.names, leaves, strict=True))

    def box(self, theta_trainable):
        """Lower and upper bounds of the trainable half, in log-ratios, shaped like it."""
        named = self._named_leaves(theta_trainable)

        def bound(i):
            return self._tree(
                None if x is None else jnp.asarray(math.log(self.bounds[k][i]), x.dtype)
                for k, x in named.items()
            )

        return bound(0), bound(1)

    def project(self, theta_trainable):
        """Project the trainable half onto its box (``optax.projections.projection_box``)."""
        lower, upper = self.box(theta_trainable)
        return optax.projections.projection_box(theta_trainable, lower, upper)

    def gains(self, theta):
        """The controller gains ``design exp(theta)`` (``theta`` complete, both halves)."""
        named = self._named_leaves(theta)
        return self._tree(
            jnp.asarray(self.design[k], jnp.result_type(x)) * jnp.exp(x) for k, x in named.items()
        )

    # -- flat vectors (CMA-ES, forward-mode Jacobians) ------------------------------------

    def flatten(self, theta_trainable):
        """``(vector, unflatten)`` of the trainable half, in :attr:`trainable` order."""
        return ravel_pytree(theta_trainable)

    def theta_from_vector(self, vector, dtype=None):
        """Complete ``theta`` from a vector of the trainable log-ratios (fixed ones at 0)."""
        vector = jnp.asarray(vector, dtype)
        index = {k: i for i, k in enumerate(self.trainable)}
        return self._tree(
            vector[index[k]] if k in index else jnp.zeros((), vector.dtype) for k in self.names
        )

    def vector_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of the trainable log-ratios as two vectors."""
        lo = np.array([math.log(self.bounds[k][0]) for k in self.trainable])
        hi = np.array([math.log(self.bounds[k][1]) for k in self.trainable])
        return lo, hi

    def gains_dict(self, theta) -> dict[str, float]:
        """``{name: value}`` of the gains for ``theta`` (the ``gains.json`` content)."""
        # In float64 (NumPy) so that a float32 run's gains.json holds design * exp(theta)
        # without float32 rounding of the design values.
        return {
            k: float(self.design[k] * np.exp(np.float64(np.asarray(x))))
            for k, x in self._named_leaves(theta).items()
        }

    def gains_from_dict(self, values: dict[str, float], dtype=None):
        """The gains pytree of a flat ``{name: value}`` dict (``gains.json``); checks names."""
        missing = [k for k in self.names if k not in values]
        extra = [k for k in values if k not in self.names]
        if missing or extra:
            raise ValueError(
                f"gains: missing {', '.join(missing) or 'none'}; "
                f"unknown {', '.join(extra) or 'none'}"
            )
        dtype = jnp.result_type(float) if dtype is None else dtype
        return self._tree(jnp.asarray(float(values[k]), dtype) for k in self.names)

    def theta_from_dict(self, values: dict[str, float], dtype=None):
        """``theta = log(values / design)`` of a flat ``{name: value}`` dict."""
        self.gains_from_dict(values)
        dtype = jnp.result_type(float) if dtype is None else dtype
        return self._tree(
            jnp.asarray(math.log(float(values[k]) / self.design[k]), dtype) for k in self.names
        )
