"""Task loads: step, profile, soil contact (analytic cases), soil TOML, sums."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxhydro.plant._loads as loads

MEDIUM = dict(  # the documented values of soil.toml's medium_clay, typed here independently
    stiffness=1.0e5,
    damping=7.5e5,
    cutting_linear=1.51e5,
    cutting_quadratic=2.86e5,
    cutting_velocity=0.005,
)


def test_no_and_constant_load_unchanged():
    assert float(loads.NoLoad()(1.0, 0.1, 0.2)) == 0.0
    assert float(loads.ConstantLoad(250.0)(1.0, 0.1, 0.2)) == 250.0


def test_step_load_values():
    hard = loads.StepLoad(force=1200.0, time=2.0)
    assert [float(hard(t, 0.1, 0.0)) for t in (0.0, 1.999, 2.0, 5.0)] == [0.0, 0.0, 1200.0, 1200.0]
    smooth = loads.StepLoad(force=-800.0, time=1.0, rise_time=0.4)
    # quintic smoothstep: s(0.5) = 0.5, s(0.25) = 10/64 - 15/256 + 6/1024 = 0.103515625
    expected = {
        0.9: 0.0,
        1.0: 0.0,
        1.1: -800.0 * 0.103515625,
        1.2: -400.0,
        1.4: -800.0,
        3.0: -800.0,
    }
    for t, f in expected.items():
        assert float(smooth(t, 0.0, 0.0)) == pytest.approx(f, rel=1e-12, abs=1e-9)
    # C1 in time: the rise rate vanishes at both ends
    rate = jax.grad(lambda t: smooth(t, 0.0, 0.0))
    assert abs(float(rate(1.0))) < 1e-9 and abs(float(rate(1.4))) < 1e-9
    with pytest.raises(ValueError, match="rise_time"):
        loads.StepLoad(100.0, 1.0, -0.1)


def test_load_profile_values_and_csv(tmp_path):
    prof = loads.LoadProfile([0.0, 1.0, 3.0], [0.0, 1000.0, -500.0])
    for t, f in (
        (-1.0, 0.0),
        (0.0, 0.0),
        (0.25, 250.0),
        (1.0, 1000.0),
        (2.0, 250.0),
        (9.0, -500.0),
    ):
        assert float(prof(t, 0.1, 0.0)) == pytest.approx(f, rel=1e-12, abs=1e-12)
    p = tmp_path / "f.csv"
    p.write_text("t [s],force [N]\n0,0\n1,1000\n3,-500\n")
    from_file = loads.LoadProfile.from_csv(p)
    np.testing.assert_array_equal(from_file.forces, prof.forces)
    p.write_text("t [s],force [kN]\n0,0\n1,1\n")
    with pytest.raises(ValueError, match=r"column 'force \[kN\]' has unit \[kN\], expected \[N\]"):
        loads.LoadProfile.from_csv(p)
    p.write_text("t [s],F [N]\n0,0\n1,1\n")
    with pytest.raises(ValueError, match=r"missing column 'force \[N\]'"):
        loads.LoadProfile.from_csv(p)
    p.write_text("t [s],force [N]\n0,0\n1,inf\n")
    with pytest.raises(ValueError, match=r"row 2 \(line 3\), column 'force \[N\]': not finite"):
        loads.LoadProfile.from_csv(p)
    with pytest.raises(ValueError, match="sample 2 does not increase"):
        loads.LoadProfile([0.0, 1.0, 1.0], [0.0, 1.0, 2.0])


def _soil(direction=1, **kw):
    return loads.SoilContactLoad(
        contact_position=0.1, soil=loads.SoilParams(**MEDIUM), direction=direction, **kw
    )


@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("speed", [0.002, 0.02, 0.1])
def test_soil_quasi_static_penetration_at_constant_velocity(direction, speed):
    load = _soil(direction)
    k, c, a1, a2, vs = (MEDIUM[n] for n in loads.SOIL_FIELDS)
    for t in (0.0, 0.1, 0.5, 1.0, 2.0):
        d = speed * t  # depth past contact after t seconds at constant penetration speed
        y, v = 0.1 + direction * d, direction * speed
        expected = k * d + c * d * speed + (a1 * d + a2 * d**2) * math.tanh(speed / vs)
        got = float(load(t, y, v))
        assert got == pytest.approx(direction * expected, rel=1e-12, abs=1e-9)


def test_soil_zero_before_contact_and_outside_its_window():
    load = _soil(engaged_from=1.0, engaged_until=3.0, ramp_time=0.5)
    assert float(load(2.0, 0.09, 0.05)) == 0.0  # before contact
    deep = (0.13, 0.0)  # 30 mm in, at rest: k d = 3 kN
    assert float(load(0.9, *deep)) == 0.0
    assert float(load(1.25, *deep)) == pytest.approx(1500.0, rel=1e-12)  # half way up the ramp
    assert float(load(2.0, *deep)) == pytest.approx(3000.0, rel=1e-12)
    assert float(load(3.25, *deep)) == pytest.approx(1500.0, rel=1e-12)
    assert float(load(3.5, *deep)) == 0.0
    hard = _soil(engaged_until=3.0)
    assert float(hard(2.99, *deep)) == pytest.approx(3000.0) and float(hard(3.0, *deep)) == 0.0


@settings(max_examples=60, deadline=None)
@given(
    direction=st.sampled_from([1, -1]),
    y=st.floats(-0.5, 0.5),
    v=st.floats(-2.0, 2.0),
    scale=st.floats(0.0, 10.0),
)
def test_soil_never_pulls(direction, y, v, scale):
    soil = loads.SoilParams(
        **{k: (x * scale if k != "cutting_velocity" else x) for k, x in MEDIUM.items()}
    )
    load = loads.SoilContactLoad(0.1, soil, direction)
    f = float(load(0.0, y, v))
    assert direction * f >= 0.0  # pushes the tool out of the soil, never into it
    if direction * (y - 0.1) <= 0:
        assert f == 0.0


def test_soil_withdrawal_reduces_but_never_reverses():
    load = _soil()
    y = 0.13  # d = 0.03: spring 3 kN
    out = float(load(0.0, y, -0.001))  # slow withdrawal: cutting resists, spring still pushes
    expected = (
        1e5 * 0.03 - 7.5e5 * 0.03 * 0.001 - (1.51e5 * 0.03 + 2.86e5 * 0.03**2) * math.tanh(0.2)
    )
    assert out == pytest.approx(expected, rel=1e-12)
    assert float(load(0.0, y, -0.05)) == 0.0  # fast withdrawal: clipped at zero, no pull


def test_soil_gradients_are_finite():
    load = _soil(engaged_from=-math.inf, engaged_until=math.inf, ramp_time=0.2)
    g = jax.jit(jax.vmap(jax.grad(lambda y, v: load(1.0, y, v), argnums=(0, 1))))(
        jnp.linspace(0.0, 0.2, 21), jnp.linspace(-0.1, 0.1, 21)
    )
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in g)
    # dF/dy at rest past contact: k
    assert float(jax.grad(lambda y: load(1.0, y, 0.0))(0.13)) == pytest.approx(1e5, rel=1e-12)


def test_shipped_soils_load_with_documented_values():
    assert set(loads.soil_names()) == {"loose_sand", "medium_clay", "dense_clay"}
    medium = loads.load_soil("medium_clay")
    for name, value in MEDIUM.items():
        assert float(getattr(medium, name)) == value
    for name in loads.soil_names():
        loads.load_soil(name)


GOOD_SOIL = {
    "stiffness": (1e5, "N/m"),
    "damping": (7.5e5, "N s/m^2"),
    "cutting_linear": (1.5e5, "N/m"),
    "cutting_quadratic": (2.9e5, "N/m^2"),
    "cutting_velocity": (0.005, "m/s"),
}


def _soil_toml(fields, name="clay"):
    lines = []
    for field, (value, unit) in fields.items():
        lines += [f"[soil.{name}.{field}]", f"value = {value}", f'unit = "{unit}"', ""]
    return "\n".join(lines)


def test_load_soil_from_file(tmp_path):
    p = tmp_path / "soil.toml"
    p.write_text(_soil_toml(GOOD_SOIL))
    assert float(loads.load_soil(p).cutting_linear) == 1.5e5
    p.write_text(_soil_toml(GOOD_SOIL) + _soil_toml(GOOD_SOIL, "other"))
    with pytest.raises(ValueError, match="pick one with name="):
        loads.load_soil(p)
    assert float(loads.load_soil(p, "other").stiffness) == 1e5
    with pytest.raises(ValueError, match="no soil 'third'"):
        loads.load_soil(p, "third")


@pytest.mark.parametrize(
    "change, match",
    [
        ({"stiffness": (-1.0, "N/m")}, r"soil\.clay\.stiffness: must be >= 0"),
        ({"damping": (1.0, "N s/m")}, r"soil\.clay\.damping\.unit: expected 'N s/m\^2'"),
        ({"cutting_velocity": (0.0, "m/s")}, r"soil\.clay\.cutting_velocity: must be > 0"),
        (
            {"cutting_linear": ('"big"', "N/m")},
            r"soil\.clay\.cutting_linear\.value: must be a number",
        ),
        ({"cutting_linear": ("nan", "N/m")}, r"soil\.clay\.cutting_linear: must be finite"),
        ({"cohesion": (1.0, "Pa")}, r"soil\.clay: unknown field\(s\) cohesion"),
        ({"cutting_quadratic": None}, r"soil\.clay\.cutting_quadratic: missing"),
    ],
)
def test_load_soil_errors_name_the_field(tmp_path, change, match):
    fields = dict(GOOD_SOIL)
    for k, v in change.items():
        if v is None:
            del fields[k]
        else:
            fields[k] = v
    p = tmp_path / "bad.toml"
    p.write_text(_soil_toml(fields))
    with pytest.raises(ValueError, match=match):
        loads.load_soil(p)


def test_load_soil_bad_files(tmp_path):
    with pytest.raises(ValueError, match="neither a shipped soil"):
        loads.load_soil("peat")
    p = tmp_path / "x.toml"
    p.write_text("[soil\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        loads.load_soil(p)
    p.write_text("[soils.a]\nx = 1\n")
    with pytest.raises(ValueError, match="unknown top-level table"):
        loads.load_soil(p)


def test_sum_load_and_batch_vmap():
    total = loads.SumLoad((loads.ConstantLoad(100.0), loads.StepLoad(50.0, 1.0), _soil()))
    assert float(total(2.0, 0.13, 0.0)) == pytest.approx(100.0 + 50.0 + 3000.0)
    with pytest.raises(ValueError, match="AbstractLoad"):
        loads.SumLoad((1.0,))
    batch = jax.vmap(lambda f, t0: loads.StepLoad(f, t0, 0.0))(
        jnp.array([1.0, 2.0]), jnp.array([0.0, 5.0])
    )
    out = jax.vmap(lambda load: load(1.0, 0.0, 0.0))(batch)
    np.testing.assert_array_equal(out, [1.0, 0.0])
