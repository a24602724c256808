"""Tasks and task distributions: builders, TOML, seeded batched sampling."""

import math
from importlib import resources

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxhydro.loop as tasks
from jaxhydro.loop._digging import DIGGING_CYCLES
from jaxhydro.loop._references import paper_reference
from jaxhydro.loop._task_distribution import KINDS, task_distribution_from_dict
from jaxhydro.plant._loads import NoLoad, SoilContactLoad, load_soil
from jaxhydro.plant._params import load_axis

N = 6


@pytest.fixture(scope="module")
def bucket():
    return load_axis("bucket")


@pytest.fixture(scope="module")
def sampled(bucket):
    return {
        kind: tasks.sample_tasks(jax.random.key(3), bucket, N, kind, duration=12.0)
        for kind in KINDS
    }


def _leaves(tree):
    return [x for x in jax.tree.leaves(tree) if eqx.is_array(x)]


def test_paper_task_is_the_paper_reference(bucket):
    task = tasks.paper_task(bucket)
    assert isinstance(task.load, NoLoad)
    want = paper_reference(bucket.stroke)
    for t in (0.0, 3.3, 17.0):
        for a, b in zip(task.reference(t), want(t), strict=True):
            assert float(a) == float(b)
    assert tasks.paper_task("bucket").reference.center == want.center


def test_point_to_point_task():
    task = tasks.point_to_point_task([0.1, 0.2, 0.05], [1.0, 2.0], dwells=0.5, start_time=1.0)
    np.testing.assert_allclose(task.reference.start_times, [1.0, 2.5])
    assert float(task.reference(10.0)[0]) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="Task.load"):
        tasks.Task(task.reference, "none")


@pytest.mark.parametrize("axis", ["boom", "stick", "bucket"])
def test_digging_task_soil_follows_the_cycle(axis):
    task = tasks.digging_task(axis)
    ref, load = task.reference, task.load
    assert isinstance(load, SoilContactLoad)
    pen, lift = ref.phase("penetrate"), ref.phase("lift")
    assert load.direction == DIGGING_CYCLES[axis].direction
    assert float(load.contact_position) == float(pen.y_start)
    assert float(load.engaged_until) == float(lift.start)

    @jax.jit
    def _force(t):
        y, v, _, _ = ref(t)
        return load(t, y, v)

    def force(t):
        return float(_force(t))

    # Along the reference: no force while approaching, resistance (opposing penetration)
    # while penetrating and dragging, none once the tool is lifted out.
    assert force(float(pen.start) - 0.1) == 0.0
    mid_drag = float(ref.phase("drag").start) + 0.5 * float(
        ref.phase("drag").end - ref.phase("drag").start
    )
    assert load.direction * force(mid_drag) > 1000.0
    assert force(float(lift.start) + 0.3 + 1e-9) == 0.0
    assert force(float(ref.phase("return").end) + 1.0) == 0.0


def test_digging_task_soil_argument(bucket, tmp_path):
    soft = tasks.digging_task(bucket, "loose_sand")
    assert float(soft.load.soil.stiffness) == float(load_soil("loose_sand").stiffness)
    assert tasks.digging_task(bucket, load_soil("dense_clay")).load.soil.stiffness == 2.0e5
    with pytest.raises(ValueError, match="neither a shipped soil"):
        tasks.digging_task(bucket, "peat")


def test_sampled_batches_vmap(sampled, bucket):
    for kind, task in sampled.items():
        assert isinstance(task, tasks.Task)
        for x in _leaves(task):
            assert x.shape[0] == N, (kind, x.shape)
            assert x.dtype == jnp.float64

        @jax.jit
        @jax.vmap
        def run(task):
            ys = jax.vmap(task.reference)(jnp.linspace(0.0, 12.0, 121))
            f = jax.vmap(task.load)(jnp.linspace(0.0, 12.0, 121), ys[0], ys[1])
            return ys[0], f

        y, f = run(task)
        assert y.shape == (N, 121) and f.shape == (N, 121)
        assert bool(jnp.all((y >= 0) & (y <= bucket.stroke)))
        assert bool(jnp.all(jnp.isfinite(f)))
    # one sample taken out of the batch is an ordinary task
    batch = sampled["digging"]
    one = batch.take(2)
    assert one.reference.waypoints.shape == (7,)
    whole = jax.vmap(lambda task: task.load(3.0, task.reference(3.0)[0], 0.01))(batch)
    assert float(one.load(3.0, one.reference(3.0)[0], 0.01)) == float(whole[2])


def test_sample_tasks_reproducible_and_seed_dependent(bucket, sampled):
    for kind in ("point_to_point", "digging"):
        again = tasks.sample_tasks(jax.random.key(3), bucket, N, kind, duration=12.0)
        other = tasks.sample_tasks(jax.random.key(4), bucket, N, kind, duration=12.0)
        for a, b, _ in zip(_leaves(sampled[kind]), _leaves(again), _leaves(other), strict=True):
            np.testing.assert_array_equal(a, b)
        differs = [
            not np.array_equal(a, c)
            for a, c in zip(_leaves(sampled[kind]), _leaves(other), strict=True)
        ]
        assert any(differs)
        # samples differ within a batch too
        last = [np.asarray(x).reshape(N, -1)[:, -1] for x in _leaves(sampled[kind])]
        distinct = [len(np.unique(x)) for x in last]
        assert max(distinct) == N


def test_sample_paper_default_is_the_paper_sinusoid(sampled, bucket):
    ref = sampled["paper"].reference
    np.testing.assert_allclose(ref.center, 0.5 * bucket.stroke)
    np.testing.assert_allclose(ref.amplitude, 0.4 * bucket.stroke)
    np.testing.assert_allclose(ref.omega, 0.1 * math.pi, rtol=1e-15)


def test_sample_point_to_point_ranges(bucket):
    dist = tasks.default_task_distribution("point_to_point")
    task = tasks.sample_tasks(jax.random.key(0), bucket, N, dist, duration=12.0)
    ref = task.reference
    m = math.ceil((12.0 - 0.5) / (1.0 + 0.5))  # moves = 0: enough to fill the duration
    assert ref.durations.shape == (N, m)
    L = float(bucket.stroke)
    frac = np.asarray(ref.waypoints[:, 1:]) / L
    assert frac.min() >= 0.15 and frac.max() <= 0.85
    np.testing.assert_allclose(ref.waypoints[:, 0], 0.5 * L)
    d = np.asarray(ref.durations)
    assert d.min() >= 1.0 and d.max() <= 3.0
    gaps = np.asarray(ref.start_times[:, 1:] - ref.end_times[:, :-1])
    assert gaps.min() >= 0.5 - 1e-12 and gaps.max() <= 2.0 + 1e-12
    np.testing.assert_allclose(ref.start_times[:, 0], 0.5)
    fixed = dist.replace(moves=3)
    three = tasks.sample_tasks(jax.random.key(0), bucket, N, fixed, duration=12.0)
    assert three.reference.durations.shape == (N, 3)


def test_sample_digging_soil_factors(bucket):
    dist = tasks.default_task_distribution("digging")
    task = tasks.sample_tasks(jax.random.key(1), bucket, N, dist, duration=12.0)
    nominal = load_soil("medium_clay")
    soil = task.load.soil
    k = np.asarray(soil.stiffness) / float(nominal.stiffness)
    assert 0.5 <= k.min() and k.max() <= 1.5
    a1 = np.asarray(soil.cutting_linear) / float(nominal.cutting_linear)
    a2 = np.asarray(soil.cutting_quadratic) / float(nominal.cutting_quadratic)
    np.testing.assert_allclose(a1, a2, rtol=1e-12)  # one cutting factor on both terms
    assert not np.allclose(k, a1)  # independent streams
    contact = DIGGING_CYCLES["bucket"].contact * float(bucket.stroke)
    np.testing.assert_allclose(task.load.contact_position, contact)


def test_streams_independent_of_other_quantities(bucket):
    base = tasks.default_task_distribution("digging")
    a = tasks.sample_tasks(jax.random.key(5), bucket, N, base, duration=12.0)
    b = tasks.sample_tasks(jax.random.key(5), bucket, N, base.replace(drag=0.03), duration=12.0)
    np.testing.assert_array_equal(a.load.soil.stiffness, b.load.soil.stiffness)
    np.testing.assert_array_equal(a.reference.durations, b.reference.durations)


def test_default_distribution_axis_and_boom_direction():
    boom = load_axis("boom")
    dist = tasks.default_task_distribution("digging", axis="boom")
    task = tasks.sample_tasks(jax.random.key(0), boom, 3, dist, duration=12.0)
    assert task.load.direction == -1
    pen = task.reference.phase("penetrate")
    assert bool(jnp.all(pen.y_end < pen.y_start))


def test_task_astype_and_round_trip_dict(sampled):
    f32 = sampled["digging"].astype(jnp.float32)
    assert all(x.dtype == jnp.float32 for x in _leaves(f32))

    # A float32 loop (time, position, velocity in float32) stays in float32 under strict
    # dtype promotion.
    @jax.jit
    @jax.vmap
    def evaluate(task):
        t = jnp.asarray(3.0, jnp.float32)
        y, v, a, j = task.reference(t)
        return y, v, a, j, task.load(t, y, v)

    assert all(x.dtype == jnp.float32 for x in evaluate(f32))
    for kind in KINDS:
        dist = tasks.default_task_distribution(kind)
        assert task_distribution_from_dict(dist.to_dict()) == dist


def test_load_task_distribution_file(tmp_path, bucket):
    p = tmp_path / "t.toml"
    p.write_text(
        '[fast]\nkind = "point_to_point"\nmoves = 2\n'
        "[fast.move_duration]\nlo = 0.5\nhi = 0.8\n"
        '[fast.target]\ndistribution = "uniform"\nlo = 0.4\nhi = 0.6\n'
    )
    dist = tasks.load_task_distribution(p)
    assert dist.kind == "point_to_point" and dist.moves == 2
    assert dist["move_duration"].hi == 0.8 and dist["dwell"].lo == 0.5  # default dwell kept
    task = tasks.sample_tasks(jax.random.key(0), bucket, 3, p)
    assert task.reference.durations.shape == (3, 2)
    assert tasks.load_task_distribution("digging") == tasks.default_task_distribution("digging")


def test_task_file_soil_relative_to_the_file(tmp_path, bucket):
    sub = tmp_path / "cfg"
    sub.mkdir()
    two = _only_medium_clay() + _only_medium_clay().replace("[soil.medium_clay", "[soil.x")
    (sub / "my_soil.toml").write_text(two)
    (sub / "t.toml").write_text('[digging]\nsoil = "my_soil.toml"\n')
    with pytest.raises(ValueError, match=r"digging\.soil: .*pick one with name="):
        tasks.load_task_distribution(sub / "t.toml")
    (sub / "my_soil.toml").write_text(_only_medium_clay())
    dist = tasks.load_task_distribution(sub / "t.toml")
    assert dist.soil == str(sub / "my_soil.toml")
    task = tasks.sample_tasks(jax.random.key(0), bucket, 2, dist, duration=12.0)
    assert task.load.soil.stiffness.shape == (2,)
    (sub / "t.toml").write_text('[digging]\nsoil = "absent.toml"\n')
    with pytest.raises(ValueError, match=r"digging\.soil: .*neither a shipped soil"):
        tasks.load_task_distribution(sub / "t.toml")


def _only_medium_clay():
    text = (resources.files("jaxhydro") / "data" / "soil.toml").read_text()
    keep, out = False, []
    for line in text.splitlines():
        if line.startswith("[soil."):
            keep = line.startswith("[soil.medium_clay")
        if keep:
            out.append(line)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize(
    "text, match",
    [
        ('[a]\nkind = "sine"\n', r"a\.kind: unknown 'sine'"),
        ("[a]\nmoves = 2\n", r"a\.kind: missing"),
        (
            '[a]\nkind = "digging"\nvelocity = 1.0\n',
            r"a: unknown field 'velocity' for kind 'digging'",
        ),
        ("[digging.depth]\nlo = 0.1\nhi = 0.05\n", r"digging\.depth\.lo: lo = 0\.1 exceeds hi"),
        ("[digging.depth]\nlo = 0.1\n", r"digging\.depth\.hi: missing"),
        ('[digging.depth]\nlo = 0.1\nhi = "x"\n', r"digging\.depth\.hi: must be a number"),
        (
            "[digging.depth]\nlo = 0.1\nhi = 0.2\nstd = 1\n",
            r"digging\.depth: unknown field\(s\) std",
        ),
        (
            '[digging.stiffness]\ndistribution = "log_uniform"\nlo = 0.0\nhi = 2.0\n',
            r"stiffness\.lo: log_uniform",
        ),
        (
            '[digging.stiffness]\ndistribution = "normal"\nlo = 0.5\nhi = 2.0\n',
            r"stiffness\.distribution",
        ),
        (
            "[digging.depth]\nlo = 0.6\nhi = 0.7\n",
            r"digging\.depth, .*digging\.drag: contact .* leaves the bucket",
        ),
        ('[digging]\naxis = "arm"\n', r"digging\.axis: unknown 'arm'"),
        ("[digging]\nsoil = 3\n", r"digging\.soil: must be a string"),
        ("[point_to_point]\nmoves = 1.5\n", r"point_to_point\.moves: must be an integer"),
        ("[point_to_point]\nmoves = -1\n", r"point_to_point\.moves: must be an integer >= 0"),
        ('[point_to_point]\nprofile = "cubic"\n', r"point_to_point\.profile: unknown 'cubic'"),
        (
            "[point_to_point.target]\nlo = 0.5\nhi = 1.2\n",
            r"point_to_point\.target: must be >= 0 and <= 1",
        ),
        ("[point_to_point.move_duration]\nlo = 0.0\nhi = 1.0\n", r"move_duration: must be > 0"),
        ("[paper]\namplitude = 0.6\n", r"paper\.amplitude: center \+- amplitude leaves"),
        ("[paper]\nperiod = [1, 2]\n", r"paper\.period: must be a number or a"),
        ("paper = 1\n", r"top-level 'paper' must be a \[table\]"),
        ("[a]\n[b]\n", r"holds a, b; pick one"),
        ("[a\n", r"not valid TOML"),
    ],
)
def test_bad_task_toml_names_the_field(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        tasks.load_task_distribution(p)


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    quantity=st.sampled_from(["depth", "drag", "time_scale", "stiffness", "cutting", "ramp_time"]),
    lo=st.floats(-2.0, 2.0),
    hi=st.floats(-2.0, 2.0),
)
def test_task_toml_ranges_property(tmp_path, quantity, lo, hi):
    """Any range either loads (and then samples inside it) or fails naming the quantity."""
    p = tmp_path / "h.toml"
    p.write_text(f"[digging.{quantity}]\nlo = {lo!r}\nhi = {hi!r}\n")
    try:
        dist = tasks.load_task_distribution(p)
    except ValueError as err:
        assert f"digging.{quantity}" in str(err)
        return
    assert lo <= hi
    draws = np.asarray(dist[quantity].sample(jax.random.key(0), (16,), jnp.float64))
    assert draws.min() >= lo and draws.max() <= hi


def test_sample_tasks_argument_errors(bucket):
    with pytest.raises(ValueError, match="n must be an integer"):
        tasks.sample_tasks(jax.random.key(0), bucket, 0, "paper")
    with pytest.raises(ValueError, match="duration"):
        tasks.sample_tasks(jax.random.key(0), bucket, 2, "paper", duration=-1.0)
    with pytest.raises(ValueError, match="neither a kind"):
        tasks.sample_tasks(jax.random.key(0), bucket, 2, "sine")


def test_sample_tasks_checks_the_stroke(bucket, monkeypatch):
    # Validated distributions keep their tasks inside the stroke; a cycle whose lift pose is
    # outside it (patched in) is caught by the per-sample check_reference.
    import jaxhydro.loop._digging as digging

    bad = digging.DIGGING_CYCLES["bucket"]._replace(lift=1.05)
    monkeypatch.setitem(digging.DIGGING_CYCLES, "bucket", bad)
    with pytest.raises(ValueError, match=r"sample_tasks \(digging\): reference leaves the stroke"):
        tasks.sample_tasks(jax.random.key(0), bucket, 3, "digging", duration=12.0)
    # ... but not when the horizon ends before the lift
    tasks.sample_tasks(jax.random.key(0), bucket, 3, "digging", duration=2.0)
