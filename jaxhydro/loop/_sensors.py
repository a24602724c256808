"""Sensors of the closed loop: what the controller measures of the plant (extension point).

A sensor turns the true plant state at sample ``t_k`` into a :class:`Measurement`. The
default, :class:`PressureNoiseSensor`, reads the position exactly (or quantised) and each
chamber pressure with additive Gaussian noise of rms ``plant.pressure_noise_std`` (an
uncertain plant quantity, so each sampled plant has its own noise level).

**Noise at the cost of its use.** The noise of sample ``k`` is drawn inside the loop from a
counter-based generator (one Threefry block of the run's key and the counter ``k``,
:func:`pressure_noise`): nothing is stored per step, memory is independent of the horizon,
and a run's noise depends only on its key and the step index, so the same seed gives the
same noise whatever the chunking or device count of a sweep. Float32 and float64 runs turn the
same random words into normals by two transforms (:func:`pressure_noise`), so they see other
noise of the same distribution. With no key (``noise_key=None`` in :func:`~jaxhydro.simulate`) no
noise is drawn at all.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, PRNGKeyArray

from ..control._systems import Measurement


class AbstractSensor(eqx.Module):
    """Measurement model (module docstring)."""

    @abc.abstractmethod
    def __call__(self, state, plant, key: PRNGKeyArray | None, step: ArrayLike) -> Measurement:
        """Readings of the plant ``state`` at sample ``step``; ``key``: this run's noise key."""
        raise NotImplementedError


def pressure_noise(key: PRNGKeyArray, step: ArrayLike, dtype) -> tuple:
    """Two independent standard normals for sample ``step`` of the run keyed by ``key``.

    One Threefry-2x32 block (JAX's own counter-based generator, ``jax.extend.random``) of the
    key and the counter ``(step, 0)`` gives two 32-bit words, whose top 23 bits each become
    the normals, computed in float32 (then cast to ``dtype``):

    - in a float64 run, each word gives a uniform ``u`` in (-1, 1) and a normal
      ``sqrt(2) erfinv(u)``, the transform of ``jax.random.normal``
      (:func:`normal_from_bits`; tails cut at ``sqrt(2) erfinv(1 - 2^-23) = 5.3`` standard
      deviations, probability 1e-7);
    - in a float32 run, the two words give both normals at once by the Box-Muller transform
      (:func:`box_muller_from_bits`; tails cut at ``sqrt(2 ln 2^23) = 5.65``): a logarithm, a
      square root and two short polynomials where ``erfinv`` costs a ``log1p`` and two
      degree-8 polynomials per normal. A float32 and a float64 run of one scenario therefore
      see other noise of the same distribution. See docs/design.md, Noise transform per dtype.

    Distinct steps are distinct counters, so the draws are independent across steps and
    channels (tested in both dtypes: mean, variance, lag-1 autocorrelation, cross
    correlation, Kolmogorov-Smirnov against the normal CDF). One block per step costs half of
    ``normal(fold_in(key, step))`` (which hashes twice). Keys of another PRNG implementation
    fall back to the latter.

    The block is computed by :func:`threefry_2x32_unrolled`, bit for bit
    ``jax.extend.random.threefry_2x32(key, (step, 0))`` (tested), whose CPU lowering is a
    loop of its five rounds: a loop inside the sweep's step loop, which XLA does not fuse with
    the step's arithmetic. See docs/design.md, Unrolled Threefry.
    """
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if "threefry" not in str(jax.random.key_impl(key)):
            z = jax.random.normal(jax.random.fold_in(key, step), (2,), jnp.float32)
            return z[0].astype(dtype), z[1].astype(dtype)
        key = jax.random.key_data(key)
    key = jnp.asarray(key, jnp.uint32)
    count = jnp.asarray(step).astype(jnp.uint32)
    w0, w1 = threefry_2x32_unrolled(key[..., 0], key[..., 1], count, jnp.zeros_like(count))
    if jnp.dtype(dtype) == jnp.float32:
        return box_muller_from_bits(w0, w1)
    z0, z1 = normal_from_bits(w0), normal_from_bits(w1)
    return z0.astype(dtype), z1.astype(dtype)


# Threefry-2x32's rotation constants, rounds 1-4 and 5-8 (Salmon et al., "Parallel random
# numbers: as easy as 1, 2, 3", SC 2011; the same as JAX's).
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def threefry_2x32_unrolled(
    key0: ArrayLike, key1: ArrayLike, count0: ArrayLike, count1: ArrayLike
) -> tuple:
    """Threefry-2x32 (20 rounds) of the key ``(key0, key1)`` and the counter ``(count0,
    count1)``, all uint32 of one shape: the two output words, equal bit for bit to
    ``jax.extend.random.threefry_2x32(jnp.stack([key0, key1]), jnp.stack([count0, count1]))``
    (tested on random keys and counters), written out round by round so that XLA fuses it
    with the arithmetic around it (:func:`pressure_noise`)."""
    ks = (key0, key1, key0 ^ key1 ^ jnp.uint32(0x1BD11BDA))
    x0, x1 = count0 + ks[0], count1 + ks[1]
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = (x1 << jnp.uint32(r)) | (x1 >> jnp.uint32(32 - r))
            x1 = x1 ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x0, x1


def normal_from_bits(bits: ArrayLike) -> ArrayLike:
    """Standard normals (float32) from 32-bit words: the top 23 bits ``k`` give the uniform
    ``u = (2 k + 1 - 2^23) 2^-23`` in (-1, 1) (odd multiples of 2^-23, symmetric), then
    ``sqrt(2) erfinv(u)``, ``|z| <= 5.3``.

    ``u`` is built in integer arithmetic and converted once, exactly, so no floating-point
    rewrite by the compiler can move it onto +-1 (where ``z`` would be infinite). See
    docs/design.md, Exact uniforms for the noise.
    """
    k = (jnp.asarray(bits, jnp.uint32) >> jnp.uint32(9)).astype(jnp.int32)  # [0, 2^23)
    u = (2 * k + (1 - 2**23)).astype(jnp.float32) * jnp.float32(2.0**-23)  # exact
    return jnp.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)


# Taylor coefficients of sin(x) / x and cos(x) in x^2, to x^8: on |x| <= pi/4 the
# truncation errors are below 3e-9 and 2.5e-8, under float32's half ulp of 1 (6e-8).
_SIN_COEFFS = (-1 / 6, 1 / 120, -1 / 5040, 1 / 362880)
_COS_COEFFS = (-1 / 2, 1 / 24, -1 / 720, 1 / 40320)


def _horner(x2, coeffs):
    acc = jnp.float32(coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = jnp.float32(c) + x2 * acc
    return 1 + x2 * acc


def box_muller_from_bits(bits0: ArrayLike, bits1: ArrayLike) -> tuple:
    """Two independent standard normals (float32) from two 32-bit words, by Box-Muller.

    The top 23 bits ``k0`` of ``bits0`` give the uniform ``u = (k0 + 1) 2^-23`` in (0, 1]
    and the radius ``r = sqrt(-2 ln u)`` (at most ``sqrt(2 ln 2^23) = 5.65``); the top 23
    bits ``k1`` of ``bits1`` the angle ``theta = 2 pi (k1 + 1/2) 2^-23``; the normals are
    ``(r cos theta, r sin theta)``. The angle is reduced in integer arithmetic, exactly: its
    top two bits are the quadrant ``q``, the other 21 the offset ``x`` in (-pi/4, pi/4) from
    the quadrant's middle, so ``theta = q pi/2 + pi/4 + x``, where short polynomials give
    ``sin x`` and ``cos x`` to float32's rounding, and ``cos(pi/4 + x) = (cos x - sin x) /
    sqrt(2)``, ``sin(pi/4 + x) = (cos x + sin x) / sqrt(2)`` (the ``1/sqrt(2)`` taken into
    ``r / sqrt(2) = sqrt(-ln u)``). The uniform and the offset are built from integers and
    converted once, exactly (as in :func:`normal_from_bits`), so ``u`` is never 0 and every
    normal is finite. Tested against numpy's float64 ``log``, ``cos`` and ``sin`` of the
    same words, within 4 eps of the radius, over every value of either word's 23 bits.
    """
    k0 = (jnp.asarray(bits0, jnp.uint32) >> jnp.uint32(9)).astype(jnp.int32)  # [0, 2^23)
    k1 = (jnp.asarray(bits1, jnp.uint32) >> jnp.uint32(9)).astype(jnp.int32)
    u = (k0 + 1).astype(jnp.float32) * jnp.float32(2.0**-23)  # (0, 1], exact
    half_radius = jnp.sqrt(-jnp.log(u))  # r / sqrt(2)
    quadrant = k1 >> 21
    offset = k1 & (2**21 - 1)  # theta - q pi/2 = (offset + 1/2) 2 pi 2^-23
    x = (2 * offset + (1 - 2**21)).astype(jnp.float32) * jnp.float32(np.pi * 2.0**-23)
    x2 = x * x
    sin_x, cos_x = x * _horner(x2, _SIN_COEFFS), _horner(x2, _COS_COEFFS)
    c, s = cos_x - sin_x, cos_x + sin_x  # sqrt(2) cos(pi/4 + x), sqrt(2) sin(pi/4 + x)
    odd = (quadrant & 1) == 1  # a quarter turn: (cos, sin) -> (-sin, cos)
    c, s = jnp.where(odd, -s, c), jnp.where(odd, c, s)
    far = quadrant >= 2  # a half turn: (cos, sin) -> (-cos, -sin)
    c, s = jnp.where(far, -c, c), jnp.where(far, -s, s)
    return half_radius * c, half_radius * s


class PressureNoiseSensor(AbstractSensor):
    """Exact (optionally quantised) position; pressures with Gaussian noise (default sensor).

    ``position_resolution`` [m]: quantisation step of the position encoder (0: exact).
    """

    position_resolution: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if not self.position_resolution >= 0:
            raise ValueError(
                "PressureNoiseSensor.position_resolution: must be >= 0 m, "
                f"got {self.position_resolution!r}"
            )

    def __call__(self, state, plant, key, step):
        y = state.position
        if self.position_resolution > 0:
            y = self.position_resolution * jnp.round(y / self.position_resolution)
        if key is None:
            return Measurement(y, state.p_cap, state.p_rod)
        z1, z2 = pressure_noise(key, step, jnp.result_type(state.p_cap))
        std = plant.pressure_noise_std
        return Measurement(y, state.p_cap + std * z1, state.p_rod + std * z2)
