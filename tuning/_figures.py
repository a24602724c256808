"""The plots of a tuning run's report: loss curve, validation error distribution, tracking."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes
from ._setup import RunResult, Setup


def write_plots(out_dir: Path, setup: Setup, run: RunResult, labels, traj_b, traj_a, method):
    """Write ``loss_curve.png``, ``validation_distribution.png`` and ``trajectories.png`` into
    ``out_dir``; returns their file names by key (``"loss_curve"``, ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}
    # 1. Loss curve.
    fig, ax = plt.subplots(figsize=(7, 4))
    train = run.history["train"]
    if train:
        x = [r["trajectories"] for r in train]
        ax.semilogy(
            x, [r["loss"] for r in train], lw=0.8, alpha=0.7, label=f"training minibatch ({method})"
        )
    val = [r for r in run.history["validation"] if r["loss"] is not None]
    ax.semilogy(
        [r["trajectories"] for r in val],
        [r["loss"] for r in val],
        "o-",
        label=f"validation ({setup.config.validation.val_duration_s:g} s, "
        f"first {val[-1].get('samples', setup.config.budget.samples_val) if val else 0} plants)",
    )
    ax.set_xlabel("simulated trajectories")
    ax.set_ylabel("robust loss (mean + lambda CVaR)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{setup.config.axis}: loss")
    files["loss_curve"] = _save_fig(fig, out_dir / "loss_curve.png")
    plt.close(fig)

    # 2. Validation error distribution.
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for res, name in ((run.before_result, "design-rule gains"), (run.after_result, "tuned gains")):
        v = np.asarray(res.metrics.rms_position_error_m)[res.ok] * 1e3
        v = np.maximum(v, 1e-6)
        bins = np.logspace(np.log10(max(v.min(), 1e-4)), np.log10(v.max() + 1e-9), 60)
        axes[0].hist(v, bins=bins, alpha=0.5, label=name)
        s = np.sort(v)
        axes[1].semilogx(s, np.arange(1, s.size + 1) / s.size, label=name)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("RMS position error [mm]")
    axes[0].set_ylabel("validation plants")
    axes[1].set_xlabel("RMS position error [mm]")
    axes[1].set_ylabel("CDF")
    axes[1].axhline(0.9, color="k", lw=0.5, ls="--")
    for a in axes:
        a.legend()
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        f"{setup.config.axis}: validation ({run.after['samples']} plants, "
        f"{setup.config.validation.val_duration_s:g} s)"
    )
    files["validation_distribution"] = _save_fig(fig, out_dir / "validation_distribution.png")
    plt.close(fig)

    # 3. Tracking trajectories, nominal and worst-case plants.
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    for row, label in enumerate(labels):
        for sim, name, style in ((traj_b, "design-rule", "-"), (traj_a, "tuned", "-")):
            t = np.asarray(sim.trajectory.t[row])
            e = np.asarray(sim.trajectory.position[row] - sim.trajectory.reference[row]) * 1e3
            u = np.asarray(sim.trajectory.u[row])
            axes[row, 0].plot(t, e, style, lw=0.7, label=name)
            axes[row, 1].plot(t, u, style, lw=0.5, label=name)
        axes[row, 0].set_ylabel(f"{label}\ny - y_d [mm]")
        axes[row, 1].set_ylabel("u [V]")
        axes[row, 0].set_yscale("symlog", linthresh=0.01)
        for a in axes[row]:
            a.grid(True, alpha=0.3)
            a.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.suptitle(f"{setup.config.axis}: tracking before vs after tuning")
    fig.tight_layout()
    files["trajectories"] = _save_fig(fig, out_dir / "trajectories.png")
    plt.close(fig)
    return files


def _save_fig(fig, path: Path) -> str:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())
    return path.name
