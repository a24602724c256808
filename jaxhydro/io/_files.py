"""File output shared by the library, the CLIs and the benchmarks: one place for atomic writes.

Every output is written to a temporary file in the target's directory and moved into place
with ``os.replace`` (atomic on POSIX), so an interrupted run never leaves a half-written file:
a reader sees the old file or the new one. Files are created with mode 0644 (readable by
everyone, as outputs meant to be shared; ``tempfile.mkstemp`` alone gives 0600).

:class:`OutputDir` makes a directory of outputs one run's: a run refuses to write into a
directory that holds another run's outputs unless told to overwrite, and writes the whole
set into a staging directory first, moved into place only when complete, so a killed run
never leaves new files beside old ones.

Input: :func:`read_json` and :func:`read_toml` parse a file with one ``ValueError`` per way
it can be wrong, starting with the path; :func:`config_number` and :func:`pick_table` are the
checks every TOML loader of the package shares.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

FILE_MODE = 0o644
RUN_MARKER = ".jaxhydro-run.json"


def atomic_write_bytes(path: str | Path, data: bytes, mode: int = FILE_MODE) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode())


def jsonable(x: Any) -> Any:
    """``x`` with NumPy scalars/arrays as Python values and non-finite floats as ``None``
    (JSON has no NaN or infinity)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def atomic_write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as strict JSON (indent 2, non-finite numbers as ``null``)."""
    atomic_write_text(path, json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n")


def atomic_write_csv(path: str | Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts; the union of their keys is the header) as CSV."""
    buf = io.StringIO()
    if rows:
        keys = list(rows[0])
        for r in rows[1:]:
            keys += [k for k in r if k not in keys]
        writer = csv.DictWriter(buf, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: jsonable(r.get(k)) for k in keys})
    atomic_write_text(path, buf.getvalue())


def atomic_savefig(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _read_parsed(path: str | Path, what: str, parse, decode_error, kind: str) -> Any:
    path = Path(path)
    try:
        return parse(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, expected a {what}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read {what}: {err}") from None
    except decode_error as err:
        raise ValueError(f"{path}: not valid {kind}: {err}") from None


def read_json(path: str | Path, what: str = "file") -> Any:
    """Parse a JSON file; ``ValueError`` starting with the path for a missing, unreadable or
    malformed file."""
    return _read_parsed(path, what, json.loads, json.JSONDecodeError, "JSON")


def read_toml(path: str | Path, what: str = "file") -> dict:
    """Parse a TOML file; ``ValueError`` starting with the path for a missing, unreadable or
    malformed file."""
    return _read_parsed(path, what, tomllib.loads, tomllib.TOMLDecodeError, "TOML")


def parse_toml(text: str, where: str) -> dict:
    """Parse TOML text; ``ValueError`` naming ``where`` when it is malformed."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{where}: not valid TOML: {err}") from None


def config_number(v: Any, where: str) -> float:
    """A TOML value that must be a number (not a bool), as a finite-range float."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{where}: must be a number, got {v!r}")
    try:
        return float(v)
    except OverflowError:  # an integer beyond the float range
        raise ValueError(f"{where}: must be finite, got {v!r}") from None


def pick_table(tables: dict, name: str | None, where: str, what: str) -> tuple[str, Any]:
    """``(name, tables[name])``; ``name=None`` picks the only table (error if several)."""
    if name is None:
        if len(tables) != 1:
            raise ValueError(f"{where}: holds {', '.join(tables)}; pick one with name=")
        name = next(iter(tables))
    if name not in tables:
        raise ValueError(f"{where}: no {what} {name!r}; it holds {', '.join(tables)}")
    return name, tables[name]


class OutputDir:
    """A directory of outputs owned by one run (module docstring).

    ``OutputDir(path, command, overwrite=False)`` checks at once (before any work) that the
    outputs can be written: ``path`` is not a file, its parent is writable, and it holds no
    other run's outputs unless ``overwrite``. Files are written into :attr:`staging` (same
    filesystem) and moved into ``path`` by :meth:`commit`, replacing the previous run's
    outputs as a set; :meth:`discard` (or an exception inside ``with``) removes the staging
    directory and leaves ``path`` as it was.
    """

    def __init__(self, path: str | Path, command: str = "", *, overwrite: bool = False):
        self.path = Path(path)
        self.command = command
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"--out: {self.path} exists and is not a directory")
        parent = self.path.parent if self.path.parent != Path("") else Path(".")
        existing = parent
        while not existing.exists():
            existing = existing.parent
        if not os.access(existing, os.W_OK | os.X_OK):
            raise ValueError(f"--out: {self.path}: {existing} is not writable")
        if self.path.is_dir() and any(self.path.iterdir()) and not overwrite:
            raise ValueError(
                f"--out: {self.path} already holds outputs (of another run); choose another "
                "directory or pass --overwrite to replace them"
            )
        parent.mkdir(parents=True, exist_ok=True)
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.staging.", dir=parent))
        os.chmod(self.staging, 0o755)

    def __enter__(self) -> OutputDir:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()

    def file(self, name: str) -> Path:
        """Where to write output ``name`` now (inside the staging directory)."""
        return self.staging / name

    def commit(self) -> Path:
        """Move the staged outputs into place, replacing the directory's previous content."""
        atomic_write_json(self.staging / RUN_MARKER, {"command": self.command})
        old = None
        if self.path.exists():
            old = self.path.with_name(f".{self.path.name}.old.{os.getpid()}")
            os.replace(self.path, old)
        os.replace(self.staging, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Drop the staged outputs (the directory keeps what it had)."""
        shutil.rmtree(self.staging, ignore_errors=True)


_HEADER_CELL = re.compile(r"^\s*([^\[\]]*?)\s*\[\s*([^\[\]]*?)\s*\]\s*$")


def read_samples_csv(
    path: str | Path, columns: tuple[tuple[str, str], ...], min_rows: int = 2
) -> tuple[np.ndarray, ...]:
    """Read a CSV whose header names ``columns`` (``(name, unit)`` pairs, e.g. ``t [s]``).

    The first column must be time, strictly increasing. Returns one float array per column.
    Raises ``ValueError`` naming the file, column and row (data rows counted from 1, the
    line number in parentheses) of a missing or extra column, a wrong or missing unit, a value
    that is not a finite number, a time that does not increase, or too few rows.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (FileNotFoundError, IsADirectoryError):
        raise ValueError(f"{path}: no such file") from None
    text = text.removeprefix("\ufeff")  # a byte-order mark, as spreadsheets write
    numbered = [
        (i + 1, r) for i, r in enumerate(csv.reader(text.splitlines())) if any(c.strip() for c in r)
    ]
    lines = [i for i, _ in numbered]
    rows = [r for _, r in numbered]
    wanted = ", ".join(f"'{n} [{u}]'" for n, u in columns)
    if not rows:
        raise ValueError(f"{path}: empty file; expected a header {wanted}")
    header = rows[0]
    found: dict[str, tuple[int, str]] = {}
    for i, cell in enumerate(header):
        m = _HEADER_CELL.match(cell)
        name, unit = (m.group(1), m.group(2)) if m else (cell.strip(), None)
        if name in found:
            raise ValueError(f"{path}: column {name!r} appears twice in the header")
        found[name] = (i, unit)
    index = []
    for name, unit in columns:
        if name not in found:
            raise ValueError(f"{path}: missing column '{name} [{unit}]' (header: {header})")
        i, got = found[name]
        if got is None:
            raise ValueError(f"{path}: column {name!r} has no unit; write '{name} [{unit}]'")
        if got != unit:
            raise ValueError(f"{path}: column '{name} [{got}]' has unit [{got}], expected [{unit}]")
        index.append(i)
    extra = [c for c in found if c not in dict(columns)]
    if extra:
        raise ValueError(f"{path}: unexpected column(s) {extra}; expected {wanted}")
    data = np.empty((len(rows) - 1, len(columns)))
    for r, row in enumerate(rows[1:]):
        where = f"{path}: row {r + 1} (line {lines[r + 1]})"
        if len(row) != len(header):
            raise ValueError(f"{where}: {len(row)} values for {len(header)} columns")
        for c, (i, (name, unit)) in enumerate(zip(index, columns, strict=True)):
            try:
                x = float(row[i])
            except ValueError:
                raise ValueError(
                    f"{where}, column '{name} [{unit}]': not a number: {row[i]!r}"
                ) from None
            if not math.isfinite(x):
                raise ValueError(f"{where}, column '{name} [{unit}]': not finite: {row[i]!r}")
            data[r, c] = x
        if r > 0 and not data[r, 0] > data[r - 1, 0]:
            name, unit = columns[0]
            raise ValueError(
                f"{where}, column '{name} [{unit}]': {float(data[r, 0])!r} does not increase "
                f"from the previous row's {float(data[r - 1, 0])!r} (time must increase strictly)"
            )
    if len(data) < min_rows:
        raise ValueError(f"{path}: needs at least {min_rows} data rows, got {len(data)}")
    return tuple(data[:, c] for c in range(len(columns)))
