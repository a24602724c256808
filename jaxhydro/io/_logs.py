"""Machine logs of one axis: the :class:`Log` container and its validated CSV format.

A log is a uniformly sampled record of the valve command and the measured outputs:

```text
t [s],u [V],y [m],p1 [Pa],p2 [Pa],ps [Pa]
0.000,0.0,0.1500,3.121e6,4.017e6,1.401e7
0.002,0.4,0.1500,3.125e6,4.011e6,1.399e7
...
```

- ``t``: sample time [s], strictly increasing with a constant step (the command is read as
  held from one sample to the next, as a zero-order-hold controller applies it);
- ``u``: valve command over ``[t_k, t_k+1)`` [V];
- ``y``: piston position from full retraction [m]; ``p1``, ``p2``: cap- and rod-side pressure
  [Pa]; ``ps`` (optional): supply pressure [Pa], used by the replay instead of the constant
  ``supply_pressure`` when present.

Each header cell is ``name [unit]``. Accepted units (converted to SI on reading): ``t``: s, ms;
``u``: V, mV; ``y``: m, mm; pressures: Pa, kPa, MPa, bar; any other unit is refused.
:func:`read_log_units` returns the units a file's header names, so that a report can say what
was converted. Other columns are ignored (machine loggers record more channels).

Non-uniform sampling is **rejected**, not resampled: the fit replays the command as held
between samples, and interpolating a command would invent one the valve never saw; resample on
the logger side (or with ``numpy.interp`` knowingly) instead.

Pressures are absolute: a value below ``MIN_PRESSURE`` (-1 MPa; the margin below 0 admits
sensor noise and offset near zero) is impossible and refused.

Every defect raises ``ValueError`` naming the file, the column and the row (1-based data row and
file line): a missing or duplicated column, a missing or wrong unit, a non-numeric, empty, NaN
or infinite value, a short row, an impossible pressure, non-increasing time or an irregular
time step. Nothing is fitted
from a log that does not pass :func:`validate_log`.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

REQUIRED_COLUMNS = ("t", "u", "y", "p1", "p2")
OPTIONAL_COLUMNS = ("ps",)
COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
SI_UNITS = {"t": "s", "u": "V", "y": "m", "p1": "Pa", "p2": "Pa", "ps": "Pa"}
_PRESSURE_UNITS = {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5}
UNIT_FACTORS = {
    "t": {"s": 1.0, "ms": 1e-3},
    "u": {"V": 1.0, "mV": 1e-3},
    "y": {"m": 1.0, "mm": 1e-3},
    "p1": _PRESSURE_UNITS,
    "p2": _PRESSURE_UNITS,
    "ps": _PRESSURE_UNITS,
}
MIN_SAMPLES = 10
# Relative tolerance on the time step: logger clocks stamp with finite resolution (a 2 ms step
# written with 6 decimals is exact to 1e-6 s, 5e-4 relative); larger deviations are irregular.
SAMPLING_RTOL = 1e-3
PRESSURE_COLUMNS = ("p1", "p2", "ps")
# Lowest accepted absolute pressure [Pa]: 0 less a margin for sensor noise and offset near
# zero (see docs/design.md, log validation).
MIN_PRESSURE = -1e6
_HEADER_CELL = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*([^\]]*?)\s*\])?\s*$")


class Log(eqx.Module):
    """One logged experiment, SI units, uniformly sampled (module docstring).

    Arrays are 1-D of equal length ``n``; ``ps`` is ``None`` when supply pressure was not
    logged. ``source`` names where the log came from (file name) for reports.
    """

    t: Float[Array, " n"]  # sample times [s]
    u: Float[Array, " n"]  # valve command held over [t_k, t_k+1) [V]
    y: Float[Array, " n"]  # measured position [m]
    p1: Float[Array, " n"]  # measured cap-side pressure [Pa]
    p2: Float[Array, " n"]  # measured rod-side pressure [Pa]
    ps: Float[Array, " n"] | None = None  # measured supply pressure [Pa]
    source: str = eqx.field(static=True, default="")

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(np.shape(self.t)[0])

    @property
    def dt(self) -> float:
        """Sampling interval [s] (the mean step; validated uniform)."""
        t = np.asarray(self.t)
        return float((t[-1] - t[0]) / (len(t) - 1))

    @property
    def duration(self) -> float:
        """t[-1] - t[0] [s]."""
        t = np.asarray(self.t)
        return float(t[-1] - t[0])

    def columns(self) -> dict[str, np.ndarray]:
        """``{column: values}`` of the present columns (numpy, SI)."""
        out = {c: np.asarray(getattr(self, c)) for c in REQUIRED_COLUMNS}
        if self.ps is not None:
            out["ps"] = np.asarray(self.ps)
        return out

    def slice(self, start: int, stop: int | None = None) -> Log:
        """Samples ``start:stop`` (e.g. to hold out part of a log for validation)."""
        cols = {c: v[start:stop] for c, v in self.columns().items()}
        return Log(**cols, source=self.source)


def _where(source: str) -> str:
    return f"{source}: " if source else "log: "


def validate_log(log: Log) -> Log:
    """Check a :class:`Log` (shapes, finite values, pressures, increasing uniform time).

    Returns ``log``. Raises ``ValueError`` naming the column and the 1-based data row of the
    first defect: a missing required column, a non-numeric or non-1-D column, columns of
    different lengths, fewer than ``MIN_SAMPLES`` rows, a NaN or infinite value, a pressure
    below ``MIN_PRESSURE`` [Pa], non-increasing time, or a time step that differs from the
    mean step by more than ``SAMPLING_RTOL`` (relative).
    """
    where = _where(log.source)
    cols = {}
    for c in COLUMNS:
        v = getattr(log, c)
        if v is None:
            if c in REQUIRED_COLUMNS:
                raise ValueError(f"{where}column {c!r} is missing")
            continue
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{where}column {c!r} is not numeric") from None
        if a.ndim != 1:
            raise ValueError(f"{where}column {c!r} must be 1-D, got shape {a.shape}")
        cols[c] = a
    n = cols["t"].shape[0]
    for c, a in cols.items():
        if a.shape[0] != n:
            raise ValueError(f"{where}column {c!r} has {a.shape[0]} rows, column 't' has {n}")
    if n < MIN_SAMPLES:
        raise ValueError(f"{where}column 't': {n} rows, need at least {MIN_SAMPLES}")
    for c, a in cols.items():
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{where}column {c!r}, row {i + 1}: value {float(a[i])!r} is not finite"
            )
    for c in PRESSURE_COLUMNS:
        if c not in cols:
            continue
        bad = np.flatnonzero(cols[c] < MIN_PRESSURE)
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{where}column {c!r}, row {i + 1}: pressure {float(cols[c][i])!r} Pa is "
                f"impossible (absolute pressures are >= 0; accepted down to {MIN_PRESSURE:g} Pa "
                "for sensor noise); check the column's unit and the sensor's offset"
            )
    t = cols["t"]
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"{where}column 't', row {i + 1}: time {float(t[i])!r} s does not increase "
            f"(previous row {float(t[i - 1])!r} s)"
        )
    step = (t[-1] - t[0]) / (n - 1)
    bad = np.flatnonzero(np.abs(dt - step) > SAMPLING_RTOL * step)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"{where}column 't', row {i + 1}: non-uniform sampling, step {float(dt[i - 1])!r} s "
            f"where the log's mean step is {float(step)!r} s (tolerance {SAMPLING_RTOL:g} "
            "relative); resample the log uniformly before fitting"
        )
    return log


def _parse_header(row: list[str], where: str) -> dict[str, tuple[int, float, str]]:
    """``{column: (index, factor to SI, unit as written)}`` of the known columns of ``row``."""
    found: dict[str, tuple[int, float, str]] = {}
    for j, cell in enumerate(row):
        m = _HEADER_CELL.match(cell)
        if m is None:
            if cell.strip() == "":
                continue
            raise ValueError(f"{where}header column {j + 1} {cell!r}: expected 'name [unit]'")
        name, unit = m.group(1), m.group(2)
        if name not in COLUMNS:
            continue  # another channel of the logger: ignored
        if name in found:
            raise ValueError(f"{where}column {name!r} appears twice in the header")
        if unit is None or unit == "":
            raise ValueError(
                f"{where}column {name!r} has no unit; write '{name} [{SI_UNITS[name]}]'"
            )
        factors = UNIT_FACTORS[name]
        if unit not in factors:
            raise ValueError(
                f"{where}column {name!r} has unit {unit!r}; expected one of {', '.join(factors)} "
                f"(SI: {SI_UNITS[name]})"
            )
        found[name] = (j, factors[unit], unit)
    missing = [c for c in REQUIRED_COLUMNS if c not in found]
    if missing:
        raise ValueError(
            f"{where}missing column(s) {', '.join(repr(c) for c in missing)}; the header needs "
            + ",".join(f"{c} [{SI_UNITS[c]}]" for c in REQUIRED_COLUMNS)
        )
    return found


def _read_lines(path: Path) -> tuple[list[str], int]:
    """The text lines of ``path`` and the 0-based line of its header (after ``#`` comments)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such log file") from None
    except (UnicodeDecodeError, IsADirectoryError) as err:
        raise ValueError(f"{path}: not a readable CSV text file, row 1: {err}") from None
    lines = text.splitlines()
    # Leading comment lines (# ...) are allowed (logger metadata).
    first = 0
    while first < len(lines) and (lines[first].lstrip().startswith("#") or not lines[first]):
        first += 1
    if first >= len(lines):
        raise ValueError(f"{path}: empty log: no header row")
    return lines, first


def _csv_rows(path: Path, lines: list[str]) -> list[list[str]]:
    try:
        return list(csv.reader(lines))
    except csv.Error as err:
        raise ValueError(f"{path}: not valid CSV (row {err}): {err}") from None


def read_log_units(path: str | Path) -> dict[str, str]:
    """The units of the known columns of a log CSV's header, ``{column: unit}`` as written.

    :func:`read_log_csv` converts every column to the SI unit of ``SI_UNITS``; this tells a
    report which columns were converted (e.g. ``{"y": "mm", ...}``). Raises ``ValueError``
    as :func:`read_log_csv` does for a missing file or a bad header.
    """
    path = Path(path)
    lines, first = _read_lines(path)
    (header,) = _csv_rows(path, lines[first : first + 1])  # the header alone
    return {c: unit for c, (_, _, unit) in _parse_header(header, f"{path}: ").items()}


def read_log_csv(path: str | Path) -> Log:
    """Read and validate a log CSV (module docstring): a :class:`Log` in SI units.

    Columns in other accepted units (``ms``, ``mV``, ``mm``, ``kPa``, ``MPa``, ``bar``) are
    converted to SI (:func:`read_log_units` names them). Raises ``ValueError`` naming the
    file, column and row of the first defect.
    """
    path = Path(path)
    where = f"{path}: "
    lines, first = _read_lines(path)
    rows = _csv_rows(path, lines[first:])
    header = _parse_header(rows[0], where)
    values = {c: [] for c in header}
    for i, row in enumerate(rows[1:]):
        line = first + 2 + i
        if not row or all(cell.strip() == "" for cell in row):
            raise ValueError(f"{where}row {i + 1} (line {line}) is empty")
        for c, (j, factor, _) in header.items():
            if j >= len(row):
                raise ValueError(
                    f"{where}column {c!r}, row {i + 1} (line {line}): missing value "
                    f"(row has {len(row)} fields)"
                )
            cell = row[j].strip()
            try:
                v = float(cell)
            except ValueError:
                raise ValueError(
                    f"{where}column {c!r}, row {i + 1} (line {line}): {cell!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise ValueError(
                    f"{where}column {c!r}, row {i + 1} (line {line}): value {cell!r} is not "
                    "finite (NaN rows can not be fitted; cut the log or fill the gap)"
                )
            values[c].append(v * factor)
    cols = {c: np.asarray(v, dtype=np.float64) for c, v in values.items()}
    return validate_log(Log(**cols, source=str(path)))


def write_log_csv(path: str | Path, log: Log) -> Path:
    """Write ``log`` as CSV with an SI header (``t [s],u [V],y [m],p1 [Pa],p2 [Pa][,ps [Pa]]``).

    Values are written with 17 significant digits, so reading back gives the same floats.
    """
    validate_log(log)
    path = Path(path)
    cols = log.columns()
    names = list(cols)
    data = np.stack([cols[c] for c in names], axis=1)
    header = ",".join(f"{c} [{SI_UNITS[c]}]" for c in names)
    with open(path, "w", newline="") as f:
        f.write(header + "\n")
        for row in data:
            f.write(",".join(repr(float(v)) for v in row) + "\n")
    return path


__all__ = [
    "Log",
    "read_log_csv",
    "read_log_units",
    "write_log_csv",
    "validate_log",
    "COLUMNS",
    "SI_UNITS",
]
