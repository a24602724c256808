"""Property-based tests (hypothesis) of every file and config loader.

The property: any input either loads into a valid object or raises ``ValueError`` whose
message names the file (file loaders) or a field (dict loaders). Any other exception
(``TypeError``, ``KeyError``, ``AttributeError``, ``OverflowError``, ...) is a bug.

Inputs are the shipped files mutated (a value replaced by one of any type, a key removed or
added), written back as TOML/JSON, plus arbitrary text. Kept fast: modest ``max_examples``.
"""

from __future__ import annotations

import copy
import json
import math
import os
import tempfile
import tomllib
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxhydro as jh
from jaxhydro.plant._params import PLANT_FIELDS

# JAXHYDRO_HYPOTHESIS_EXAMPLES=2000 for a longer hunt (CI keeps the fast default).
SETTINGS = settings(
    max_examples=int(os.environ.get("JAXHYDRO_HYPOTHESIS_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _shipped(name: str) -> dict:
    return tomllib.loads(resources.files("jaxhydro").joinpath("data", name).read_text())


AXIS = _shipped("bucket.toml")
UNCERTAINTY = _shipped("uncertainty_default.toml")
TASKS = _shipped("tasks_default.toml")
SOILS = _shipped("soil.toml")
GAINS = jh.control.gains_to_dict(jh.design_gains(jh.load_axis("bucket")))

# --- strategies ---------------------------------------------------------------------------------

_names = st.sampled_from(
    [
        *PLANT_FIELDS,
        *jh.control.GAIN_NAMES,
        "value",
        "unit",
        "lo",
        "hi",
        "mode",
        "distribution",
        "x",
    ]
)
_keys = st.one_of(_names, st.text(max_size=6))
_toml_scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e-30, 1e30, 1e308, 0.5, 1.0, 2.0, 1e6, 10**400, -(10**30)]),
    st.text(max_size=8),
    st.sampled_from(["uniform", "log_uniform", "normal", "relative", "absolute", "fraction"]),
)
_toml_values = st.recursive(
    _toml_scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(_keys, inner, max_size=3),
    max_leaves=6,
)
# JSON adds null; Python dicts (the *_from_dict loaders) may have keys of any type.
_json_values = st.recursive(
    st.one_of(_toml_scalars, st.none(), st.integers()),
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.one_of(_keys, st.integers(), st.none()), inner, max_size=3)
    ),
    max_leaves=6,
)


def _paths(tree, prefix=()):
    """Every key path into nested dicts."""
    out = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    return out


def _mutate(draw, base: dict, values=_toml_values, rounds: int = 3) -> dict:
    """``base`` with a few keys replaced by any value, removed, or added."""
    tree = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, rounds))):
        paths = _paths(tree)
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if not paths:
            action = "add"
        if action == "add":
            dicts = [()] + [p for p in paths if isinstance(_get(tree, p), dict)]
            parent = _get(tree, draw(st.sampled_from(dicts)))
            parent[draw(_keys)] = draw(values)
            continue
        path = draw(st.sampled_from(paths))
        parent = _get(tree, path[:-1])
        if action == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(values)
    return tree


def _mutate_child(draw, child, values=_json_values):
    """``child`` mutated as the value of a wrapper key (so that it may itself be replaced by
    a value of any type); ``None`` when the mutation removed it."""
    return _mutate(draw, {"child": child}, values).get("child")


def _get(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def _toml_string(text: str) -> str:
    """A TOML basic string: control characters, quotes and backslashes escaped."""
    out = []
    for c in text:
        if c in '"\\' or ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return (
            "{ " + ", ".join(f"{_toml_string(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
        )
    raise TypeError(type(v))


def _toml(data: dict) -> str:
    text = "\n".join(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in data.items()) + "\n"
    tomllib.loads(text)  # the emitter writes valid TOML
    return text


def _check_file(load, text: str | bytes | None, suffix: str, valid, name="input") -> None:
    """``load(path)`` on ``text`` (``bytes``: raw content; ``None``: ``path`` is a
    directory): a valid object, or ValueError naming the file."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}{suffix}"
        if text is None:
            path.mkdir()
        elif isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", jh.plant.PlausibilityWarning)
            try:
                obj = load(path)
            except ValueError as err:
                assert str(path) in str(err) or path.name in str(err), str(err)
                return
        valid(obj)


def _check_dict(build, data, names, valid) -> None:
    """``build(data)``: a valid object, or ValueError naming a field (or where it is)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jh.plant.PlausibilityWarning)
        try:
            obj = build(data)
        except ValueError as err:
            msg = str(err)
            keys = [str(k) for k in (data if isinstance(data, dict) else {})]
            assert any(n in msg for n in (*names, *keys)), msg
            return
    valid(obj)


# --- validity of what loads ---------------------------------------------------------------------


def _valid_plant(result) -> None:
    plant = result[0] if isinstance(result, tuple) else result
    assert isinstance(plant, jh.PlantParams)
    for name in PLANT_FIELDS:
        assert math.isfinite(float(getattr(plant, name))), name


def _valid_uncertainty(model) -> None:
    assert isinstance(model, jh.UncertaintyModel)
    for q in model.quantities:
        assert isinstance(q, jh.batch.Uncertain) and q.lo <= q.hi
        assert math.isfinite(q.lo) and math.isfinite(q.hi)


def _valid_gains(gains) -> None:
    assert isinstance(gains, jh.Gains)
    for name, value in jh.control.gains_to_dict(gains).items():
        assert math.isfinite(value), name
        assert value > 0 or name == "L1", name


def _valid_tasks(dist) -> None:
    assert isinstance(dist, jh.loop.TaskDistribution)


def _valid_soil(soil) -> None:
    assert isinstance(soil, jh.plant.SoilParams)
    assert all(np.isfinite(np.asarray(x)) for x in (soil.stiffness, soil.damping))


# --- axis TOML ----------------------------------------------------------------------------------


@SETTINGS
@given(st.data())
def test_axis_file_mutated(data):
    _check_file(jh.plant.read_axis_file, _toml(_mutate(data.draw, AXIS)), ".toml", _valid_plant)


@SETTINGS
@given(st.text(max_size=200))
def test_axis_file_arbitrary_text(text):
    _check_file(jh.plant.read_axis_file, text, ".toml", _valid_plant)


@SETTINGS
@given(st.data())
def test_plant_from_dict(data):
    values = {k: v["value"] for k, v in AXIS["parameters"].items()}
    mutated = _mutate_child(data.draw, values)
    if not isinstance(mutated, dict):
        return  # plant_from_dict takes a mapping
    _check_dict(jh.plant.plant_from_dict, mutated, ("plant parameters",), _valid_plant)


# --- uncertainty TOML ---------------------------------------------------------------------------


@SETTINGS
@given(st.data())
def test_uncertainty_file_mutated(data):
    text = _toml(_mutate(data.draw, UNCERTAINTY))
    _check_file(jh.load_uncertainty, text, ".toml", _valid_uncertainty)


@SETTINGS
@given(st.text(max_size=200))
def test_uncertainty_file_arbitrary_text(text):
    _check_file(jh.load_uncertainty, text, ".toml", _valid_uncertainty)


@SETTINGS
@given(st.data())
def test_uncertainty_from_dict(data):
    table = _mutate_child(data.draw, UNCERTAINTY["uncertainty"])
    _check_dict(jh.batch.uncertainty_from_dict, table, ("uncertainty",), _valid_uncertainty)


# --- gains JSON ---------------------------------------------------------------------------------


@SETTINGS
@given(st.data())
def test_gains_file_mutated(data):
    text = json.dumps(_mutate_child(data.draw, GAINS))
    _check_file(jh.load_gains, text, ".json", _valid_gains)


@SETTINGS
@given(st.one_of(st.text(max_size=100), _json_values.map(json.dumps)))
def test_gains_file_arbitrary(text):
    _check_file(jh.load_gains, text, ".json", _valid_gains)


@SETTINGS
@given(st.data())
def test_gains_from_dict(data):
    values = _mutate_child(data.draw, GAINS)
    if not isinstance(values, dict):
        return  # gains_from_dict takes a mapping
    _check_dict(jh.control.gains_from_dict, values, ("gains", *jh.control.GAIN_NAMES), _valid_gains)


# --- task distribution and soil TOML ------------------------------------------------------------


@SETTINGS
@given(st.data())
def test_task_distribution_file_mutated(data):
    kind = data.draw(st.sampled_from(sorted(TASKS)))
    text = _toml(_mutate(data.draw, {kind: TASKS[kind]}))
    _check_file(jh.load_task_distribution, text, ".toml", _valid_tasks)


@SETTINGS
@given(st.text(max_size=200))
def test_task_distribution_arbitrary_text(text):
    _check_file(jh.load_task_distribution, text, ".toml", _valid_tasks)


@SETTINGS
@given(st.data())
def test_soil_file_mutated(data):
    name = data.draw(st.sampled_from(sorted(SOILS["soil"])))
    text = _toml(_mutate(data.draw, {"soil": {name: SOILS["soil"][name]}}))
    _check_file(jh.plant.load_soil, text, ".toml", _valid_soil)


@SETTINGS
@given(st.text(max_size=200))
def test_soil_arbitrary_text(text):
    _check_file(jh.plant.load_soil, text, ".toml", _valid_soil)


# --- any file content, a directory, a missing file ----------------------------------------------

FILE_LOADERS = {
    "axis": (jh.plant.read_axis_file, ".toml", _valid_plant),
    "uncertainty": (jh.load_uncertainty, ".toml", _valid_uncertainty),
    "gains": (jh.load_gains, ".json", _valid_gains),
    "tasks": (jh.load_task_distribution, ".toml", _valid_tasks),
    "soil": (jh.plant.load_soil, ".toml", _valid_soil),
}


@SETTINGS
@given(st.sampled_from(sorted(FILE_LOADERS)), st.binary(max_size=64))
def test_file_loaders_any_bytes(loader, content):
    load, suffix, valid = FILE_LOADERS[loader]
    _check_file(load, content, suffix, valid)


def test_file_loaders_directory_and_missing_file(tmp_path):
    for loader, (load, suffix, valid) in FILE_LOADERS.items():
        _check_file(load, None, suffix, valid)  # a directory
        missing = tmp_path / f"missing{suffix}"
        try:
            load(missing)
        except ValueError as err:
            assert "missing" in str(err), (loader, str(err))
        else:
            raise AssertionError(f"{loader}: a missing file loaded")


def test_digging_soil_path_too_long(tmp_path):
    path = tmp_path / "tasks.toml"
    path.write_text(f'[digging]\nsoil = "{"a" * 5000}"\n')
    try:
        jh.load_task_distribution(path)
    except ValueError as err:
        assert str(path) in str(err) and "soil" in str(err)
    else:
        raise AssertionError("an impossible soil path loaded")


# --- the strategies reach both outcomes (the properties are not vacuous) -----------------------


def test_unmutated_inputs_load():
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, data, load in (
            ("axis.toml", AXIS, jh.plant.read_axis_file),
            ("u.toml", UNCERTAINTY, jh.load_uncertainty),
            ("soil.toml", {"soil": {"s": SOILS["soil"]["medium_clay"]}}, jh.plant.load_soil),
            ("tasks.toml", {"paper": TASKS["paper"]}, jh.load_task_distribution),
        ):
            (tmp / name).write_text(_toml(data))
            assert load(tmp / name) is not None
        (tmp / "g.json").write_text(json.dumps(GAINS))
        assert jh.control.gains_to_dict(jh.load_gains(tmp / "g.json")) == GAINS


# --- regressions: inputs that crashed the loaders before (found while writing this suite) ------


def test_regressions_give_value_errors(tmp_path):
    plant = {k: v["value"] for k, v in AXIS["parameters"].items()}
    cases = [
        (lambda: jh.control.gains_from_dict(dict(GAINS, K=10**400)), "'K'"),  # OverflowError
        (lambda: jh.control.gains_from_dict({**GAINS, 3: 1.0}), "unknown field"),  # TypeError
        (lambda: jh.control.gains_from_dict([1.0]), "gains"),
        (lambda: jh.plant.plant_from_dict(dict(plant, mass=10**400)), "'mass'"),  # OverflowError
        (lambda: jh.plant.plant_from_dict({**plant, 3: 1.0}), "field names"),  # TypeError
        (lambda: jh.plant.plant_from_dict(None), "plant parameters"),  # AttributeError
        (lambda: jh.batch.uncertainty_from_dict({"mass": {"lo": 1, "hi": 10**400}}), "mass.hi"),
        (lambda: jh.batch.uncertainty_from_dict({"mass": {"lo": 1, "hi": 2, 3: 4}}), "mass"),
        (lambda: jh.load_uncertainty(tmp_path), "is a directory"),  # IsADirectoryError
    ]
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"\xff\xfe")
    for load in (jh.load_uncertainty, jh.plant.load_soil, jh.load_task_distribution):
        cases.append((lambda load=load: load(bad), str(bad)))  # UnicodeDecodeError, no file
    for case, expected in cases:
        try:
            case()
        except ValueError as err:
            assert expected in str(err), (expected, str(err))
        else:
            raise AssertionError(f"loaded: {expected}")
