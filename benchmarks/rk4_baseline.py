"""Hand-written fixed-step RK4 of the closed loop: the benchmark's "plain JAX" baseline.

The same equations, controller (eqs. 20-21, model-based F_d'), digital observer
(eqs. 23-25, forward Euler at T) and metrics as :func:`jaxhydro.simulate` with its default
options (RK4, ``substeps`` per control period, zero-order hold, spool lag in closed form),
written directly on tuples of ``jnp`` arrays: no diffrax, no ``eqx.Module`` state, no
trajectory. Batch it with ``jax.vmap``. The benchmark checks that it gives the same metrics
as ``simulate`` before timing either.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import jaxhydro as jh


def _rsqrt_flow(dp, ptr):
    # regularised signed square root of the orifice model (jaxhydro.plant.regularised_sqrt):
    # dp (dp^2 + ptr^2)^(-1/4), written without a reciprocal square root (slow in float64)
    s = dp * dp + ptr * ptr
    r = jnp.sqrt(jnp.sqrt(s))
    return dp * (r * r * r) / s


def simulate_rk4(
    plant: jh.PlantParams,
    gains: jh.Gains,
    model: jh.NominalModel,
    *,
    duration: float = 20.0,
    period: float = 0.002,
    substeps: int = 2,
    metric_start: float = 1.0,
    friction_compensation: bool = True,
    initial_pressures=None,
    noise_key=None,
):
    """Closed loop with a hand-written RK4; returns ``(metrics dict, status)``.

    ``initial_pressures``: ``(p1, p2)`` [Pa], default the null pressures. ``noise_key``:
    pressure-sensor noise of rms ``plant.pressure_noise_std``, drawn step by step from the same
    counter-based stream as ``simulate``'s sensor. ``status`` is 1 where the state became
    non-finite.
    """
    p = plant
    a1, a2, L = p.area_cap, p.area_rod, p.stroke
    dtype = jnp.result_type(a1, gains.K, float)
    n = int(round(duration / period))
    h = period / substeps
    final_start = duration * 0.9

    # --- reference y_d = L/2 + 0.4 L sin(0.1 pi t) (nominal stroke), and derivatives
    center, amp, om = 0.5 * model.stroke, 0.4 * model.stroke, 0.1 * jnp.pi

    def reference(t):
        s, c = jnp.sin(om * t), jnp.cos(om * t)
        return center + amp * s, amp * om * c, -amp * om**2 * s, -amp * om**3 * c

    # --- plant vector field for a spool opening s (eqs. 1-3 read as in the model notes)
    def vector_field(y, v, p1, p2, s):
        vol1 = p.dead_volume_cap + a1 * y
        vol2 = p.dead_volume_rod + a2 * (L - y)
        ext = s >= 0
        dp1 = jnp.where(ext, p.supply_pressure - p1, p1 - p.tank_pressure)
        dp2 = jnp.where(ext, p2 - p.tank_pressure, p.supply_pressure - p2)
        q1 = p.valve_flow_gain * s * _rsqrt_flow(dp1, p.transition_pressure)
        q2 = p.valve_flow_gain * s * _rsqrt_flow(dp2, p.transition_pressure)
        leak = p.leakage * (p1 - p2)
        stribeck = jnp.exp(-((v / p.stribeck_velocity) ** 2))
        coulomb = (
            p.coulomb_friction + (p.stribeck_ratio - 1.0) * p.coulomb_friction * stribeck
        ) * jnp.tanh(v / p.friction_smoothing_velocity)
        below, above = jnp.minimum(y, 0.0), jnp.maximum(y - L, 0.0)
        contact = (y < 0) | (y > L)
        stop = -p.end_stop_stiffness * (below + above) + jnp.where(
            contact, -p.end_stop_damping * v, 0.0
        )
        accel = (
            a1 * p1 - a2 * p2 - p.viscous_friction * v - coulomb - p.external_load + stop
        ) / p.mass
        r1 = p.bulk_modulus / vol1 * (q1 - a1 * v - leak)
        r2 = p.bulk_modulus / vol2 * (-q2 + a2 * v + leak)
        r1 = jnp.where(((p1 <= 0) & (r1 < 0)) | ((p1 >= p.relief_pressure) & (r1 > 0)), 0.0, r1)
        r2 = jnp.where(((p2 <= 0) & (r2 < 0)) | ((p2 >= p.relief_pressure) & (r2 > 0)), 0.0, r2)
        return v, accel, r1, r2

    tau = p.spool_time_constant
    safe_tau = jnp.where(tau > 0, tau, 1.0)

    def spool(u, s0, elapsed):
        return u + (s0 - u) * jnp.where(tau > 0, jnp.exp(-elapsed / safe_tau), 0.0)

    def axpy(x, a, k):
        return tuple(xi + a * ki for xi, ki in zip(x, k, strict=True))

    def rk4_period(x, u, s0):
        for i in range(substeps):
            e0 = i * h
            k1 = vector_field(*x, spool(u, s0, e0))
            k2 = vector_field(*axpy(x, 0.5 * h, k1), spool(u, s0, e0 + h / 2))
            k3 = vector_field(*axpy(x, 0.5 * h, k2), spool(u, s0, e0 + h / 2))
            k4 = vector_field(*axpy(x, h, k3), spool(u, s0, e0 + h))
            x = tuple(
                xi + h * (k1i / 6 + k2i / 3 + k3i / 3 + k4i / 6)
                for xi, k1i, k2i, k3i, k4i in zip(x, k1, k2, k3, k4, strict=True)
            )
        y, v, p1, p2 = x
        return (
            y,
            v,
            jnp.clip(p1, 0.0, p.relief_pressure),
            jnp.clip(p2, 0.0, p.relief_pressure),
        )

    # --- controller (nominal model only)
    m = model

    def control(y, v_hat, p1, p2, f_d, f_d_rate):
        vol1 = m.dead_volume_cap + m.area_cap * y
        vol2 = m.dead_volume_rod + m.area_rod * (m.stroke - y)
        force = m.area_cap * p1 - m.area_rod * p2
        drift = -m.bulk_modulus * (m.area_cap**2 / vol1 + m.area_rod**2 / vol2) * v_hat - (
            m.bulk_modulus * m.leakage * (p1 - p2) * (m.area_cap / vol1 + m.area_rod / vol2)
        )
        num = f_d_rate - drift - gains.K * jnp.tanh((force - f_d) / gains.phi)
        ext = num >= 0
        dp1 = jnp.where(ext, m.supply_pressure - p1, p1 - m.tank_pressure)
        dp2 = jnp.where(ext, p2 - m.tank_pressure, m.supply_pressure - p2)
        z = (
            m.area_cap * _rsqrt_flow(dp1, m.transition_pressure) / vol1
            + m.area_rod * _rsqrt_flow(dp2, m.transition_pressure) / vol2
        )
        z_floor = (
            1e-3
            * m.area_cap
            * jnp.sqrt(m.supply_pressure)
            / (m.dead_volume_cap + m.dead_volume_rod)
        )
        u_raw = num / (m.c_gain * jnp.maximum(z, z_floor))
        return jnp.clip(u_raw, -m.max_voltage, m.max_voltage), u_raw

    def step(carry, xs):
        (y, v, p1, p2), (yh, vh, fh), s0, u_prev, acc, status = carry
        k = xs
        if noise_key is None:
            n1 = n2 = jnp.zeros((), dtype)
        else:
            # The same counter-based stream as jaxhydro's sensor (the noise generator is
            # shared so that both loops see the same noise; the loop is what is compared).
            z = jnp.stack(jh.loop.pressure_noise(noise_key, k, dtype))
            noise = z * p.pressure_noise_std
            n1, n2 = noise[0], noise[1]
        t = k.astype(dtype) * period
        yd, yd1, yd2, yd3 = reference(t)
        p1m, p2m = p1 + n1, p2 + n2  # measured pressures
        force_m = m.area_cap * p1m - m.area_rod * p2m
        # observer, eqs. 23-25
        sigma = gains.M * jnp.tanh((y - yh) / gains.gamma)
        dyh = vh + sigma / m.mass
        dvh = (force_m - m.viscous_friction * vh - fh + gains.L1 * sigma) / m.mass
        dfh = -gains.L2 * sigma
        # eq. 21 and its model-based derivative
        g_hat = m.viscous_friction * vh + (fh if friction_compensation else m.external_load)
        f_d = m.mass * yd2 - gains.k_v * (vh - yd1) - gains.k_p * (y - yd) + g_hat
        f_d_rate = (
            m.mass * yd3
            - gains.k_v * (dvh - yd2)
            - gains.k_p * (vh - yd1)
            + m.viscous_friction * dvh
            + (dfh if friction_compensation else 0.0)
        )
        u, u_raw = control(y, vh, p1m, p2m, f_d, f_d_rate)
        x_next = rk4_period((y, v, p1, p2), u, s0)
        obs_next = (yh + period * dyh, vh + period * dvh, fh + period * dfh)
        s_next = spool(u, s0, period)
        # metrics (as jaxhydro.loop._metrics)
        active = (t >= metric_start).astype(dtype)
        final = (t >= final_start).astype(dtype)
        e = y - yd
        ef = a1 * p1 - a2 * p2 - f_d
        du = jnp.where(k > 0, u - u_prev, 0.0)
        sat = (jnp.abs(u_raw) >= m.max_voltage).astype(dtype)
        cnt, se, me, sf, ss, tv, cf, sfin = acc
        acc = (
            cnt + active,
            se + active * e * e,
            jnp.maximum(me, active * jnp.abs(e)),
            sf + active * ef * ef,
            ss + active * sat,
            tv + active * jnp.abs(du),
            cf + final,
            sfin + final * e * e,
        )
        finite = jnp.isfinite(jnp.stack([*x_next, *obs_next])).all()
        status = status | jnp.where(finite, 0, 1)
        return (x_next, obs_next, s_next, u, acc, status), None

    y0 = center + jnp.zeros((), dtype)
    p10, p20 = jh.plant.null_pressures(plant) if initial_pressures is None else initial_pressures
    zero = jnp.zeros((), dtype)
    x0 = (y0, zero, jnp.asarray(p10, dtype) + zero, jnp.asarray(p20, dtype) + zero)
    obs0 = (y0, zero, jnp.asarray(m.external_load, dtype) + zero)
    acc0 = (zero,) * 8
    carry0 = (x0, obs0, zero, zero, acc0, jnp.asarray(0, jnp.int32))
    (_, _, _, _, acc, status), _ = jax.lax.scan(step, carry0, jnp.arange(n))
    cnt, se, me, sf, ss, tv, cf, sfin = acc

    def rms(s, c):
        return jnp.sqrt(jnp.maximum(s / jnp.maximum(c, 1.0), 1e-30))

    metrics = {
        "rms_position_error_m": rms(se, cnt),
        "max_position_error_m": me,
        "rms_force_error_N": rms(sf, cnt),
        "steady_state_error_m": rms(sfin, cf),
        "saturation_fraction": ss / jnp.maximum(cnt, 1.0),
        "control_total_variation_V": tv,
    }
    return metrics, status
