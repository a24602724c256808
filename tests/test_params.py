"""Parameter loading and validation: shipped axes, bad TOML files, bad gains and options.

Expected values come from the design document (docs/parameters.md: bore/rod diameters,
strokes, masses, natural frequencies), not from the shipped TOML files themselves.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh

# docs/parameters.md, "Per axis (nominal)": bore, rod [m], stroke [m], mass [kg],
# load [N], rated flow [L/min at 35 bar per land], natural frequency at mid-stroke [Hz].
DOC = {
    "boom": (0.055, 0.030, 0.40, 3000.0, 5000.0, 20.0, 11.7),
    "stick": (0.050, 0.030, 0.36, 1200.0, 2000.0, 15.0, 16.8),
    "bucket": (0.045, 0.025, 0.30, 300.0, 500.0, 10.0, 31.9),
}


def _shipped(axis: str) -> dict:
    text = resources.files("jaxhydro").joinpath("data", f"{axis}.toml").read_text()
    return tomllib.loads(text)


def _toml_value(x) -> str:
    if isinstance(x, str):
        return '"' + x.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    return str(x)


def _write(tmp_path, data: dict, name: str = "axis.toml"):
    """Minimal TOML writer for the two-level tables of an axis file."""
    lines = []
    for table, body in data.items():
        if all(isinstance(v, dict) for v in body.values()):
            for key, entry in body.items():
                lines.append(f"[{table}.{key}]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
                lines.append("")
        else:
            lines.append(f"[{table}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
            lines.append("")
    path = tmp_path / name
    path.write_text("\n".join(lines))
    return path


def _names(field: str) -> str:
    return rf"\b{re.escape(field)}\b"


@pytest.mark.parametrize("axis", jh.AXES)
def test_shipped_axis_matches_design_document(axis):
    bore, rod, stroke, mass, load, q_rated, f_nat = DOC[axis]
    plant = jh.load_axis(axis)
    for name in jh.plant.PLANT_FIELDS:
        value = np.asarray(getattr(plant, name))
        assert value.shape == () and np.isfinite(value), name
    np.testing.assert_allclose(plant.area_cap, math.pi / 4 * bore**2, rtol=1e-12)
    np.testing.assert_allclose(plant.area_rod, math.pi / 4 * (bore**2 - rod**2), rtol=1e-12)
    assert plant.stroke == stroke and plant.mass == mass and plant.external_load == load
    # k_v = Q_N / (10 V sqrt(35 bar)), Q_N in m^3/s.
    np.testing.assert_allclose(
        plant.valve_flow_gain, q_rated / 60e3 / (10.0 * math.sqrt(35e5)), rtol=1e-12
    )
    np.testing.assert_allclose(plant.c_gain, plant.valve_flow_gain * plant.bulk_modulus)
    # omega_h^2 = beta/M (A1^2/V1 + A2^2/V2) at mid-stroke, as tabulated (3 digits).
    f = float(jh.plant.hydraulic_natural_frequency(plant)) / (2 * math.pi)
    assert abs(f - f_nat) <= 0.051, f


@pytest.mark.parametrize("axis", jh.AXES)
def test_provenance_covers_every_field(axis):
    plant, prov = jh.plant.axis_provenance(axis)
    assert set(prov) == set(jh.plant.PLANT_FIELDS)
    for name, entry in prov.items():
        assert entry["tag"] in ("S", "C", "E"), name
        assert entry["unit"] and entry["source"], name
    assert jh.load_axis(axis) == plant


def test_round_trip_through_file(tmp_path):
    path = _write(tmp_path, _shipped("stick"))
    plant, _ = jh.plant.read_axis_file(path)
    assert plant == jh.load_axis("stick")
    assert jh.load_axis(str(path)) == plant  # load_axis also takes a path


def _with(axis, field, **entry):
    data = _shipped(axis)
    data["parameters"][field] = {**data["parameters"][field], **entry}
    return data


BAD_VALUES = [
    ("area_cap", -1.0e-3),  # negative area
    ("area_cap", 0.0),
    ("area_rod", 0.0015904312808798326),  # area_rod == area_cap (bucket)
    ("area_rod", 2.0e-3),  # area_rod > area_cap
    ("dead_volume_cap", 0.0),
    ("dead_volume_rod", -1.0e-5),
    ("mass", 0.0),
    ("stroke", -0.3),
    ("bulk_modulus", -1.0e9),
    ("valve_flow_gain", 0.0),
    ("viscous_friction", -1.0),
    ("coulomb_friction", -1.0),
    ("leakage", -1.0e-13),
    ("spool_time_constant", -0.005),
    ("transition_pressure", 0.0),
    ("stribeck_ratio", 0.9),  # static friction below Coulomb
    ("supply_pressure", 0.0),
    ("relief_pressure", 1.0e7),  # below the 14 MPa supply
    ("max_voltage", 0.0),
    ("pressure_noise_std", -1.0),
    ("mass", math.nan),
    ("bulk_modulus", math.inf),
    ("external_load", -math.inf),
    ("coulomb_friction", "two hundred"),
]


@pytest.mark.parametrize(("field", "value"), BAD_VALUES)
def test_bad_value_in_file_names_the_field(tmp_path, field, value):
    path = _write(tmp_path, _with("bucket", field, value=value))
    with pytest.raises(ValueError, match=_names(field)):
        jh.plant.read_axis_file(path)


def test_supply_not_above_tank_names_supply(tmp_path):
    path = _write(tmp_path, _with("bucket", "tank_pressure", value=14.0e6))
    with pytest.raises(ValueError, match=_names("supply_pressure")):
        jh.plant.read_axis_file(path)


@pytest.mark.parametrize(
    ("field", "unit"), [("area_cap", "mm^2"), ("supply_pressure", "bar"), ("mass", "t")]
)
def test_wrong_unit_names_the_field(tmp_path, field, unit):
    path = _write(tmp_path, _with("bucket", field, unit=unit))
    with pytest.raises(ValueError, match=_names(field)) as err:
        jh.plant.read_axis_file(path)
    assert unit in str(err.value)


@pytest.mark.parametrize("field", ["area_cap", "dead_volume_rod", "pressure_noise_std"])
def test_missing_field_names_it(tmp_path, field):
    data = _shipped("bucket")
    del data["parameters"][field]
    with pytest.raises(ValueError, match=_names(field)):
        jh.plant.read_axis_file(_write(tmp_path, data))


def test_unknown_field_names_it(tmp_path):
    data = _shipped("bucket")
    data["parameters"]["piston_colour"] = {"value": 1.0, "unit": "1"}
    with pytest.raises(ValueError, match=_names("piston_colour")):
        jh.plant.read_axis_file(_write(tmp_path, data))


def test_entry_without_value_names_it(tmp_path):
    data = _shipped("bucket")
    data["parameters"]["mass"] = {"unit": "kg", "tag": "E"}
    with pytest.raises(ValueError, match=_names("mass")):
        jh.plant.read_axis_file(_write(tmp_path, data))


def test_malformed_files(tmp_path):
    with pytest.raises(ValueError, match="parameters"):
        jh.plant.read_axis_file(_write(tmp_path, {"axis": {"name": "bucket"}}))
    bad = tmp_path / "broken.toml"
    bad.write_text("[parameters.mass\nvalue = 1")
    with pytest.raises(ValueError, match="TOML"):
        jh.plant.read_axis_file(bad)
    with pytest.raises(ValueError, match="unknown axis"):
        jh.load_axis("dipper")


def test_plant_constructor_validates_concrete_values():
    good = {k: float(getattr(jh.load_axis("bucket"), k)) for k in jh.plant.PLANT_FIELDS}
    assert jh.plant.plant_from_dict(good) == jh.load_axis("bucket")
    with pytest.raises(ValueError, match=_names("area_rod")):
        jh.PlantParams(**{**good, "area_rod": 2 * good["area_cap"]})
    with pytest.raises(ValueError, match=_names("bulk_modulus")):
        jh.plant.plant_from_dict({**good, "bulk_modulus": math.nan})


# --- gains ---------------------------------------------------------------------------


def _gain_dict():
    # Plausible bucket gains (magnitudes of the design rules); any valid set will do here.
    return {
        "K": 1.1e6,
        "phi": 6.1e3,
        "k_p": 6.0e5,
        "k_v": 6.9e4,
        "L1": 173.6,
        "L2": 7.97e3,
        "M": 10.7,
        "gamma": 1.0e-4,
    }


def test_gains_round_trip():
    d = _gain_dict()
    assert tuple(d) == jh.control.GAIN_NAMES
    assert jh.control.gains_to_dict(jh.control.gains_from_dict(d)) == d
    # L1 only needs L1 > -w/m for a stable observer, so zero and negative values are allowed.
    assert jh.control.gains_from_dict({**d, "L1": -1.0}).L1 == -1.0


@pytest.mark.parametrize("field", jh.control.GAIN_NAMES)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "fast"])
def test_gains_non_finite_or_not_a_number(field, value):
    with pytest.raises(ValueError, match=_names(field)):
        jh.control.gains_from_dict({**_gain_dict(), field: value})


@pytest.mark.parametrize("field", [g for g in jh.control.GAIN_NAMES if g != "L1"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_gains_must_be_positive(field, value):
    with pytest.raises(ValueError, match=_names(field)):
        jh.control.gains_from_dict({**_gain_dict(), field: value})


@pytest.mark.parametrize(("field", "value"), [("K", -1.0), ("phi", 0.0), ("M", math.nan)])
def test_gains_constructor_refuses_concrete_values_outside_their_constraints(field, value):
    with pytest.raises(ValueError, match=_names(field)):
        jh.Gains(**{**_gain_dict(), field: value})
    # L1 takes either sign; traced values (the run-time tier) are not checked.
    assert jh.Gains(**{**_gain_dict(), "L1": -5.0}).L1 == -5.0
    traced = jax.jit(lambda k: jh.Gains(**{**_gain_dict(), "K": k}).K)(jnp.asarray(-1.0))
    assert float(traced) == -1.0


def test_gains_missing_and_unknown():
    d = _gain_dict()
    del d["gamma"]
    with pytest.raises(ValueError, match=_names("gamma")):
        jh.control.gains_from_dict(d)
    with pytest.raises(ValueError, match=_names("K_i")):
        jh.control.gains_from_dict({**_gain_dict(), "K_i": 1.0})


# --- simulation options ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("control_period", {"control_period": 0.0}),
        ("control_period", {"control_period": -0.002}),
        ("duration", {"duration": 0.001}),
        ("substeps", {"substeps": 0}),
        ("substeps", {"substeps": 2.5}),
        ("solver", {"solver": "rk45"}),
        ("integrator", {"integrator": "euler"}),
        ("solver", {"integrator": "adaptive", "solver": "rk4"}),
        ("force_rate", {"force_rate": "exact"}),
        ("metric_start", {"duration": 1.0, "metric_start": 1.0}),
        ("metric_start", {"metric_start": -0.1}),
    ],
)
def test_simulation_options_name_the_bad_field(field, kwargs):
    with pytest.raises(ValueError, match=_names(field)):
        jh.SimulationOptions(**kwargs)


def test_simulation_options_defaults_are_valid():
    opt = jh.SimulationOptions()
    assert opt.num_steps == 10_000  # 20 s at T = 2 ms (paper Section V)
    assert jh.SimulationOptions(duration=0.5, metric_start=0.2).num_steps == 250


# -- strict types, plausibility, metadata (each field declared once) ----------------------


def _nominal_dict():
    plant = jh.load_axis("bucket")
    return {k: float(getattr(plant, k)) for k in jh.plant.PLANT_FIELDS}


@pytest.mark.parametrize("bad", ["120", True, [1.0, 2.0], None])
def test_plant_values_must_be_numbers(bad):
    values = _nominal_dict()
    values["mass"] = bad
    with pytest.raises(ValueError, match="'mass'"):
        jh.plant.plant_from_dict(values)


@pytest.mark.parametrize(
    ("field", "factor"), [("stroke", 1e6 / 0.3), ("bulk_modulus", 1e21), ("valve_flow_gain", 1e3)]
)
def test_implausible_magnitudes_warn(field, factor):
    values = _nominal_dict()
    values[field] *= factor
    with pytest.warns(jh.plant.PlausibilityWarning, match=field):
        jh.plant.plant_from_dict(values)


def test_missing_or_directory_axis_file_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        jh.plant.read_axis_file(tmp_path / "none.toml")
    with pytest.raises(ValueError, match="directory"):
        jh.plant.read_axis_file(tmp_path)


def test_field_metadata_drives_the_nominal_model_and_the_box():
    info = jh.plant.PLANT_FIELD_INFO
    assert tuple(info) == jh.plant.PLANT_FIELDS
    for name, meta in info.items():
        assert (
            meta["unit"]
            and meta["doc"]
            and meta["sign"] in ("positive", "non_negative", "any", "at_least_one")
        ), name
        assert name in jh.plant.PLAUSIBLE
    nominal = [k for k, m in info.items() if m["nominal"]]
    model = jh.NominalModel.from_plant(jh.load_axis("boom"), c_gain_scale=0.5)
    fields = [f.name for f in dataclasses.fields(model)]
    assert fields == [*nominal, "c_gain"]
    assert float(model.c_gain) == pytest.approx(0.5 * float(jh.load_axis("boom").c_gain))
    uncertain = {k for k, m in info.items() if m["uncertain"]}
    assert set(jh.batch.UNCERTAIN_QUANTITIES) == uncertain | {
        "initial_pressure_cap",
        "initial_pressure_rod",
    }
    # Every positive field rejects 0 with the field named (validation reads the metadata).
    for name in (k for k, m in info.items() if m["sign"] == "positive"):
        values = _nominal_dict()
        values[name] = 0.0
        with pytest.raises(ValueError, match=repr(name)):
            jh.plant.plant_from_dict(values)
