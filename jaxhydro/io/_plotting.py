"""Public plotting of trajectories and sweeps (matplotlib, imported only when a plot is made).

- :func:`plot_trajectory`: one or several runs against time: position against the reference,
  hydraulic force against the desired force F_d and the task load, valve command, chamber
  pressures;
- :func:`plot_sweep`: the distribution of a sweep metric (histogram on log bins and empirical
  CDF), over the successful samples, for one sweep or several overlaid;
- the panel helpers the experiment scripts compose (``plot_position``, ``plot_force``,
  ``plot_position_error``, ``plot_voltage``, ``plot_pressures``, ``plot_series``) and
  :func:`save_figure` (atomic PNG write).

``import jaxhydro`` does not import matplotlib; the first plot does. Helpers take
*trajectory-like* objects: anything with the array attributes of :class:`jaxhydro.Trajectory`
they use, sampled at the control instants (SI units; plotted in readable units: mm or um,
kN, MPa).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_savefig


def _plt():
    import matplotlib.pyplot as plt

    return plt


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
    fig, axes = _plt().subplots(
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
        _plt().close(fig)
    return path


_PANELS = ("position", "force", "valve", "pressure")


def _runs(traj) -> dict[str, Any]:
    if isinstance(traj, Mapping):
        return dict(traj)
    return {"": traj}


def _axes_for(ax, n: int, *, height: float = 2.4, width: float = 9.0):
    """``(figure, [axes])`` for ``n`` panels: new, on a given Figure, or given axes."""
    plt = _plt()
    if ax is None:
        fig, axes = plt.subplots(
            n, 1, figsize=(width, height * n), sharex=True, squeeze=False, layout="constrained"
        )
        return fig, list(axes[:, 0])
    if hasattr(ax, "add_subplot") and hasattr(ax, "savefig"):  # a Figure
        fig = ax
        if len(fig.axes) >= n:
            return fig, list(fig.axes[:n])
        fig.clear()
        axes = fig.subplots(n, 1, sharex=True, squeeze=False)
        return fig, list(axes[:, 0])
    axes = list(np.ravel(np.asarray(ax, dtype=object))) if not hasattr(ax, "plot") else [ax]
    if len(axes) != n:
        raise ValueError(f"ax: {len(axes)} axes given for {n} panels")
    return axes[0].figure, axes


def plot_trajectory(
    traj,
    ax=None,
    *,
    panels: Sequence[str] = _PANELS,
    max_voltage: float | None = None,
    title: str | None = None,
):
    """Plot one run (a :class:`~jaxhydro.Trajectory`) or several (``{label: trajectory}``).

    Panels, top to bottom (``panels`` picks and orders them):

    - ``"position"``: piston position y and the reference y_d [mm];
    - ``"force"``: hydraulic force F = A1 p1 - A2 p2, desired force F_d (eq. 21) and the task
      load [kN];
    - ``"valve"``: valve command u [V], with the +-``max_voltage`` saturation when given;
    - ``"pressure"``: chamber pressures p1 (solid) and p2 (dashed) [MPa].

    ``ax``: ``None`` (a new figure), a matplotlib ``Figure`` (its axes are reused, or created),
    or a sequence of one ``Axes`` per panel. Returns the figure. An unbatched trajectory is
    expected (index a batched one first: ``jax.tree.map(lambda x: x[i], traj)``).
    """
    unknown = [p for p in panels if p not in _PANELS]
    if unknown or not panels:
        raise ValueError(f"panels: unknown {unknown}; choose from {_PANELS}")
    runs = _runs(traj)
    for name, tr in runs.items():
        if np.ndim(np.asarray(tr.t)) != 1:
            raise ValueError(
                f"traj{f'[{name!r}]' if name else ''}: expected one run (t of shape [T]), got "
                f"t of shape {np.shape(tr.t)}; index a batched trajectory first"
            )
    fig, axes = _axes_for(ax, len(panels))
    several = len(runs) > 1
    for panel, a in zip(panels, axes, strict=True):
        for i, (name, tr) in enumerate(runs.items()):
            t = np.asarray(tr.t)
            colour = f"C{i % 10}"
            suffix = f" ({name})" if several else ""
            if panel == "position":
                if i == 0:
                    a.plot(
                        t, np.asarray(tr.reference) * 1e3, "k--", lw=1.2, label="reference $y_d$"
                    )
                a.plot(t, np.asarray(tr.position) * 1e3, color=colour, lw=1.0, label=f"y{suffix}")
            elif panel == "force":
                a.plot(t, np.asarray(tr.force) * 1e-3, color=colour, lw=1.0, label=f"F{suffix}")
                a.plot(
                    t,
                    np.asarray(tr.force_desired) * 1e-3,
                    "--",
                    color=colour,
                    lw=1.0,
                    label=f"$F_d${suffix}",
                )
                load = getattr(tr, "load", None)
                if load is not None and i == 0 and np.any(np.asarray(load) != 0):
                    a.plot(t, np.asarray(load) * 1e-3, "k:", lw=1.2, label="task load")
            elif panel == "valve":
                a.plot(t, np.asarray(tr.u), color=colour, lw=1.0, label=name or "u")
            else:
                a.plot(t, np.asarray(tr.p_cap) / 1e6, "-", color=colour, lw=1.0, label=name or None)
                a.plot(t, np.asarray(tr.p_rod) / 1e6, "--", color=colour, lw=1.0)
        if panel == "valve" and max_voltage is not None:
            for sign in (1, -1):
                a.axhline(sign * max_voltage, color="r", ls=":", lw=1.0)
            a.plot([], [], "r:", label=f"saturation ±{max_voltage:g} V")
        if panel == "pressure":
            a.plot([], [], "k-", lw=1.0, label="$p_1$ (cap)")
            a.plot([], [], "k--", lw=1.0, label="$p_2$ (rod)")
        ylabel = {
            "position": "position [mm]",
            "force": "force [kN]",
            "valve": "valve command u [V]",
            "pressure": "pressure [MPa]",
        }[panel]
        finish_axes(a, ylabel=ylabel)
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    return fig


_METRIC_UNITS = {"_m": (1e-3, "mm"), "_N": (1.0, "N"), "_V": (1.0, "V"), "_s": (1.0, "s")}


def plot_sweep(
    result,
    ax=None,
    *,
    metric: str = "rms_position_error_m",
    nominal: float | None = None,
    title: str | None = None,
):
    """Distribution of ``metric`` over a sweep's successful samples: histogram and CDF.

    ``result``: a :class:`~jaxhydro.SweepResult` or ``{label: SweepResult}`` (overlaid).
    ``metric``: a field of :class:`~jaxhydro.loop.Metrics` or an extra metric of the sweep; lengths
    (``..._m``) are plotted in mm. Log-spaced bins and a log axis when the values are
    positive. ``nominal``: a reference value (e.g. the nominal plant's, SI units) drawn as a
    dashed line. ``ax``: ``None`` (a new figure), a ``Figure``, or two ``Axes`` (histogram,
    CDF). Failed samples are excluded (their count is in the legend). Returns the figure.
    """
    runs = dict(result) if isinstance(result, Mapping) else {"": result}
    scale, unit = next(
        ((s, u) for k, (s, u) in _METRIC_UNITS.items() if metric.endswith(k)), (1.0, "1")
    )
    fig, (hist, cdf) = _axes_for(ax, 2, height=2.8, width=7.0)
    values = {}
    for name, res in runs.items():
        if metric in getattr(res, "extra_metrics", {}):
            v = np.asarray(res.extra_metrics[metric])
        elif hasattr(res.metrics, metric):
            v = np.asarray(getattr(res.metrics, metric))
        else:
            raise ValueError(
                f"metric: unknown {metric!r} (not a field of Metrics nor an extra metric)"
            )
        ok = np.asarray(res.ok) & np.isfinite(v)
        values[name] = (v[ok] / scale, int((~ok).sum()))
    finite = np.concatenate([v for v, _ in values.values()]) if values else np.array([])
    positive = finite.size and np.all(finite > 0)
    if positive and finite.max() > finite.min():
        bins = np.geomspace(finite.min(), finite.max() * 1.0001, 40)
    else:
        bins = 20
    for i, (name, (v, failed)) in enumerate(values.items()):
        label = (name + ", " if name else "") + f"{v.size} ok, {failed} failed"
        if v.size:
            hist.hist(v, bins=bins, alpha=0.6, color=f"C{i % 10}", label=label)
            s = np.sort(v)
            cdf.plot(s, np.arange(1, s.size + 1) / s.size, color=f"C{i % 10}", lw=1.2)
    if positive:
        hist.set_xscale("log")
        cdf.set_xscale("log")
    if nominal is not None:
        for a in (hist, cdf):
            a.axvline(nominal / scale, color="k", ls="--", lw=1.0)
        hist.plot([], [], "k--", lw=1.0, label="nominal")
    xlabel = f"{metric} [{unit}]"
    finish_axes(hist, ylabel="samples", xlabel=xlabel)
    finish_axes(cdf, ylabel="fraction of samples", xlabel=xlabel, legend=False)
    if title:
        fig.suptitle(title)
    return fig


__all__ = ["plot_trajectory", "plot_sweep", "save_figure"]
