"""Uncertainty model: TOML loading and its errors, seeded sampling, distributions, bounds."""

import math
import textwrap

import jax
import numpy as np
import pytest
import scipy.stats

import jaxhydro as jh

NOMINAL = jh.load_axis("bucket")
N = 4000

# The ranges of docs/parameters.md ("Uncertainty ranges"), written out here
# independently of the shipped TOML: (mode, lo, hi) of the draw.
DOC_RANGES = {
    "valve_flow_gain": ("relative", 0.6, 1.4),  # C_gain +-40 %
    "bulk_modulus": ("relative", 0.5, 1.2),  # -50 % / +20 %
    "supply_pressure": ("relative", 0.9, 1.1),  # +-10 %
    "mass": ("relative", 0.5, 2.0),  # x0.5 to x2
    "external_load": ("relative", 0.0, 2.0),  # 0 to 2x nominal
    "coulomb_friction": ("relative", 0.5, 1.5),  # +-50 %
    "viscous_friction": ("relative", 0.5, 1.5),
    "leakage": ("relative", 0.0, 10.0),  # 0 to 10x nominal
    "initial_pressure_cap": ("fraction", 0.0, 1.0),  # anywhere in [P_T, P_S]
    "initial_pressure_rod": ("fraction", 0.0, 1.0),
    "pressure_noise_std": ("absolute", 0.0, 0.1e6),  # 0-0.1 MPa rms
    "spool_time_constant": ("absolute", 0.0, 0.010),  # 0-10 ms
}


@pytest.fixture(scope="module")
def default_samples():
    unc = jh.default_uncertainty("bucket")
    return unc, jh.sample_scenarios(jax.random.key(7), NOMINAL, N, unc)


def test_default_matches_design_document():
    unc = jh.default_uncertainty("bucket")
    assert set(unc.names) == set(DOC_RANGES)
    for name, (mode, lo, hi) in DOC_RANGES.items():
        spec = unc[name]
        assert (spec.mode, spec.lo, spec.hi) == (mode, lo, hi), name
    assert unc["mass"].distribution == "log_uniform"
    # Same relative box for every axis.
    assert jh.default_uncertainty("boom") == unc == jh.load_uncertainty("stick")


def test_samples_within_bounds(default_samples):
    unc, sc = default_samples
    values = sc.values(unc.names)
    ps, pt = np.asarray(sc.plant.supply_pressure), np.asarray(sc.plant.tank_pressure)
    for name, (mode, lo, hi) in DOC_RANGES.items():
        v = values[name]
        assert v.shape == (N,)
        if mode == "relative":
            r = v / float(getattr(NOMINAL, name))
            assert r.min() >= lo and r.max() <= hi, name
            # Spread over most of the range (not stuck at the nominal value).
            assert r.min() < lo + 0.01 * (hi - lo) and r.max() > hi - 0.01 * (hi - lo), name
        elif mode == "fraction":
            assert np.all(v >= pt) and np.all(v <= ps), name
            f = (v - pt) / (ps - pt)
            assert f.min() < 0.01 and f.max() > 0.99, name
        else:
            assert v.min() >= lo and v.max() <= hi and v.max() > 0.99 * hi, name
    # Everything not uncertain is the nominal value.
    for name in jh.plant.PLANT_FIELDS:
        if name not in unc.names and name != "relief_pressure":
            np.testing.assert_array_equal(getattr(sc.plant, name), getattr(NOMINAL, name))
    assert np.all(np.asarray(sc.plant.relief_pressure) >= ps)
    assert sc.noise_key.shape == (N,)
    assert sc.nominal is NOMINAL


def test_sampling_is_reproducible_and_streams_independent():
    unc = jh.default_uncertainty("bucket")
    a = jh.sample_scenarios(jax.random.key(3), NOMINAL, 64, unc)
    b = jh.sample_scenarios(jax.random.key(3), NOMINAL, 64, unc)
    c = jh.sample_scenarios(jax.random.key(4), NOMINAL, 64, unc)
    la, lb, lc = (jax.tree.leaves((s.plant, s.initial_pressures)) for s in (a, b, c))
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(
        jax.random.key_data(a.noise_key), jax.random.key_data(b.noise_key)
    )
    assert not np.array_equal(a.plant.mass, c.plant.mass)
    # Removing one quantity leaves the other quantities' samples unchanged.
    d = jh.sample_scenarios(jax.random.key(3), NOMINAL, 64, unc.without("bulk_modulus"))
    np.testing.assert_array_equal(d.plant.mass, a.plant.mass)
    np.testing.assert_array_equal(d.plant.bulk_modulus, NOMINAL.bulk_modulus)
    # Different quantities with the same range draw different (independent) samples.
    fc = np.asarray(a.plant.coulomb_friction) / NOMINAL.coulomb_friction
    fv = np.asarray(a.plant.viscous_friction) / NOMINAL.viscous_friction
    assert not np.allclose(fc, fv)


def test_distributions_match_scipy(default_samples):
    unc, sc = default_samples
    # log-uniform mass x0.5-x2: median sqrt(0.5 * 2) = 1, log uniformly spread.
    r = np.asarray(sc.plant.mass) / NOMINAL.mass
    assert abs(np.median(r) - 1.0) < 0.05
    assert scipy.stats.kstest(r, scipy.stats.loguniform(0.5, 2.0).cdf).pvalue > 1e-3
    # uniform (a plain uniform would have median 1.25 on [0.5, 2]).
    g = np.asarray(sc.plant.valve_flow_gain) / NOMINAL.valve_flow_gain
    assert scipy.stats.kstest(g, scipy.stats.uniform(0.6, 0.8).cdf).pvalue > 1e-3
    assert scipy.stats.kstest(r, scipy.stats.uniform(0.5, 1.5).cdf).pvalue < 1e-6
    # Initial pressure fractions uniform on [0, 1] and independent of each other.
    f1 = np.asarray(sc.initial_pressures[0]) / np.asarray(sc.plant.supply_pressure)
    f2 = np.asarray(sc.initial_pressures[1]) / np.asarray(sc.plant.supply_pressure)
    assert scipy.stats.kstest(f1, "uniform").pvalue > 1e-3
    assert abs(np.corrcoef(f1, f2)[0, 1]) < 0.1


def test_normal_truncated_and_clipped():
    trunc = jh.batch.Uncertain(
        "mass", "normal", lo=0.8, hi=1.5, mean=1.0, std=0.2, bounds="truncate"
    )
    clip = jh.batch.Uncertain("mass", "normal", lo=0.8, hi=1.5, mean=1.0, std=0.2, bounds="clip")
    key = jax.random.key(11)
    t = np.asarray(trunc.sample_draws(key, N))
    c = np.asarray(clip.sample_draws(key, N))
    assert t.min() >= 0.8 and t.max() <= 1.5 and c.min() >= 0.8 and c.max() <= 1.5
    a, b = (0.8 - 1.0) / 0.2, (1.5 - 1.0) / 0.2
    ref = scipy.stats.truncnorm(a, b, loc=1.0, scale=0.2)
    assert scipy.stats.kstest(t, ref.cdf).pvalue > 1e-3
    # Clipping puts the tail mass P(x < 0.8) = Phi(-1) = 0.159 exactly on the bound.
    frac = np.mean(c == 0.8)
    assert abs(frac - scipy.stats.norm.cdf(-1.0)) < 4 * math.sqrt(0.16 * 0.84 / N)
    assert np.mean(t == 0.8) < 0.01


def test_absolute_mode_and_empty_model():
    unc = jh.UncertaintyModel(
        (jh.batch.Uncertain("mass", "uniform", 100.0, 200.0, mode="absolute"),)
    )
    sc = jh.sample_scenarios(jax.random.key(0), NOMINAL, 500, unc)
    m = np.asarray(sc.plant.mass)
    assert m.min() >= 100 and m.max() <= 200 and abs(m.mean() - 150) < 5
    # No uncertainty: every sample is the nominal plant at its null pressures.
    nom = jh.batch.nominal_scenario(NOMINAL, 3)
    p1, p2 = jh.plant.null_pressures(NOMINAL)
    np.testing.assert_allclose(nom.initial_pressures[0], p1, rtol=1e-15)
    np.testing.assert_allclose(nom.initial_pressures[1], p2, rtol=1e-15)
    # The null pressures hold the load: A1 p1 - A2 p2 = F_ext.
    f = NOMINAL.area_cap * p1 - NOMINAL.area_rod * p2
    assert abs(f - NOMINAL.external_load) < 1e-6


def test_toml_roundtrip(tmp_path):
    unc = jh.default_uncertainty("bucket").replace(
        jh.batch.Uncertain("mass", "normal", 0.5, 2.0, mean=1.0, std=0.3, bounds="clip")
    )
    lines = []
    for name, spec in unc.to_dict().items():
        lines.append(f"[uncertainty.{name}]")
        for k, v in spec.items():
            lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
    path = tmp_path / "u.toml"
    path.write_text("\n".join(lines) + "\n")
    assert jh.load_uncertainty(path) == unc


BAD_TOML = [
    ("[uncertainty.masss]\nlo = 0.5\nhi = 2.0\n", "masss"),
    ("[uncertainty.stroke]\nlo = 0.5\nhi = 2.0\n", "stroke"),
    ("[uncertainty.mass]\nlo = 2.0\nhi = 0.5\n", "uncertainty.mass.lo"),
    ('[uncertainty.mass]\ndistribution = "gamma"\nlo = 0.5\nhi = 2.0\n', "mass.distribution"),
    ('[uncertainty.mass]\nmode = "percent"\nlo = 0.5\nhi = 2.0\n', "mass.mode"),
    ("[uncertainty.mass]\nlo = 0.5\n", "mass.hi"),
    ('[uncertainty.mass]\nlo = "a"\nhi = 2.0\n', "mass.lo"),
    ("[uncertainty.mass]\nlo = 0.5\nhi = 2.0\nwidth = 1\n", "width"),
    ('[uncertainty.leakage]\ndistribution = "log_uniform"\nlo = 0.0\nhi = 10.0\n', "leakage.lo"),
    ('[uncertainty.mass]\ndistribution = "normal"\nlo = 0.5\nhi = 2.0\nmean = 1.0\n', "mass.std"),
    (
        '[uncertainty.mass]\ndistribution = "normal"\nlo = 0.5\nhi = 2.0\nmean = 3.0\nstd = 1.0\n',
        "mass.mean",
    ),
    ("[uncertainty.mass]\nlo = 0.5\nhi = 2.0\nmean = 1.0\n", "mass.mean"),
    ('[uncertainty.mass]\nmode = "fraction"\nlo = 0.5\nhi = 0.9\n', "mass.mode"),
    ('[uncertainty.initial_pressure_cap]\nmode = "fraction"\nlo = 0.0\nhi = 1.5\n', "cap.lo/hi"),
    ("[uncertainty.initial_pressure_rod]\nlo = 0.0\nhi = 1.0\n", "initial_pressure_rod.mode"),
    ("[uncertainty.external_load]\nlo = -1.0\nhi = 1.0\n", "external_load.lo"),
    ("[uncertainty.mass]\nlo = 0.5\nhi = inf\n", "mass.hi"),
    ("[uncertaintyy.mass]\nlo = 0.5\nhi = 2.0\n", "uncertaintyy"),
    ("[uncertainty]\nmass = 1.0\n", "uncertainty.mass"),
    ("[uncertainty.mass\nlo = 1", "not valid TOML"),
]


@pytest.mark.parametrize("text,field", BAD_TOML)
def test_toml_errors_name_the_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(textwrap.dedent(text))
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as err:
        jh.load_uncertainty(path)
    assert str(path) in str(err.value)


def test_api_errors():
    with pytest.raises(ValueError, match="uncertainty file not found"):
        jh.load_uncertainty("/nonexistent/u.toml")
    with pytest.raises(ValueError, match="given twice"):
        jh.UncertaintyModel((jh.batch.Uncertain("mass", lo=0.5, hi=2), jh.batch.Uncertain("mass")))
    with pytest.raises(ValueError, match="n must be"):
        jh.sample_scenarios(jax.random.key(0), NOMINAL, 0)
    with pytest.raises(ValueError, match="unknown axis"):
        jh.default_uncertainty("arm")
    # A sampled plant outside the physical range is refused by PlantParams' own check.
    zero_mass = jh.UncertaintyModel((jh.batch.Uncertain("mass", lo=0.0, hi=0.0),))
    with pytest.raises(ValueError, match="'mass' must be > 0"):
        jh.sample_scenarios(jax.random.key(0), NOMINAL, 2, zero_mass)


# --- check_uncertainty_bounds: a box whose bounds give invalid plants is refused up front ---

from jaxhydro.batch._uncertainty import check_uncertainty_bounds  # noqa: E402


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"mass": {"lo": 0.0, "hi": 0.0}}, "uncertainty.mass.lo"),
        ({"stribeck_ratio": {"lo": 0.5, "hi": 0.9}}, "uncertainty.stribeck_ratio.lo"),
        (
            {"tank_pressure": {"mode": "absolute", "lo": 100e6, "hi": 200e6}},
            "uncertainty.tank_pressure.lo",
        ),
        ({"supply_pressure": {"lo": 0.0, "hi": 0.0}}, "uncertainty.supply_pressure.lo"),
        # lo valid, hi not: the message names the bound that fails
        (
            {"tank_pressure": {"mode": "absolute", "lo": 0.0, "hi": 100e6}},
            "uncertainty.tank_pressure.hi",
        ),
        ({"stribeck_velocity": {"lo": 0.0, "hi": 2.0}}, "uncertainty.stribeck_velocity.lo"),
    ],
)
def test_invalid_bounds_are_refused_naming_the_field(table, field):
    box = jh.batch.uncertainty_from_dict(table)
    with pytest.raises(ValueError, match="invalid plant") as err:
        check_uncertainty_bounds(NOMINAL, box)
    assert str(err.value).startswith(field + ":")


def test_corner_of_the_box_is_checked_jointly():
    # Each bound alone is a valid plant (tank up to 8 MPa with the nominal supply; supply down
    # to 0.4 x nominal with the nominal tank), but the corner (tank hi, supply lo) is not.
    ps = float(NOMINAL.supply_pressure)
    box = jh.batch.uncertainty_from_dict(
        {
            "tank_pressure": {"mode": "absolute", "lo": 0.0, "hi": 0.5 * ps},
            "supply_pressure": {"lo": 0.4, "hi": 1.0},
        }
    )
    with pytest.raises(ValueError, match="corner") as err:
        check_uncertainty_bounds(NOMINAL, box)
    msg = str(err.value)
    assert "uncertainty.tank_pressure.hi" in msg and "uncertainty.supply_pressure.lo" in msg


def test_valid_boxes_pass_and_sample():
    check_uncertainty_bounds(NOMINAL, jh.default_uncertainty())  # the shipped box
    box = jh.batch.uncertainty_from_dict({"stribeck_ratio": {"lo": 1.0, "hi": 3.0}})
    check_uncertainty_bounds(NOMINAL, box)
    scen = jh.sample_scenarios(jax.random.key(0), NOMINAL, 8, box)
    assert np.all(np.asarray(scen.plant.stribeck_ratio) >= 1.0)


def test_absolute_initial_pressure_above_relief_is_refused():
    box = jh.batch.uncertainty_from_dict(
        {"initial_pressure_cap": {"mode": "absolute", "lo": 0.0, "hi": 1e9}}
    )
    with pytest.raises(ValueError, match=r"uncertainty\.initial_pressure_cap\.hi"):
        check_uncertainty_bounds(NOMINAL, box)
