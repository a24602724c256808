"""A reference through recorded samples: :class:`RecordedReference`, a C2 cubic spline."""

from __future__ import annotations

from pathlib import Path

import interpax
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._util import all_concrete as _all_concrete
from .._util import float_array as _float_array
from ..io._files import read_samples_csv
from ._references import AbstractReference

BC_TYPES = ("not-a-knot", "natural", "clamped")


class RecordedReference(AbstractReference):
    """A reference through recorded samples ``(t_i, y_i)``: a C2 cubic spline.

    Built with interpax's ``CubicSpline`` (the scipy algorithm in JAX; ``bc_type``
    "not-a-knot" by default, "clamped" for zero end slopes, or "natural"); derivatives are
    those of the spline (y_d''' is piecewise constant: it jumps at the samples). Outside
    ``[t_0, t_N]`` the reference holds its end value with zero derivatives. For a smooth
    signal sampled every h the error is O(h^4) in y_d, one power of h less per derivative.

    Array leaves may carry leading batch axes (same number of samples).
    """

    times: Float[Array, "*batch n"]  # sample times, strictly increasing [s]
    coefficients: Float[Array, "*batch 4 n-1"]  # per interval, highest power first [m/s^(3-i)]

    def __init__(self, times, positions, bc_type: str = "not-a-knot"):
        times, positions = _float_array(times), _float_array(positions)
        if bc_type not in BC_TYPES:
            raise ValueError(f"RecordedReference.bc_type: unknown {bc_type!r}; choose {BC_TYPES}")
        if times.ndim != 1 or positions.shape != times.shape:
            raise ValueError(
                "RecordedReference: times and positions must be 1-D of equal length, got "
                f"shapes {times.shape} and {positions.shape} (batch with jax.vmap)"
            )
        if times.shape[0] < 4:
            raise ValueError(f"RecordedReference: needs at least 4 samples, got {times.shape[0]}")
        if _all_concrete(times, positions):
            t, y = np.asarray(times), np.asarray(positions)
            if not np.all(np.isfinite(t)) or not np.all(np.isfinite(y)):
                raise ValueError("RecordedReference: times and positions must be finite")
            bad = np.flatnonzero(np.diff(t) <= 0)
            if bad.size:
                i = int(bad[0]) + 1
                raise ValueError(
                    f"RecordedReference.times: sample {i} (t = {t[i]!r}) does not increase "
                    f"from sample {i - 1} (t = {t[i - 1]!r})"
                )
        # interpax builds the spline with implicit rank promotion.
        with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
            spline = interpax.CubicSpline(times, positions, bc_type=bc_type, check=False)
        self.times = spline.x
        self.coefficients = spline.c

    @classmethod
    def from_csv(cls, path: str | Path, bc_type: str = "not-a-knot") -> RecordedReference:
        """Load samples from a CSV file with header ``t [s],y [m]`` (time increasing).

        ``ValueError`` names the column and row of a bad file (missing column, wrong unit,
        non-numeric or non-finite value, time not increasing, fewer than 4 rows).
        """
        t, y = read_samples_csv(path, (("t", "s"), ("y", "m")), min_rows=4)
        return cls(t, y, bc_type)

    def __call__(self, t):
        times, c = self.times, self.coefficients
        t = jnp.asarray(t, times.dtype)
        tc = jnp.clip(t, times[0], times[-1])
        i = jnp.clip(jnp.searchsorted(times, tc, side="right"), 1, times.shape[0] - 1) - 1
        h = tc - times[i]
        c3, c2, c1, c0 = c[0, i], c[1, i], c[2, i], c[3, i]
        inside = (t >= times[0]) & (t <= times[-1])
        y = c0 + h * (c1 + h * (c2 + h * c3))
        v = jnp.where(inside, c1 + h * (2.0 * c2 + 3.0 * h * c3), 0.0)
        a = jnp.where(inside, 2.0 * c2 + 6.0 * h * c3, 0.0)
        j = jnp.where(inside, 6.0 * c3, 0.0)
        return y, v, a, j


__all__ = ["BC_TYPES", "RecordedReference"]
