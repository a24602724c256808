"""Figures of ``python -m experiments.arm``: the links along the run (a strobe plot and, on the
dig cycle, an animation), and the pistons, errors, commands, pressures, joint angles and tip
forces against time."""

from __future__ import annotations

import jax
import numpy as np

from jaxhydro import arm

FRAMES = 80  # animation frames over the run
FPS = 8  # animation frames per second (about 0.4x real time for the 16 s dig cycle)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _points(plant, result) -> np.ndarray:
    """Joint positions (A1, B3, C4, tip) at every sample, [n, 4, 2] [m]."""
    g = plant.arm.geometry
    return np.asarray(jax.vmap(lambda q: arm.joint_positions(q, g))(result.trajectory.q))


def path_tips(path, t) -> np.ndarray:
    """The path's bucket-tip positions (x, y) at the times ``t`` [s], [n, 2] [m]."""
    return np.asarray(jax.vmap(lambda s: path(s)[0][:2])(t))


def _phase_of(path, t: np.ndarray) -> np.ndarray:
    """Index of the dig-cycle phase at each time (0 before the first, last after it)."""
    times = np.asarray(path.times)
    return np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)


def _ground(ax, points, ground):
    lo, hi = points[..., 0].min() - 0.3, points[..., 0].max() + 0.3
    ax.fill_between(
        [lo, hi], [ground, ground], [ground - 0.6, ground - 0.6], color="tan", alpha=0.4, lw=0
    )
    ax.axhline(ground, color="saddlebrown", lw=1)


def strobe(ax, plant, path, result, name, ground=None):
    """The links at 12 evenly spaced instants (colour by phase on the dig cycle) and the tip."""
    plt = _pyplot()
    points = _points(plant, result)
    t = np.asarray(result.trajectory.t)
    if ground is not None:
        _ground(ax, points, ground)
    n = points.shape[0]
    picks = np.linspace(0, n - 1, 12).astype(int)
    if path is not None:
        phases = _phase_of(path, t[picks])
        labels = path.labels
        cmap = plt.cm.tab10
        for i, k in zip(picks, phases, strict=True):
            ax.plot(points[i, :, 0], points[i, :, 1], "-o", color=cmap(k), lw=2, ms=3)
        for k, label in enumerate(labels):
            ax.plot([], [], color=cmap(k), lw=2, label=label)
        want = path_tips(path, result.trajectory.t)
        ax.plot(want[:, 0], want[:, 1], color="gray", lw=3, alpha=0.4, label="tip path")
    else:
        for k, i in enumerate(picks):
            ax.plot(
                points[i, :, 0], points[i, :, 1], "-o", color=plt.cm.viridis(k / 11), lw=2, ms=3
            )
    ax.plot(points[:, 3, 0], points[:, 3, 1], "k:", lw=1, label="bucket tip")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"mini arm, {name}: links at 12 instants")
    ax.legend(fontsize=7, loc="upper right")


def figures(outdir, results: dict, task: str, surface: float = 0.0) -> None:
    """``strobe.png`` and ``trajectories.png`` of the runs ``{name: (plant, path, result)}``
    (on the dig cycle the soil surface at height ``surface`` [m])."""
    plt = _pyplot()
    names = list(results)
    strobe_names = names[1:] if task == "dig_cycle" and len(names) > 1 else names[:1]
    fig, axes = plt.subplots(
        1, len(strobe_names), figsize=(7 * len(strobe_names), 5.5), squeeze=False
    )
    for ax, name in zip(axes[0], strobe_names, strict=True):
        plant, path, r = results[name]
        strobe(ax, plant, path, r, name, surface if task == "dig_cycle" else None)
    fig.savefig(outdir.file("strobe.png"), dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(6, 1, figsize=(9, 15), sharex=True)
    styles = ["-", "--", "-.", ":"]
    for j, name in enumerate(names):
        _, path, res = results[name]
        tr, style = res.trajectory, styles[j % len(styles)]
        t = np.asarray(tr.t)
        for i, axis in enumerate(arm.AXES):
            y = np.asarray(tr.position[:, i])
            e = y - np.asarray(tr.reference[:, i])
            c = f"C{i}"
            axes[0].plot(t, y * 1e3, style, color=c, label=f"{axis}, {name}")
            axes[1].plot(t, e * 1e3, style, color=c, label=f"{axis}, {name}")
            axes[2].plot(t, np.asarray(tr.u[:, i]), style, color=c)
            axes[4].plot(
                t, np.degrees(np.asarray(tr.q[:, i])), style, color=c, label=f"{axis}, {name}"
            )
        axes[3].plot(t, np.asarray(tr.p_supply) / 1e6, style, color="k", label=f"supply, {name}")
        f = np.asarray(tr.tip_force)
        axes[5].plot(t, f[:, 0] / 1e3, style, color="C3", label=f"F_x, {name}")
        axes[5].plot(t, f[:, 1] / 1e3, style, color="C4", label=f"F_y, {name}")
    _, _, last = results[names[-1]]
    tr = last.trajectory
    t = np.asarray(tr.t)
    for i in range(3):
        axes[0].plot(t, np.asarray(tr.reference[:, i]) * 1e3, ":", color="gray")
        axes[3].plot(t, np.asarray(tr.p_cap[:, i]) / 1e6, color=f"C{i}", lw=0.8)
        axes[3].plot(t, np.asarray(tr.p_rod[:, i]) / 1e6, color=f"C{i}", lw=0.8, alpha=0.5)
    labels = (
        "piston [mm]",
        "error [mm]",
        "valve command [V]",
        f"pressure [MPa]\n(chambers: {names[-1]})",
        "joint angle [deg]",
        "tip force [kN]",
    )
    for ax, label in zip(axes, labels, strict=True):
        ax.set_ylabel(label)
    axes[-1].set_xlabel("t [s]")
    for k in (0, 3, 4, 5):
        axes[k].legend(fontsize=6, ncol=2)
    fig.savefig(outdir.file("trajectories.png"), dpi=100, bbox_inches="tight")
    plt.close(fig)


def animation(outdir, results: dict, name: str, ground: float) -> None:
    """``dig_cycle.gif``: the arm along the run ``name``, its tip trace, the path and the
    ground; the tip force as an arrow (1 kN = 0.1 m)."""
    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    plant, path, r = results[name]
    points = _points(plant, r)
    tr = r.trajectory
    t = np.asarray(tr.t)
    force = np.asarray(tr.tip_force)
    want = path_tips(path, tr.t)
    picks = np.linspace(0, len(t) - 1, FRAMES).astype(int)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    _ground(ax, points, ground)
    ax.plot(want[:, 0], want[:, 1], color="gray", lw=3, alpha=0.4, label="tip path")
    (links,) = ax.plot([], [], "-o", color="C0", lw=3, ms=4)
    (trace,) = ax.plot([], [], "k:", lw=1, label="bucket tip")
    arrow = ax.quiver(
        [0.0], [0.0], [0.0], [0.0], angles="xy", scale_units="xy", scale=1, color="C3", width=0.006
    )
    text = ax.text(0.02, 0.95, "", transform=ax.transAxes, fontsize=9, va="top")
    ax.set_xlim(points[..., 0].min() - 0.4, points[..., 0].max() + 0.4)
    ax.set_ylim(min(points[..., 1].min(), ground) - 0.5, points[..., 1].max() + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"mini arm, dig cycle in {name}")
    ax.legend(fontsize=7, loc="upper right")
    labels = path.labels

    def draw(k):
        i = picks[k]
        links.set_data(points[i, :, 0], points[i, :, 1])
        trace.set_data(points[: i + 1, 3, 0], points[: i + 1, 3, 1])
        arrow.set_offsets(points[i, 3])
        arrow.set_UVC(force[i, 0] * 1e-4, force[i, 1] * 1e-4)
        phase = labels[_phase_of(path, t[i : i + 1])[0]]
        text.set_text(f"t = {t[i]:5.2f} s  {phase}\ntip force {np.hypot(*force[i]) / 1e3:.2f} kN")
        return links, trace, arrow, text

    anim = FuncAnimation(fig, draw, frames=len(picks), blit=False)
    anim.save(str(outdir.file("dig_cycle.gif")), writer=PillowWriter(fps=FPS))
    plt.close(fig)
