"""Log CSV format: round trip, unit conversion, and a clear ValueError for every bad log."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxhydro as jh
from jaxhydro.io._logs import Log, read_log_csv, read_log_units, validate_log, write_log_csv

HEADER = "t [s],u [V],y [m],p1 [Pa],p2 [Pa]"


def _rows(n=20, dt=0.002):
    return [f"{k * dt!r},0.5,{0.1 + 1e-4 * k!r},3000000.0,4000000.0" for k in range(n)]


def _write(tmp_path, lines, name="log.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _log(n=50, ps=False):
    t = np.arange(n) * 0.002
    rng = np.random.default_rng(0)
    cols = dict(
        t=t,
        u=rng.uniform(-2, 2, n),
        y=0.15 + 1e-3 * rng.standard_normal(n),
        p1=3e6 + 1e4 * rng.standard_normal(n),
        p2=4e6 + 1e4 * rng.standard_normal(n),
    )
    if ps:
        cols["ps"] = 14e6 + 1e4 * rng.standard_normal(n)
    return Log(**cols, source="synthetic")


@pytest.mark.parametrize("ps", [False, True])
def test_round_trip_is_exact(tmp_path, ps):
    log = _log(ps=ps)
    path = write_log_csv(tmp_path / "run.csv", log)
    header = path.read_text().splitlines()[0]
    assert header == HEADER + (",ps [Pa]" if ps else "")
    back = read_log_csv(path)
    for c, v in log.columns().items():
        np.testing.assert_array_equal(back.columns()[c], v)
    assert (back.ps is None) == (not ps)
    assert back.n == log.n and math.isclose(back.dt, 0.002)


def test_units_are_converted_to_si_and_extra_columns_ignored(tmp_path):
    lines = ["# logger v1.2, machine 7", "t [ms],u [mV],y [mm],p1 [MPa],p2 [bar],T_oil [degC]"]
    lines += [f"{2.0 * k},500,{150.0 + k},3.0,40.0,45" for k in range(12)]
    log = read_log_csv(_write(tmp_path, lines))
    np.testing.assert_allclose(log.t[:3], [0.0, 0.002, 0.004])
    np.testing.assert_allclose(log.u, 0.5)
    np.testing.assert_allclose(log.y[:2], [0.150, 0.151])
    np.testing.assert_allclose(log.p1, 3e6)
    np.testing.assert_allclose(log.p2, 4e6)
    assert log.ps is None
    # ... and the header's units are reported, so that a report can say what was converted
    units = read_log_units(tmp_path / "log.csv")
    assert units == {"t": "ms", "u": "mV", "y": "mm", "p1": "MPa", "p2": "bar"}


@pytest.mark.parametrize(
    "header, match",
    [
        ("t [s],u [V],y [m],p1 [Pa]", r"missing column\(s\) 'p2'"),
        ("t [s],u [V],p1 [Pa],p2 [Pa]", r"missing column\(s\) 'y'"),
        ("t [s],u [V],y [m],p1 [Pa],p2 [psi]", r"column 'p2' has unit 'psi'"),
        ("t [s],u [V],y [Pa],p1 [Pa],p2 [Pa]", r"column 'y' has unit 'Pa'"),
        ("t [h],u [V],y [m],p1 [Pa],p2 [Pa]", r"column 't' has unit 'h'"),
        ("t [s],u [V],y [in],p1 [Pa],p2 [Pa]", r"column 'y' has unit 'in'; expected one of m, mm"),
        ("t [s],u [V],y [cm],p1 [Pa],p2 [Pa]", r"column 'y' has unit 'cm'.*\(SI: m\)"),
        ("t [s],u [V],y [m],p1 [psi],p2 [Pa]", r"column 'p1' has unit 'psi'; expected one of Pa"),
        ("t [s],u,y [m],p1 [Pa],p2 [Pa]", r"column 'u' has no unit"),
        ("t [s],u [V],y [m],y [m],p1 [Pa],p2 [Pa]", r"column 'y' appears twice"),
        ("t [s],u [V],y [m],p1 [Pa],p2 [Pa],1x", r"header column 6"),
    ],
)
def test_bad_header_names_the_column(tmp_path, header, match):
    rows = [r + (",0" if header.count(",") > 4 else "") for r in _rows()]
    with pytest.raises(ValueError, match=match):
        read_log_csv(_write(tmp_path, [header] + rows))


def _with_row(rows, i, text):
    rows = list(rows)
    rows[i] = text
    return rows


@pytest.mark.parametrize(
    "i, text, match",
    [
        (4, "0.008,0.5,nan,3e6,4e6", r"column 'y', row 5 \(line 6\): value 'nan' is not finite"),
        (7, "0.014,0.5,0.1,inf,4e6", r"column 'p1', row 8 .*not finite"),
        (3, "0.006,abc,0.1,3e6,4e6", r"column 'u', row 4 .*'abc' is not a number"),
        (3, "0.006,0.5,0.1,3e6,", r"column 'p2', row 4 .*'' is not a number"),
        (5, "0.010,0.5,0.1,3e6", r"column 'p2', row 6 .*missing value"),
        (6, "0.010,0.5,0.1,3e6,4e6", r"column 't', row 7: time 0.01 s does not increase"),
        (6, "0.0125,0.5,0.1,3e6,4e6", r"column 't', row 7: non-uniform sampling"),
        (9, "", r"row 10 \(line 11\) is empty"),
    ],
)
def test_bad_row_names_the_column_and_row(tmp_path, i, text, match):
    with pytest.raises(ValueError, match=match):
        read_log_csv(_write(tmp_path, [HEADER] + _with_row(_rows(), i, text)))


@pytest.mark.parametrize("column, index", [("p1", 3), ("p2", 4)])
def test_negative_absolute_pressure_is_refused_naming_column_and_row(tmp_path, column, index):
    rows = _rows()
    cells = rows[11].split(",")
    cells[index] = "-5"
    rows[11] = ",".join(cells)
    header = HEADER.replace(f"{column} [Pa]", f"{column} [MPa]")
    with pytest.raises(ValueError, match=rf"column '{column}', row 12: pressure -5000000.0 Pa"):
        read_log_csv(_write(tmp_path, [header] + rows))
    # the same check on a programmatic log (ps too), at the first impossible row
    log = _log(ps=True)
    for c in ("p1", "p2", "ps"):
        cols = log.columns()
        cols[c] = cols[c].copy()
        cols[c][[7, 30]] = -5e6
        with pytest.raises(ValueError, match=rf"column '{c}', row 8: pressure"):
            validate_log(Log(**cols, source="x"))
    # near-zero readings with sensor noise are not impossible
    cols = log.columns()
    cols["p2"] = np.full(log.n, -2e5)
    validate_log(Log(**cols))


def test_too_short_missing_and_empty_files(tmp_path):
    with pytest.raises(ValueError, match=r"column 't': 5 rows, need at least 10"):
        read_log_csv(_write(tmp_path, [HEADER] + _rows(5)))
    with pytest.raises(ValueError, match="no such log file"):
        read_log_csv(tmp_path / "absent.csv")
    with pytest.raises(ValueError, match="empty log"):
        read_log_csv(_write(tmp_path, ["# only a comment"]))


def test_validate_log_checks_programmatic_logs():
    log = _log()
    validate_log(log)
    bad = Log(log.t, log.u, log.y[:-1], log.p1, log.p2, source="x")
    with pytest.raises(ValueError, match="x: column 'y' has 49 rows"):
        validate_log(bad)
    y = np.asarray(log.y).copy()
    y[10] = np.nan
    with pytest.raises(ValueError, match=r"column 'y', row 11"):
        validate_log(Log(log.t, log.u, y, log.p1, log.p2))


def test_nothing_is_fitted_from_bad_data():
    log = _log()
    t = np.asarray(log.t).copy()
    t[20] = t[19]
    nominal = jh.load_axis("bucket")
    from jaxhydro.estimation import estimate_parameters

    with pytest.raises(ValueError, match=r"column 't', row 21"):
        estimate_parameters(Log(t, log.u, log.y, log.p1, log.p2), nominal)


_CELLS = st.sampled_from(
    ["t [s]", "t [ms]", "u [V]", "y [m]", "y [mm]", "p1 [Pa]", "p1 [bar]", "p2 [Pa]", "ps [Pa]"]
    + ["p2 [psi]", "y", "T [C]", "", "x [m]", "t [s]", "1bad"]
)
_TOKENS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "abc", "1e400", " 2.5 ", "-0"]),
    st.integers(-5, 5).map(str),
)


@settings(max_examples=150, deadline=None)
@given(
    header=st.lists(_CELLS, min_size=0, max_size=7),
    rows=st.lists(st.lists(_TOKENS, min_size=0, max_size=7), min_size=0, max_size=14),
    uniform=st.booleans(),
)
def test_any_csv_loads_or_raises_a_value_error_naming_where(
    tmp_path_factory, header, rows, uniform
):
    lines = [",".join(header)]
    for k, row in enumerate(rows):
        if uniform and row:
            row = [repr(0.002 * k)] + row[1:]
        lines.append(",".join(row))
    path = tmp_path_factory.mktemp("prop") / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    try:
        log = read_log_csv(path)
    except ValueError as err:
        msg = str(err)
        assert msg.startswith(str(path))
        assert any(w in msg for w in ("column", "row", "header")), msg
        return
    cols = log.columns()
    assert set(cols) >= {"t", "u", "y", "p1", "p2"}
    assert all(np.all(np.isfinite(v)) for v in cols.values())
    assert np.all(np.diff(cols["t"]) > 0) and log.n >= 10


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(10, 60),
    dt=st.floats(1e-4, 0.1),
    seed=st.integers(0, 2**16),
    with_ps=st.booleans(),
)
def test_round_trip_property(tmp_path_factory, n, dt, seed, with_ps):
    rng = np.random.default_rng(seed)
    cols = {c: rng.normal(0, 1e6, n) for c in ("u", "y", "p1", "p2", "ps")}
    for c in ("p1", "p2", "ps"):  # absolute pressures: >= 0
        cols[c] = np.abs(cols[c])
    if not with_ps:
        cols.pop("ps")
    log = Log(t=np.arange(n) * dt, **cols)
    path = write_log_csv(tmp_path_factory.mktemp("rt") / "log.csv", log)
    back = read_log_csv(path)
    for c, v in log.columns().items():
        np.testing.assert_array_equal(back.columns()[c], v)
