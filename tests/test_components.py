"""The composable loop: each part swapped by one new class, with no edit to the loop.

Custom references, loads, controllers, observers and metrics defined here run through
simulate, simulate_scenarios and run_sweep; the shipped alternatives (direction-dependent
gains, PID baseline, task metrics, sensor noise, validity status) are checked against values
computed independently from the saved trajectory or from their defining formulas.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

import jaxhydro as jh

PLANT = jh.load_axis("bucket")
GAINS = jh.design_gains(PLANT)
SHORT = jh.SimulationOptions(duration=1.0, metric_start=0.2)


def _run(plant=PLANT, gains=GAINS, **kwargs):
    options = kwargs.pop("options", SHORT)
    model = kwargs.pop("model", None)
    return jax.jit(lambda p, g: jh.simulate(p, g, model, options=options, **kwargs))(plant, gains)


# -- extension classes, as a user would write them ----------------------------------------


class HoldReference(jh.loop.AbstractReference):
    """A quintic rest-to-rest move from y0 to y0 + distance over [0, t1], then held."""

    y0: float
    distance: float
    t1: float

    def __call__(self, t):
        s = jnp.clip(t / self.t1, 0.0, 1.0)
        inside = (t > 0) & (t < self.t1)
        d, T = self.distance, self.t1
        y = self.y0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
        v = d / T * (30 * s**2 - 60 * s**3 + 30 * s**4)
        a = d / T**2 * (60 * s - 180 * s**2 + 120 * s**3)
        j = jnp.where(inside, d / T**3 * (60 - 360 * s + 360 * s**2), 0.0)
        return y, v, a, j


class SpringLoad(jh.plant.AbstractLoad):
    """F = k (y - y0): a linear spring opposing extension beyond y0 [N]."""

    stiffness: float
    y0: float

    def __call__(self, t, position, velocity):
        return self.stiffness * (position - self.y0)


class ConstantCommand(jh.control.AbstractController):
    """u = u0 whatever happens (open loop)."""

    u0: float

    def __call__(self, inputs, state, model, options):
        u = jnp.clip(self.u0 + jnp.zeros_like(inputs.t), -model.max_voltage, model.max_voltage)
        return jh.control.ControlOutput(u, u, inputs.force, jnp.zeros_like(u)), state


class PeakCommand(jh.loop.AbstractMetric):
    """max |u| over the whole horizon [V]."""

    @property
    def names(self):
        return ("peak_command_V",)

    def init(self, dtype):
        return jnp.zeros((), dtype)

    def update(self, acc, sample, plant):
        return jnp.maximum(acc, jnp.abs(sample.u))

    def finalize(self, acc):
        return {"peak_command_V": acc}


class BiasedObserver(jh.control.AbstractObserver):
    """The paper's observer with a constant bias on its speed estimate [m/s]."""

    inner: jh.control.SlidingObserver
    bias: float

    def init(self, position, model):
        return self.inner.init(position, model)

    def __call__(self, state, position, force, model, period):
        est, nxt = self.inner(state, position, force, model, period)
        return eqx.tree_at(lambda e: e.velocity_hat, est, est.velocity_hat + self.bias), nxt


def _paper_system(gains=GAINS):
    return jh.control.as_control_system(gains)


# -- one new class each ------------------------------------------------------------------


def test_custom_reference_load_and_metric_run_unchanged():
    ref = HoldReference(0.1, 0.05, 0.5)
    load = SpringLoad(2.0e4, 0.1)
    r = _run(reference=ref, load=load, metrics=(PeakCommand(),))
    assert int(r.status) == jh.RESULTS.ok
    traj = r.trajectory
    t = np.asarray(traj.t)
    np.testing.assert_allclose(traj.reference, np.asarray(ref(t)[0]), rtol=0, atol=1e-15)
    # The recorded load is the spring at the recorded positions.
    np.testing.assert_allclose(traj.load, 2.0e4 * (np.asarray(traj.position) - 0.1), rtol=1e-12)
    # The metric equals the maximum of the recorded commands.
    assert float(r.extra_metrics["peak_command_V"]) == pytest.approx(np.max(np.abs(traj.u)))
    # The loop tracks the ramp-and-hold against the spring (a working composition).
    assert float(r.metrics.rms_position_error_m) < 1e-3


def test_load_enters_the_force_balance():
    # Held at rest by its controller against a constant task load, the hydraulic force must
    # carry gravity load + task load (quasi-static balance, friction zero at rest).
    ref = HoldReference(0.15, 0.0, 1.0)
    extra = 3000.0
    r = _run(
        reference=ref, load=jh.plant.ConstantLoad(extra), options=jh.SimulationOptions(duration=2.0)
    )
    force_end = float(r.trajectory.force[-1])
    assert force_end == pytest.approx(float(PLANT.external_load) + extra, rel=1e-3)


def test_custom_controller_and_extra_metric_in_sweeps():
    scen = jh.sample_scenarios(jax.random.key(3), PLANT, 3)
    system = jh.ControlSystem(ConstantCommand(1.0), _paper_system().observer)
    opts = jh.SimulationOptions(duration=0.2, metric_start=0.05)
    sweep = jh.run_sweep(scen, system, options=opts, metrics=(PeakCommand(),), chunk_size=2)
    np.testing.assert_allclose(sweep.extra_metrics["peak_command_V"], 1.0)
    batch = jh.batch.simulate_scenarios(scen, system, options=opts, metrics=(PeakCommand(),))
    np.testing.assert_allclose(batch.extra_metrics["peak_command_V"], 1.0)
    summary = jh.summarize(sweep)
    assert summary["peak_command_V"]["max"] == pytest.approx(1.0)


def test_metric_names_must_be_unique():
    with pytest.raises(ValueError, match="peak_command_V"):
        jh.simulate(PLANT, GAINS, options=SHORT, metrics=(PeakCommand(), PeakCommand()))


def test_task_and_reference_are_exclusive():
    with pytest.raises(ValueError, match="task"):
        jh.simulate(
            PLANT, GAINS, options=SHORT, task=object(), reference=HoldReference(0.1, 0.0, 1.0)
        )


# -- controllers -----------------------------------------------------------------------


def test_directional_controller_with_equal_sets_is_the_paper_controller_exactly():
    paper = _run()
    system = jh.ControlSystem(
        jh.control.DirectionalSlidingModeController.from_gains(GAINS), _paper_system().observer
    )
    directional = _run(gains=system)
    for name in ("position", "p_cap", "p_rod", "u", "force_desired"):
        np.testing.assert_array_equal(
            getattr(directional.trajectory, name), getattr(paper.trajectory, name), err_msg=name
        )


def test_directional_controller_switches_with_the_reference_direction():
    # The paper sinusoid extends for t < 5 s and retracts for 5 s < t < 15 s.
    opts = jh.SimulationOptions(duration=8.0, metric_start=1.0)
    soft = jh.control.DirectionalSlidingModeController(
        GAINS.K, GAINS.phi, GAINS.k_p, GAINS.k_v, 0.3 * GAINS.k_p, 0.3 * GAINS.k_v
    )
    # Off the nominal valve gain, where the position loop has errors to correct (at the
    # matched nominal the feedforward leaves micrometres whatever k_p).
    weak = eqx.tree_at(lambda p: p.valve_flow_gain, PLANT, 0.7 * PLANT.valve_flow_gain)
    model = jh.NominalModel.from_plant(PLANT)
    a = _run(weak, options=opts, model=model)
    b = _run(weak, jh.ControlSystem(soft, _paper_system().observer), options=opts, model=model)
    t = np.asarray(a.trajectory.t)
    err_a = np.abs(np.asarray(a.trajectory.position - a.trajectory.reference))
    err_b = np.abs(np.asarray(b.trajectory.position - b.trajectory.reference))
    extending = (t > 1.0) & (t < 3.0)
    retracting = (t > 6.5) & (t < 8.0)
    # Extending: the same gains (w = 1 - 3e-7): the same errors to a few parts in 1e4.
    np.testing.assert_allclose(err_b[extending], err_a[extending], rtol=1e-3, atol=1e-9)
    # Retracting with 0.3x the position gains: visibly larger errors.
    assert np.sqrt(np.mean(err_b[retracting] ** 2)) > 1.5 * np.sqrt(np.mean(err_a[retracting] ** 2))


def test_pid_law_and_anti_windup_against_the_formula():
    model = jh.NominalModel.from_plant(PLANT)
    pid = jh.control.PIDController(k_p=200.0, k_i=50.0, k_d=3.0, k_ff=40.0)
    est = jh.control.ObserverEstimate(0.1, 0.01, 0.0, 0.0, 0.0)
    meas = jh.control.Measurement(0.1, 5e6, 5e6)
    opts = jh.SimulationOptions()

    def call(y_d, v_d, integral):
        inputs = jh.control.ControllerInput(0.0, 1, (y_d, v_d, 0.0, 0.0), meas, 1234.0, est)
        return pid(inputs, jnp.asarray(integral), model, opts)

    out, integral = call(0.102, 0.03, 1e-4)
    expected = 40.0 * 0.03 + 200.0 * 0.002 + 50.0 * 1e-4 + 3.0 * (0.03 - 0.01)
    assert float(out.u) == pytest.approx(expected, rel=1e-12)
    assert float(integral) == pytest.approx(1e-4 + 0.002 * 0.002, rel=1e-12)
    assert float(out.force_desired) == 1234.0  # no force loop: F_d reported as F
    # Saturated in the direction of the error: the integral is frozen.
    out, integral = call(0.2, 0.3, 1e-4)
    assert float(out.u) == 10.0 and float(out.u_unsaturated) > 10.0
    assert float(integral) == 1e-4


@pytest.mark.parametrize("axis", jh.AXES)
def test_design_rule_pid_tracks_without_limit_cycle(axis):
    plant = jh.load_axis(axis)
    system = jh.control.design_control_system(plant, "pid")
    opts = jh.SimulationOptions(duration=6.0)
    r = _run(plant, system, options=opts)
    assert int(r.status) == jh.RESULTS.ok
    assert float(r.metrics.rms_position_error_m) < 2e-3
    # No chattering: the command's total variation stays that of a smooth reference.
    assert float(r.metrics.control_total_variation_V) < 50.0


def test_unknown_controller_kind_is_a_value_error():
    with pytest.raises(ValueError, match="controller"):
        jh.control.design_control_system(PLANT, "lqr")


# -- metrics against the trajectory ------------------------------------------------------


def test_task_metrics_against_the_saved_trajectory():
    ref = HoldReference(0.1, 0.05, 0.4)  # moves for 0.4 s, then rests
    metrics = (
        jh.loop.MotionRestError(),
        jh.loop.PressureMetrics(),
        jh.loop.HydraulicEnergy(),
        jh.loop.SettlingTime(),
    )
    r = _run(reference=ref, metrics=metrics)
    tr, m = r.trajectory, r.extra_metrics
    t = np.asarray(tr.t)
    e = np.asarray(tr.position - tr.reference)
    v_d = np.asarray(ref(t)[1])
    active = t >= SHORT.metric_start
    moving = np.abs(v_d) >= 1e-3
    rms = lambda x: np.sqrt(np.mean(x**2))  # noqa: E731
    assert float(m["rms_error_moving_m"]) == pytest.approx(rms(e[active & moving]), rel=1e-10)
    assert float(m["rms_error_resting_m"]) == pytest.approx(rms(e[active & ~moving]), rel=1e-10)
    p1, p2 = np.asarray(tr.p_cap), np.asarray(tr.p_rod)
    assert float(m["peak_p_cap_Pa"]) == np.max(p1)
    assert float(m["peak_p_rod_Pa"]) == np.max(p2)
    near = np.minimum(p1, p2) < 1e5
    assert float(m["time_near_cavitation_s"]) == pytest.approx(0.002 * near.sum(), abs=1e-12)
    # Energy from the supply: turbulent orifice law written out here.
    u = np.asarray(tr.u)
    ps, ptr, kv = (
        float(getattr(PLANT, k))
        for k in ("supply_pressure", "transition_pressure", "valve_flow_gain")
    )
    sq = lambda dp: dp / (dp**2 + ptr**2) ** 0.25  # noqa: E731
    q_supply = np.where(u >= 0, kv * u * sq(ps - p1), -kv * u * sq(ps - p2))
    energy = np.sum(0.002 * ps * np.maximum(q_supply, 0.0))
    assert float(m["hydraulic_energy_J"]) == pytest.approx(energy, rel=1e-10)
    # Settling (its definition): the rest phase starts at the first sample after the move
    # with |y_d'| < 1e-4 m/s; the time from there to the last sample outside the 1 mm band.
    resting = np.abs(v_d) < 1e-4
    start = t[np.argmax(~resting)]  # first moving sample
    start = t[(t > start) & resting][0]
    outside = (t >= start) & (np.abs(e) > 1e-3)
    assert outside.any()
    expected = t[outside].max() + 0.002 - start
    assert float(m["settling_time_s"]) == pytest.approx(expected, abs=1e-9)
    assert float(m["rest_phases"]) == 1.0


def test_settling_time_sees_a_slow_controller():
    ref = HoldReference(0.1, 0.08, 0.25)
    slow = jh.ControlSystem(
        jh.control.SlidingModeController(GAINS.K, GAINS.phi, 0.02 * GAINS.k_p, 0.14 * GAINS.k_v),
        _paper_system().observer,
    )
    fast = _run(reference=ref, metrics=(jh.loop.SettlingTime(),))
    lazy = _run(gains=slow, reference=ref, metrics=(jh.loop.SettlingTime(),))
    assert (
        float(lazy.extra_metrics["settling_time_s"])
        > float(fast.extra_metrics["settling_time_s"]) + 0.05
    )


# -- sensor noise ----------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_noise_statistics(dtype):
    # float64: sqrt(2) erfinv of each word; float32: Box-Muller of the block's two words.
    key = jax.random.key(11)
    steps = jnp.arange(20_000)
    z = jax.vmap(lambda k: jnp.stack(jh.loop.pressure_noise(key, k, dtype)))(steps)
    assert z.dtype == dtype
    z = np.asarray(z, np.float64)
    n = z.shape[0]
    assert np.all(np.abs(z.mean(axis=0)) < 4 / np.sqrt(n))
    # Variance within 4 standard errors of 1 (var of a sample variance ~ 2/n).
    assert np.all(np.abs(z.var(axis=0) - 1) < 4 * np.sqrt(2 / n))
    for c in range(2):
        lag1 = np.corrcoef(z[:-1, c], z[1:, c])[0, 1]
        assert abs(lag1) < 4 / np.sqrt(n)
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 4 / np.sqrt(n)
    # Box-Muller's pair is independent, not only uncorrelated: the squares are uncorrelated
    # too (their correlation is 0 for independent normals; a shared radius would give > 0).
    assert abs(np.corrcoef(z[:, 0] ** 2, z[:, 1] ** 2)[0, 1]) < 4 / np.sqrt(n)
    # The distribution itself: Kolmogorov-Smirnov against the standard normal CDF, per
    # channel and for the channels pooled (and kurtosis 3 within 4 standard errors, 24/n).
    from scipy import stats

    for x in (z[:, 0], z[:, 1], z.ravel()):
        assert stats.kstest(x, "norm").pvalue > 1e-3
    assert abs(stats.kurtosis(z.ravel(), fisher=False) - 3) < 4 * np.sqrt(24 / (2 * n))
    # Another key gives other numbers.
    other = jnp.stack(jh.loop.pressure_noise(jax.random.key(12), 0, dtype))
    assert not np.allclose(np.asarray(other, np.float64), z[0])


def test_float64_noise_is_the_float32_erfinv_draw_cast():
    # float64 runs keep the transform of earlier versions, computed in float32 and cast
    # (results of the published float64 tables unchanged bit for bit).
    from jaxhydro.loop._sensors import normal_from_bits, threefry_2x32_unrolled

    key = jax.random.key(11)
    steps = jnp.arange(50, dtype=jnp.uint32)
    z = jax.vmap(lambda k: jnp.stack(jh.loop.pressure_noise(key, k, jnp.float64)))(steps)
    data = jax.random.key_data(key)
    w0, w1 = threefry_2x32_unrolled(data[0], data[1], steps, jnp.zeros_like(steps))
    ref = jnp.stack([normal_from_bits(w0), normal_from_bits(w1)], axis=1)
    assert ref.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(z), np.asarray(ref, np.float64))


def _check_box_muller(stride: int):
    """The float32 transform against numpy's float64 log, cos and sin of the same words
    (an independent evaluation of ``r cos theta``, ``r sin theta``), for random words and for
    every ``stride``-th value of the radius's 23 bits and of the angle's (and both ends):
    finite, within 4 eps of the radius, the extreme radius sqrt(2 ln 2^23), and a symmetric
    angle grid."""
    from jaxhydro.loop._sensors import box_muller_from_bits

    eps = np.finfo(np.float32).eps

    def reference(w0, w1):
        k0 = (np.asarray(w0) >> 9).astype(np.float64)
        k1 = (np.asarray(w1) >> 9).astype(np.float64)
        r = np.sqrt(-2 * np.log((k0 + 1) * 2.0**-23))
        theta = 2 * np.pi * (k1 + 0.5) * 2.0**-23
        return r, r * np.cos(theta), r * np.sin(theta)

    def words(k):
        return (np.asarray(k, np.uint32) << np.uint32(9)) | np.uint32(0x1FF)

    f = jax.jit(jax.vmap(box_muller_from_bits))
    rng = np.random.default_rng(9)
    w = rng.integers(0, 2**32, size=(2, 200_000), dtype=np.uint32)
    every = words(np.union1d(np.arange(0, 2**23, stride), [2**23 - 1]))
    for w0, w1 in ((w[0], w[1]), (every, rng.permutation(every)), (rng.permutation(every), every)):
        z0, z1 = (np.asarray(x, np.float64) for x in f(jnp.asarray(w0), jnp.asarray(w1)))
        assert np.all(np.isfinite(z0)) and np.all(np.isfinite(z1))
        r, c, s = reference(w0, w1)
        # errors relative to the radius (the scale of both coordinates), plus a tiny floor
        assert np.max(np.abs(z0 - c) / (r + 1e-30)) < 4 * eps
        assert np.max(np.abs(z1 - s) / (r + 1e-30)) < 4 * eps
    radius = np.hypot(z0, z1)  # w0 = every word: every radius, both ends included
    assert radius.max() == pytest.approx(np.sqrt(2 * 23 * np.log(2)), rel=1e-6)
    assert radius.min() == 0  # u = 1
    # the angle grid is symmetric: the words k and 2^23 - 1 - k give mirrored angles
    k = np.arange(0, 2**22, stride)
    one = jnp.full(k.shape, (2**22) << 9, jnp.uint32)  # a fixed radius word
    a0, a1 = (np.asarray(x) for x in f(one, jnp.asarray(words(k))))
    b0, b1 = (np.asarray(x) for x in f(one, jnp.asarray(words(2**23 - 1 - k))))
    np.testing.assert_array_equal(a1, -b1)
    np.testing.assert_array_equal(a0, b0)


def test_box_muller_against_numpy():
    """Random words and every 61st value of each 23-bit field (the slow tier: every value)."""
    _check_box_muller(61)


@pytest.mark.slow
def test_box_muller_over_every_word():
    _check_box_muller(1)


def test_unrolled_threefry_is_jax_threefry_bit_for_bit():
    """The noise's hash, written out round by round for speed, against JAX's own
    jax.extend.random.threefry_2x32 (the reference), on random keys and counters, under jit
    and vmap; and pressure_noise is that block's words through box_muller_from_bits
    (float32) and normal_from_bits (float64), so the noise stream is JAX's Threefry of
    (step, 0)."""
    from jax.extend.random import threefry_2x32

    from jaxhydro.loop._sensors import (
        box_muller_from_bits,
        normal_from_bits,
        threefry_2x32_unrolled,
    )

    rng = np.random.default_rng(5)
    words = jnp.asarray(rng.integers(0, 2**32, size=(4, 3000), dtype=np.uint32))
    words = words.at[:, :4].set(jnp.asarray([[0, 0, 2**32 - 1, 2**32 - 1]] * 4, jnp.uint32).T)
    ours = jax.jit(jax.vmap(threefry_2x32_unrolled))(*words)
    ref = jax.vmap(lambda k0, k1, c0, c1: threefry_2x32(jnp.stack([k0, k1]), jnp.stack([c0, c1])))(
        *words
    )
    np.testing.assert_array_equal(np.asarray(ours[0]), np.asarray(ref[:, 0]))
    np.testing.assert_array_equal(np.asarray(ours[1]), np.asarray(ref[:, 1]))
    key = jax.random.key(21)
    steps = jnp.arange(0, 2**32 - 1, 2**22, dtype=jnp.uint32)
    bits = jax.vmap(
        lambda k: threefry_2x32(jax.random.key_data(key), jnp.stack([k, jnp.uint32(0)]))
    )(steps)
    for dtype in (jnp.float32, jnp.float64):
        z = jax.jit(jax.vmap(lambda k, d=dtype: jnp.stack(jh.loop.pressure_noise(key, k, d))))(
            steps
        )
        if dtype == jnp.float32:
            # compiled alike: XLA:CPU rounds the fused arithmetic otherwise under jit than
            # op by op eagerly (1-2 float32 ulps apart)
            pair = jax.jit(jax.vmap(lambda b: jnp.stack(box_muller_from_bits(b[0], b[1]))))
            np.testing.assert_array_equal(np.asarray(z), np.asarray(pair(bits)))
        else:
            # the float32 erfinv feeding a float64 cast rounds otherwise under jit than
            # eagerly (a few float32 ulps of 1; the float64 program is the one of the
            # versions before the float32 transform changed)
            ref = np.asarray(normal_from_bits(bits), np.float64)
            np.testing.assert_allclose(np.asarray(z), ref, rtol=0, atol=4e-7)


def test_noise_transform_is_finite_and_the_same_under_jit_for_every_word():
    from jaxhydro.loop._sensors import normal_from_bits

    # every value of the 23 bits used (the low 9 bits are dropped), under jit + vmap, where
    # XLA fuses the arithmetic: an earlier float construction gave -inf for the word 0
    words = (jnp.arange(2**23, dtype=jnp.uint32) << jnp.uint32(9)) | jnp.uint32(0x1FF)
    z = np.asarray(jax.jit(jax.vmap(normal_from_bits))(words))
    assert np.all(np.isfinite(z))
    bound = np.sqrt(2.0) * special.erfinv(1 - 2.0**-23)
    assert np.max(np.abs(z)) == pytest.approx(bound, rel=1e-5)
    np.testing.assert_array_equal(z, -z[::-1])  # symmetric: k and 2^23 - 1 - k
    # the same numbers eagerly as compiled (a sample), so no step of a sweep sees other noise
    sample = words[:: 2**13]
    np.testing.assert_array_equal(np.asarray(normal_from_bits(sample)), z[:: 2**13])
    # against scipy's inverse error function of the same uniforms
    k = np.arange(0, 2**23, 2**13)
    u = (2 * k + 1 - 2**23) * 2.0**-23
    np.testing.assert_allclose(z[:: 2**13], np.sqrt(2) * special.erfinv(u), rtol=2e-5, atol=1e-6)


def test_noise_is_independent_of_chunking_and_really_used():
    scen = jh.sample_scenarios(jax.random.key(5), PLANT, 4)
    # Substeps in a loop: three programs (chunks of 1 and 3, no noise) that compile faster.
    opts = jh.SimulationOptions(duration=0.3, metric_start=0.05, unroll_substeps=False)
    a = jh.run_sweep(scen, GAINS, options=opts, chunk_size=1)
    b = jh.run_sweep(scen, GAINS, options=opts, chunk_size=3)
    # Equal to rounding (other vector widths compile to other kernels); another noise
    # realisation would change these metrics by percent.
    for name in jh.loop.METRIC_NAMES:
        np.testing.assert_allclose(
            getattr(a.metrics, name), getattr(b.metrics, name), rtol=1e-12, err_msg=name
        )
    quiet = scen.take(np.arange(4))
    quiet = jh.Scenarios(
        eqx.tree_at(lambda p: p.pressure_noise_std, quiet.plant, jnp.zeros(4)),
        quiet.initial_pressures,
        quiet.noise_key,
        quiet.nominal,
    )
    c = jh.run_sweep(quiet, GAINS, options=opts, chunk_size=1)  # a's program again
    assert np.all(
        np.asarray(a.metrics.control_total_variation_V)
        > np.asarray(c.metrics.control_total_variation_V)
    )


def test_position_quantisation():
    sensor = jh.loop.PressureNoiseSensor(position_resolution=1e-3)
    meas = sensor(jh.plant.PlantState(0.12345, 0.0, 1e6, 1e6), PLANT, None, 0)
    assert float(meas.position) == pytest.approx(0.123, abs=1e-15)
    with pytest.raises(ValueError, match="position_resolution"):
        jh.loop.PressureNoiseSensor(position_resolution=-1.0)


# -- physical validity -------------------------------------------------------------------


def _status(r) -> int:
    return int(r.status)


def test_pulled_out_of_the_stroke_is_flagged():
    soft_stops = eqx.tree_at(lambda p: p.end_stop_stiffness, PLANT, 1.0e4)
    pull = jh.plant.ConstantLoad(-2.0e5)  # pulls the rod out, far beyond what soft stops hold
    r = _run(soft_stops, reference=HoldReference(0.28, 0.0, 1.0), load=pull)
    assert _status(r) & jh.RESULTS.left_stroke
    assert "left the stroke" in jh.loop.status_message(_status(r))


def test_cavitating_chamber_is_flagged_as_pinned():
    # Valve closed, a load pulls the piston out against the end stop: the cap chamber
    # expands and sits at 0 Pa for the rest of the run.
    closed = jh.ControlSystem(ConstantCommand(0.0), _paper_system().observer)
    pull = jh.plant.ConstantLoad(-2.0e4)
    r = _run(gains=closed, reference=HoldReference(0.25, 0.0, 1.0), load=pull)
    assert float(r.trajectory.p_cap[-1]) == 0.0
    assert _status(r) & jh.RESULTS.pressure_pinned


def test_implausible_observer_is_flagged():
    biased = jh.ControlSystem(
        _paper_system().controller, BiasedObserver(_paper_system().observer, 50.0)
    )
    r = _run(gains=biased)
    assert _status(r) & jh.RESULTS.observer_implausible


def test_no_tracking_is_flagged_as_large_error():
    idle = jh.ControlSystem(ConstantCommand(0.0), _paper_system().observer)
    r = _run(gains=idle, options=jh.SimulationOptions(duration=5.0))
    assert _status(r) & jh.RESULTS.large_error
    assert not _status(r) & jh.RESULTS.nonfinite_state


def test_absurd_bulk_modulus_is_not_ok():
    # The case: bulk modulus x1e4 ran "ok" with a 10 km RMS error before.
    stiff = eqx.tree_at(lambda p: p.bulk_modulus, PLANT, 1e4 * PLANT.bulk_modulus)
    r = _run(stiff)
    assert _status(r) != jh.RESULTS.ok


def test_nominal_runs_stay_ok_on_every_axis():
    for axis in jh.AXES:
        plant = jh.load_axis(axis)
        r = _run(plant, jh.design_gains(plant), options=jh.SimulationOptions(duration=3.0))
        assert _status(r) == jh.RESULTS.ok, (axis, jh.loop.status_message(_status(r)))


# -- tasks in scenarios ------------------------------------------------------------------


def test_scenarios_with_one_task_broadcast_match_simulate():
    scen = jh.sample_scenarios(
        jax.random.key(8), PLANT, 3, jh.default_uncertainty().without("pressure_noise_std")
    )
    ref, load = HoldReference(0.1, 0.05, 0.5), SpringLoad(1.0e4, 0.1)
    task = jh.Task(ref, load) if hasattr(jh, "Task") else None
    if task is None:
        pytest.skip("jh.Task not available yet")
    with_task = scen.with_task(task)
    assert np.shape(with_task.task.reference.y0) == (3,)
    sweep = jh.run_sweep(with_task, GAINS, options=SHORT, chunk_size=2)
    for i in range(3):
        one = scen.take(i)
        r = jh.simulate(
            one.plant,
            GAINS,
            jh.NominalModel.from_plant(PLANT),
            options=SHORT,
            reference=ref,
            load=load,
            initial_pressures=one.initial_pressures,
            save_trajectory=False,
        )
        np.testing.assert_allclose(
            sweep.metrics.rms_position_error_m[i], r.metrics.rms_position_error_m, rtol=1e-12
        )


def test_reference_leaving_the_stroke_is_a_clear_error():
    too_far = HoldReference(0.1, 0.5, 1.0)  # to 0.6 m on a 0.3 m stroke
    with pytest.raises(ValueError, match="leaves the stroke"):
        jh.simulate(PLANT, GAINS, options=SHORT, reference=too_far)
    scen = jh.sample_scenarios(jax.random.key(1), PLANT, 2).with_task(jh.Task(too_far))
    with pytest.raises(ValueError, match="leaves the stroke"):
        jh.run_sweep(scen, GAINS, options=SHORT)
