"""References: derivatives against jax.jvp and finite differences, stroke checks, CSV input."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxhydro.loop._digging as digging
import jaxhydro.loop._references as refs
from jaxhydro.loop._recorded import RecordedReference
from jaxhydro.plant._params import load_axis

STROKE = 0.3


def _jvp_derivatives(ref, t):
    """d/dt of y_d, y_d', y_d'' by forward-mode AD, at one time."""
    out = []
    for k in range(3):
        _, tangent = jax.jvp(lambda s, k=k: ref(s)[k], (t,), (jnp.ones_like(t),))
        out.append(tangent)
    return out


def _check_against_jvp(ref, times, orders=(0, 1, 2), rtol=1e-9):
    times = jnp.asarray(times, jnp.float64)
    values = jax.jit(jax.vmap(ref))(times)
    tangents = jax.jit(jax.vmap(lambda t: _jvp_derivatives(ref, t)))(times)
    for k in orders:
        got, want = np.asarray(values[k + 1]), np.asarray(tangents[k])
        scale = np.max(np.abs(want))  # absolute floor: AD rounding where the value is 0
        atol = rtol * scale + 1e-14
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=f"order {k + 1}")


def _boundaries(starts, ends, eps=1e-6):
    b = np.concatenate([np.ravel(starts), np.ravel(ends)])
    return b, np.concatenate([b - eps, b + eps])


def _two_moves(profile="minimum_jerk"):
    return refs.PointToPointReference(
        waypoints=[0.1, 0.25, 0.05],
        start_times=[0.5, 2.5],
        durations=[1.5, 1.0],
        profile=profile,
    )


def test_sinusoid_matches_jvp_and_paper_form():
    ref = refs.paper_reference(STROKE)
    _check_against_jvp(ref, np.linspace(0.0, 20.0, 401))
    t = 3.7
    y = ref(t)
    assert float(y[0]) == pytest.approx(0.5 * STROKE + 0.4 * STROKE * math.sin(0.1 * math.pi * t))


@pytest.mark.parametrize("profile", refs.PROFILES)
def test_point_to_point_derivatives(profile):
    ref = _two_moves(profile)
    exact, near = _boundaries(ref.start_times, ref.end_times)
    grid = np.linspace(0.0, 4.0, 401) + 1.23e-3  # off the move boundaries
    _check_against_jvp(ref, np.concatenate([grid, near]))
    # At the exact ends of a move y_d', y_d'' are continuous; the minimum-jerk jerk jumps
    # (0 -> 60 distance/D^3), so only the septic profile's jerk is compared there.
    _check_against_jvp(ref, exact, orders=(0, 1) if profile == "minimum_jerk" else (0, 1, 2))


@pytest.mark.parametrize("profile", refs.PROFILES)
def test_point_to_point_rest_to_rest(profile):
    ref = _two_moves(profile)
    for t, y in ((0.0, 0.1), (0.5, 0.1), (2.0, 0.25), (2.5, 0.25), (3.5, 0.05), (9.0, 0.05)):
        out = ref(t)
        assert float(out[0]) == pytest.approx(y, abs=1e-15)
        assert abs(float(out[1])) < 1e-15 and abs(float(out[2])) < 1e-12
    # Peak velocity of the first move: 1.875 (minimum jerk) or 2.1875 (septic) x distance / D.
    peak = 1.875 if profile == "minimum_jerk" else 35.0 / 16.0
    assert float(ref(1.25)[1]) == pytest.approx(peak * 0.15 / 1.5, rel=1e-12)
    # Continuity across boundaries by finite differences (not by the code's own derivatives).
    for b in (0.5, 2.0, 2.5, 3.5):
        h = 1e-6
        for k in range(3):
            lo, hi = float(ref(b - h)[k]), float(ref(b + h)[k])
            assert abs(hi - lo) < 1e-4 * max(1.0, abs(lo)), (b, k)


def test_point_to_point_overlap_and_shape_errors():
    with pytest.raises(ValueError, match="move 1 starts before move 0 ends"):
        refs.PointToPointReference([0.0, 0.1, 0.2], [0.0, 0.5], [1.0, 1.0])
    with pytest.raises(ValueError, match="one more entry"):
        refs.PointToPointReference([0.0, 0.1], [0.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="durations"):
        refs.PointToPointReference([0.0, 0.1], [0.0], [0.0])
    with pytest.raises(ValueError, match="profile"):
        refs.PointToPointReference([0.0, 0.1], [0.0], [1.0], profile="cubic")


def test_from_moves_start_times_and_phases():
    ref = refs.PointToPointReference.from_moves(
        [0.0, 0.1, 0.2, 0.1], [1.0, 2.0, 0.5], dwells=[0.25, 1.0], start_time=0.5, labels="abc"
    )
    np.testing.assert_allclose(ref.start_times, [0.5, 1.75, 4.75])
    np.testing.assert_allclose(ref.end_times, [1.5, 3.75, 5.25])
    ph = ref.phase("b")
    assert (float(ph.start), float(ph.end), float(ph.y_start), float(ph.y_end)) == (
        1.75,
        3.75,
        0.1,
        0.2,
    )


def _trapezoid():
    # Move 0: 0.2 m at v_max 0.1, a_max 0.5 (full trapezoid, needs >= 1.875 v^2/a = 0.0375 m);
    # move 1: 0.01 m back (triangular); move 2: no motion.
    return refs.TrapezoidalReference([0.02, 0.22, 0.21, 0.21], [0.2, 3.0, 4.0], 0.1, 0.5)


def test_trapezoidal_timing_peaks_and_derivatives():
    ref = _trapezoid()
    t_acc = 1.875 * 0.1 / 0.5
    dur0 = t_acc + 0.2 / 0.1
    v_tri = math.sqrt(0.01 * 0.5 / 1.875)
    dur1 = 1.875 * v_tri / 0.5 + 0.01 / v_tri
    np.testing.assert_allclose(ref.durations[:2], [dur0, dur1], rtol=1e-12)
    times = jnp.linspace(0.0, 6.0, 6001)
    y, v, a, j = jax.jit(jax.vmap(ref))(times)
    assert float(jnp.max(v)) == pytest.approx(0.1, rel=1e-9)
    assert float(jnp.max(jnp.abs(a))) == pytest.approx(0.5, rel=1e-4)  # sampled at 1 ms
    assert float(-jnp.min(v)) == pytest.approx(v_tri, rel=1e-4)
    for t_end, y_end in ((0.2 + dur0, 0.22), (3.0 + dur1, 0.21)):
        out = ref(t_end)
        assert float(out[0]) == pytest.approx(y_end, abs=1e-15)
        assert abs(float(out[1])) < 1e-15
    starts = np.asarray(ref.start_times[:2])
    phase_ends = np.concatenate([starts + t_acc, starts + np.array([dur0, dur1]) - t_acc])
    exact, near = _boundaries(starts, np.concatenate([starts + [dur0, dur1], phase_ends]))
    _check_against_jvp(ref, np.concatenate([np.asarray(times[::10]), near, exact]))


def test_trapezoidal_rejects_bad_limits_and_overlap():
    with pytest.raises(ValueError, match="max_velocity"):
        refs.TrapezoidalReference([0.0, 0.1], [0.0], 0.0, 1.0)
    with pytest.raises(ValueError, match="overlap"):
        refs.TrapezoidalReference([0.0, 0.2, 0.0], [0.0, 1.0], 0.1, 0.5)


def _paper_samples(rate=1000.0, duration=20.0):
    ref = refs.paper_reference(STROKE)
    t = np.arange(int(round(duration * rate)) + 1) / rate
    y = np.asarray(jax.vmap(lambda s: ref(s)[0])(jnp.asarray(t)))
    return ref, t, y


@pytest.fixture(scope="module")
def recorded_paper():
    ref, t, y = _paper_samples()
    return ref, RecordedReference(t, y)


def test_recorded_reproduces_the_sinusoid(recorded_paper):
    ref, rec = recorded_paper
    rng = np.random.default_rng(1)
    times = jnp.asarray(
        np.concatenate([rng.uniform(0.0, 20.0, 4000), np.arange(0, 20, 1e-3) + 5e-4])
    )
    got, want = jax.jit(jax.vmap(rec))(times), jax.vmap(ref)(times)
    rel = np.abs(np.asarray(got[0]) - np.asarray(want[0])) / np.abs(np.asarray(want[0]))
    assert rel.max() < 1e-6
    # Derivatives of the spline: measured 6e-12, 5e-8 and 3.3e-4 of each derivative's peak
    # (error orders h^3, h^2, h with h = 1 ms; the jerk is piecewise constant).
    for k, tol in ((1, 1e-10), (2, 3e-7), (3, 1e-3)):
        err = np.max(np.abs(np.asarray(got[k]) - np.asarray(want[k])))
        assert err < tol * np.max(np.abs(np.asarray(want[k]))), k


def test_recorded_derivatives_match_jvp_and_hold_outside(recorded_paper):
    _, rec = recorded_paper
    knots = np.arange(1, 20) * 1.0  # exact sample times (segment boundaries)
    times = np.concatenate([np.linspace(0.01, 19.99, 997), knots, knots + 0.3e-3])
    _check_against_jvp(rec, times)
    # C2 across the knots: y_d, y_d', y_d'' agree on both sides up to the slope times 2 eps
    # (the jerk is piecewise constant). A merely C1 (C0) interpolant of this sinusoid at 1 kHz
    # would jump by ~h |y'''| ~ 4e-6 in y_d'' (~h^2 |y'''| ~ 4e-9 in y_d').
    ev = jax.jit(jax.vmap(rec))
    eps = 1e-9
    lo, hi = ev(jnp.asarray(knots - eps)), ev(jnp.asarray(knots + eps))
    for k, tol in ((0, 1e-15), (1, 1e-11), (2, 1e-8)):
        jump = hi[k] - lo[k] - eps * (hi[k + 1] + lo[k + 1])
        assert float(jnp.max(jnp.abs(jump))) < tol, k
    before, after = rec(-1.0), rec(25.0)
    assert float(before[0]) == pytest.approx(float(rec(0.0)[0]), abs=1e-15)
    assert float(after[0]) == pytest.approx(float(rec(20.0)[0]), abs=1e-15)
    assert all(float(x) == 0.0 for x in before[1:] + after[1:])


def test_recorded_input_errors():
    with pytest.raises(ValueError, match="sample 2"):
        RecordedReference([0.0, 1.0, 1.0, 2.0], [0.0, 0.1, 0.1, 0.2])
    with pytest.raises(ValueError, match="at least 4"):
        RecordedReference([0.0, 1.0, 2.0], [0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="finite"):
        RecordedReference([0.0, 1.0, 2.0, 3.0], [0.0, np.nan, 0.1, 0.2])


def _write(tmp_path, text, name="ref.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_from_csv_round_trip(tmp_path):
    _, t, y = _paper_samples(rate=100.0, duration=2.0)
    body = "\n".join(f"{float(a)!r},{float(b)!r}" for a, b in zip(t, y, strict=True))
    rec = RecordedReference.from_csv(_write(tmp_path, "t [s],y [m]\n" + body + "\n"))
    np.testing.assert_allclose(rec.times, t)
    assert float(rec(t[37])[0]) == pytest.approx(y[37], abs=1e-15)


@pytest.mark.parametrize(
    "text, match",
    [
        ("t [s],y [m]\n0,0.1\n0.1,0.1\n0.1,0.2\n0.3,0.2\n", r"row 3 \(line 4\), column 't \[s\]'"),
        ("t [s],y [m]\n0,0.1\n0.1,nan\n0.2,0.2\n0.3,0.2\n", r"row 2 \(line 3\), column 'y \[m\]'"),
        ("t [s],y [m]\n0,0.1\n0.1,abc\n0.2,0.2\n0.3,0.2\n", r"row 2 .*not a number"),
        ("t [s]\n0\n0.1\n0.2\n0.3\n", r"missing column 'y \[m\]'"),
        ("t [s],y [mm]\n0,1\n0.1,1\n0.2,2\n0.3,2\n", r"column 'y \[mm\]' has unit \[mm\]"),
        ("t [s],y\n0,1\n0.1,1\n0.2,2\n0.3,2\n", r"column 'y' has no unit"),
        ("t [s],y [m],z [m]\n0,1,1\n", r"unexpected column"),
        ("t [s],y [m]\n0,0.1\n0.1\n", r"row 2 .*1 values for 2 columns"),
        ("t [s],y [m]\n0,0.1\n0.1,0.1\n", r"at least 4 data rows"),
        ("", r"empty file"),
    ],
)
def test_from_csv_errors_name_column_and_row(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        RecordedReference.from_csv(_write(tmp_path, text))


def test_from_csv_missing_file(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        RecordedReference.from_csv(tmp_path / "absent.csv")


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    n=st.integers(4, 12),
    row=st.integers(0, 11),
    bad=st.sampled_from(["nan", "inf", "", "x", "repeat"]),
    column=st.integers(0, 1),
)
def test_from_csv_corrupted_cell_is_reported(tmp_path, n, row, bad, column):
    row = row % n
    cells = [[f"{0.1 * i!r}", f"{0.01 * i!r}"] for i in range(n)]
    if bad == "repeat":
        if row == 0:
            row = 1
        cells[row][0] = cells[row - 1][0]
        column = 0
    else:
        cells[row][column] = bad
    text = "t [s],y [m]\n" + "\n".join(",".join(c) for c in cells) + "\n"
    name = ("t [s]", "y [m]")[column]
    with pytest.raises(ValueError) as err:
        RecordedReference.from_csv(_write(tmp_path, text, "h.csv"))
    assert f"row {row + 1} (line {row + 2}), column '{name}'" in str(err.value)


@pytest.mark.parametrize("axis", ["boom", "stick", "bucket"])
def test_digging_reference_phases_and_stroke(axis):
    plant = load_axis(axis)
    ref = digging.digging_reference(axis, depth=0.05, drag=0.03)
    assert ref.labels == digging.DIGGING_PHASES
    cyc = digging.DIGGING_CYCLES[axis]
    pen, drag = ref.phase("penetrate"), ref.phase("drag")
    L = float(plant.stroke)
    assert float(pen.y_start) == pytest.approx(cyc.contact * L, rel=1e-12)
    assert float(pen.y_end - pen.y_start) == pytest.approx(cyc.direction * 0.05 * L, rel=1e-12)
    assert float(drag.y_end - drag.y_start) == pytest.approx(cyc.direction * 0.03 * L, rel=1e-12)
    np.testing.assert_allclose(ref.durations, cyc.durations)
    phases = ref.phases()
    assert tuple(phases) == digging.DIGGING_PHASES
    ends = [float(p.end) for p in phases.values()]
    starts = [float(p.start) for p in phases.values()]
    assert starts[1:] == pytest.approx(ends[:-1], abs=1e-12)  # back to back
    assert float(ref.start_times[0]) == 0.5
    assert float(ref.phase("return").y_end) == pytest.approx(cyc.start * L)
    refs.check_reference(ref, plant.stroke, 12.0)
    # The same cycle from a plant: its stroke, the named axis's poses.
    from_plant = digging.digging_reference(plant, axis=axis, depth=0.05, drag=0.03)
    np.testing.assert_allclose(from_plant.waypoints, ref.waypoints)
    _check_against_jvp(
        ref,
        np.concatenate(
            [np.linspace(0, 10, 201) + 1.23e-3, _boundaries(ref.start_times, ref.end_times)[1]]
        ),
    )


def test_digging_reference_errors():
    with pytest.raises(ValueError, match="unknown axis"):
        digging.digging_reference("arm")
    with pytest.raises(ValueError, match="phase durations"):
        digging.digging_reference("bucket", durations=[1.0, 2.0])


def test_check_reference_raises_with_time_and_value():
    L = 0.3
    refs.check_reference(refs.paper_reference(L), L, 20.0)
    bad = refs.SinusoidReference(0.5 * L, 0.6 * L, 0.1 * math.pi)
    with pytest.raises(ValueError, match=r"stroke \[0, 0.3\] m: y_d = 0\.3\d* m at t = 3\.\d* s"):
        refs.check_reference(bad, L, 20.0)
    # First control instant outside: y_d = 0.15 + 0.18 sin(0.1 pi t) > 0.3 after t = 3.1355 s.
    t_exit = math.asin(0.15 / 0.18) / (0.1 * math.pi)
    with pytest.raises(ValueError, match=f"at t = {math.ceil(t_exit / 0.002) * 0.002:g} s"):
        refs.check_reference(bad, L, 20.0)
    refs.check_reference(bad, L, 3.134)  # leaves only after the checked horizon
    moves = refs.PointToPointReference([0.1, 0.35], [1.0], [1.0])
    with pytest.raises(ValueError, match="y_d = 0.3"):
        refs.check_reference(moves, L, 3.0)


class _NaNAfterOne(refs.AbstractReference):
    """A user-defined reference (the extension point) that turns NaN at t > 1 s."""

    def __call__(self, t):
        y = jnp.where(t > 1.0, jnp.nan, 0.1)
        return y, 0.0 * y, 0.0 * y, 0.0 * y


def test_check_reference_rejects_non_finite():
    refs.check_reference(_NaNAfterOne(), 0.3, 1.0)
    with pytest.raises(ValueError, match="y_d = nan m at t = 1.002 s"):
        refs.check_reference(_NaNAfterOne(), 0.3, 2.0)


def test_check_reference_batched_names_the_sample(recorded_paper):
    good = refs.PointToPointReference([0.1, 0.2], [0.5], [1.0])
    bad = refs.PointToPointReference([0.1, 0.31], [0.5], [1.0])
    batch = jax.tree.map(lambda *x: jnp.stack(x), good, good, bad)
    with pytest.raises(ValueError, match="sample 2 of the batch"):
        refs.check_reference(batch, 0.3, 2.0)
    refs.check_reference(batch, jnp.array([0.3, 0.3, 0.32]), 2.0)  # per-sample strokes
    # A batch that only evaluates per sample (spline lookups) is vmapped.
    t = np.linspace(0.0, 1.0, 11)
    recs = jax.vmap(RecordedReference)(jnp.stack([t, t]), jnp.stack([0.1 + 0 * t, 0.2 + 0.11 * t]))
    refs.check_reference(recs, 0.32, 1.0)
    with pytest.raises(ValueError, match=r"\(sample 1 of the batch\): y_d = 0.3"):
        refs.check_reference(recs, 0.3, 1.0)


def test_check_reference_needs_concrete_values():
    def inside(center):
        refs.check_reference(refs.SinusoidReference(center, 0.1, 1.0), 0.3, 1.0)
        return center

    with pytest.raises(ValueError, match="concrete"):
        jax.jit(inside)(0.15)


def test_references_vmap_and_grad_over_parameters():
    batch = jax.vmap(lambda d: digging.digging_reference("bucket", depth=d))(
        jnp.array([0.03, 0.05])
    )
    y = jax.jit(jax.vmap(lambda r: r(2.4)[0]))(batch)
    assert y.shape == (2,) and float(y[1]) > float(y[0])  # deeper penetration, further out

    def position(depth, t):
        return digging.digging_reference("bucket", depth=depth)(t)[0]

    g = jax.jit(jax.grad(position))(0.05, 3.0)  # end of penetration: y = L (contact + depth)
    assert float(g) == pytest.approx(0.3, rel=1e-12)
    # Gradients w.r.t. the move times are finite everywhere, including at rest.
    speed = jax.grad(lambda d, t: refs.PointToPointReference([0.1, 0.2], [1.0], d)(t)[1])
    gt = jax.jit(jax.vmap(speed, (None, 0)))(jnp.array([1.0]), jnp.linspace(0.0, 3.0, 31))
    assert bool(jnp.all(jnp.isfinite(gt)))
    assert eqx.is_array(batch.waypoints) and batch.waypoints.shape == (2, 7)


def test_sinusoid_reference_is_an_abstract_reference():
    assert isinstance(refs.paper_reference(0.3), refs.AbstractReference)
    with pytest.raises(TypeError):
        refs.AbstractReference()
