"""Plot helpers shared by the experiment scripts (non-interactive Agg backend).

Every helper takes *trajectory-like* objects: anything with the array attributes of
:class:`jaxhydro.Trajectory` that it uses (``t``, ``position``, ``reference``, ``force``,
``force_desired``, ``u``, ``p_cap``, ``p_rod``, ...), sampled at the control instants. Helpers
draw on a given matplotlib ``Axes`` and return it, so scripts compose them into figures and
write the figure with :func:`save_figure` (atomic: temp file in the same folder, then
``os.replace``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import matplotlib

from jaxhydro._io import atomic_savefig

matplotlib.use("Agg")  # headless: scripts and tests never open a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

_LENGTH_UNITS = ((1.0, "m"), (1e-3, "mm"), (1e-6, "µm"), (1e-9, "nm"))


def length_unit(*arrays) -> tuple[float, str]:
    """A readable unit for lengths of this magnitude: ``(metres per unit, unit name)``.

    Picks the largest unit in which the largest finite ``|value|`` is at least 1.
    """
    peak = max((_finite_peak(a) for a in arrays), default=0.0)
    for scale, unit in _LENGTH_UNITS:
        if peak >= scale:
            return scale, unit
    return _LENGTH_UNITS[-1]


def _finite_peak(a) -> float:
    a = np.abs(np.asarray(a, dtype=float))
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else 0.0


def _window(traj, t_window):
    t = np.asarray(traj.t)
    if t_window is None:
        return np.ones(t.shape, bool)
    lo, hi = t_window
    return (t >= lo) & (t <= hi)


def new_figure(rows: int = 1, *, height: float = 2.6, width: float = 10.0, sharex: bool = True):
    """A figure with ``rows`` stacked axes (always returned as a 1-d array of axes)."""
    # Constrained layout keeps the legends placed beside the axes inside the figure.
    fig, axes = plt.subplots(
        rows, 1, figsize=(width, height * rows), sharex=sharex, squeeze=False, layout="constrained"
    )
    return fig, axes[:, 0]


def finish_axes(ax, *, ylabel: str, xlabel: str | None = None, legend: bool = True):
    """Grid, labels and (when there are labelled lines) a legend.

    The legend goes beside the axes, right of the plot, so it never hides a curve.
    """
    ax.grid(True, alpha=0.3)
    ax.set_ylabel(ylabel)
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", borderaxespad=0)
    return ax


def plot_position(ax, traj, *, label: str = "y", t_window=None):
    """Piston position y and reference y_d [m] against time [s]."""
    sel = _window(traj, t_window)
    t = np.asarray(traj.t)[sel]
    ax.plot(t, np.asarray(traj.reference)[sel], "k--", lw=1.2, label="reference $y_d$")
    ax.plot(t, np.asarray(traj.position)[sel], lw=1.0, label=label)
    return finish_axes(ax, ylabel="position [m]")


def plot_position_error(
    ax, trajs: Mapping[str, object], *, t_window=None, unit: tuple[float, str] | None = None
):
    """Position error y - y_d of several runs, overlaid, in a common readable unit."""
    errors = {}
    for name, traj in trajs.items():
        sel = _window(traj, t_window)
        errors[name] = (
            np.asarray(traj.t)[sel],
            (np.asarray(traj.position) - np.asarray(traj.reference))[sel],
        )
    scale, name_unit = unit or length_unit(*(e for _, e in errors.values()))
    for name, (t, e) in errors.items():
        ax.plot(t, e / scale, lw=1.0, label=name)
    return finish_axes(ax, ylabel=f"error $y - y_d$ [{name_unit}]")


def plot_force(ax, traj, *, t_window=None):
    """Hydraulic force F = A1 p1 - A2 p2 and desired force F_d (eq. 21) [kN]."""
    sel = _window(traj, t_window)
    t = np.asarray(traj.t)[sel]
    ax.plot(t, np.asarray(traj.force_desired)[sel] / 1e3, "k--", lw=1.2, label="desired $F_d$")
    ax.plot(t, np.asarray(traj.force)[sel] / 1e3, lw=1.0, label="actual $F$")
    return finish_axes(ax, ylabel="force [kN]")


def plot_force_error(ax, trajs: Mapping[str, object], *, t_window=None):
    """Force tracking error F - F_d [N] of several runs, overlaid."""
    for name, traj in trajs.items():
        sel = _window(traj, t_window)
        err = np.asarray(traj.force) - np.asarray(traj.force_desired)
        ax.plot(np.asarray(traj.t)[sel], err[sel], lw=1.0, label=name)
    return finish_axes(ax, ylabel="force error $F - F_d$ [N]")


def plot_voltage(
    ax, trajs: Mapping[str, object], *, max_voltage: float | None = None, t_window=None
):
    """Valve command u [V] of several runs; the +-max_voltage limits when u comes close."""
    peak = 0.0
    for name, traj in trajs.items():
        sel = _window(traj, t_window)
        u = np.asarray(traj.u)[sel]
        peak = max(peak, _finite_peak(u))
        ax.plot(np.asarray(traj.t)[sel], u, lw=1.0, label=name)
    if max_voltage is not None and peak >= 0.5 * max_voltage:
        for sign in (1, -1):
            ax.axhline(sign * max_voltage, color="r", ls=":", lw=1.0)
        ax.plot([], [], "r:", label=f"saturation ±{max_voltage:g} V")
    return finish_axes(ax, ylabel="valve command u [V]")


def plot_pressures(ax, trajs: Mapping[str, object], *, t_window=None, label_runs: bool = True):
    """Chamber pressures [MPa]: p1 (cap side) solid, p2 (rod side) dashed, one colour a run.

    Colours follow the run order (``C0``, ``C1``, ...), as in the other overlay helpers, so
    with ``label_runs=False`` the legend of a neighbouring panel identifies the runs.
    """
    for i, (name, traj) in enumerate(trajs.items()):
        sel = _window(traj, t_window)
        t, colour = np.asarray(traj.t)[sel], f"C{i % 10}"
        label = name if label_runs else None
        ax.plot(t, np.asarray(traj.p_cap)[sel] / 1e6, "-", color=colour, lw=1.0, label=label)
        ax.plot(t, np.asarray(traj.p_rod)[sel] / 1e6, "--", color=colour, lw=1.0)
    ax.plot([], [], "k-", lw=1.0, label="$p_1$ (cap)")
    ax.plot([], [], "k--", lw=1.0, label="$p_2$ (rod)")
    return finish_axes(ax, ylabel="pressure [MPa]")


def plot_series(
    ax,
    trajs: Mapping[str, object],
    value: Callable[[object], np.ndarray],
    *,
    ylabel: str,
    t_window=None,
    style: str = "-",
):
    """Any derived quantity ``value(traj)`` of several runs against time."""
    for name, traj in trajs.items():
        sel = _window(traj, t_window)
        ax.plot(np.asarray(traj.t)[sel], np.asarray(value(traj))[sel], style, lw=1.0, label=name)
    return finish_axes(ax, ylabel=ylabel)


def save_figure(fig, path: str | Path, *, title: str | None = None, dpi: int = 120) -> Path:
    """Label the time axis, write ``fig`` as PNG atomically and close it."""
    path = Path(path)
    axes = fig.get_axes()
    if axes and not axes[-1].get_xlabel():
        axes[-1].set_xlabel("time [s]")
    for ax in axes[:-1]:  # axes with their own time range (sharex=False) need their own label
        if not ax.get_xlabel() and not ax.get_shared_x_axes().joined(ax, axes[-1]):
            ax.set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    try:
        atomic_savefig(fig, path, dpi=dpi)
    finally:
        plt.close(fig)
    return path
