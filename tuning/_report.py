"""Outputs of a tuning run: gains.json, validation.json, history, plots and report.md."""

from __future__ import annotations

import dataclasses
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._io import (
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
    staged_outputs,
)
from ._run import RunResult, Setup, cached


def uncertainty_box(uncertainty: jh.UncertaintyModel) -> jh.control.SlidingConditionBox:
    """The eq. 19 box (true/nominal ratios) spanned by an uncertainty model.

    The true C_gain is ``valve_flow_gain * bulk_modulus`` (eq. 8), so its ratio spans the
    product of the two relative ranges; quantities not in the model stay at ratio 1.
    """

    def ratio(name):
        if name in uncertainty.names and uncertainty[name].mode == "relative":
            return uncertainty[name].lo, uncertainty[name].hi
        return 1.0, 1.0

    vg, bm, lk = ratio("valve_flow_gain"), ratio("bulk_modulus"), ratio("leakage")
    return jh.control.SlidingConditionBox(
        c_gain_min=vg[0] * bm[0],
        c_gain_max=vg[1] * bm[1],
        bulk_modulus_min=bm[0],
        bulk_modulus_max=bm[1],
        leakage_min=lk[0],
        leakage_max=lk[1],
    )


def limits_check(before: dict, after: dict, config) -> dict:
    """Improvement of the CVaR90 position error and the stated saturation/chattering limits."""
    cvar_b = before["rms_position_error_m"]["cvar90"]
    cvar_a = after["rms_position_error_m"]["cvar90"]
    sat_b = before["saturation_fraction"]["mean"]
    sat_a = after["saturation_fraction"]["mean"]
    tv_b = before["control_total_variation_V"]["p95"]
    tv_a = after["control_total_variation_V"]["p95"]
    sat_limit = sat_b + config.saturation_limit_increase
    tv_limit = tv_b * config.chattering_limit_ratio
    return {
        "cvar90_rms_position_improvement": cvar_b / cvar_a if cvar_a else None,
        "saturation_mean_before": sat_b,
        "saturation_mean_after": sat_a,
        "saturation_limit": sat_limit,
        "saturation_ok": bool(sat_a <= sat_limit),
        "control_tv_p95_before_V": tv_b,
        "control_tv_p95_after_V": tv_a,
        "control_tv_limit_V": tv_limit,
        "chattering_ok": bool(tv_a <= tv_limit),
        "failed_before": before["failed"]["count"],
        "failed_after": after["failed"]["count"],
    }


EXIT_NOT_IMPROVED = 3  # CLI exit code: the tuned gains are worse than the design gains


def worst_case_check(setup: Setup, theta_before, theta_after) -> dict:
    """Worst-case search (:func:`jaxhydro.worst_case`) for the design and the tuned gains.

    The same random starts of the uncertainty box for both, ``check_worst_case_steps``
    ascent steps of the RMS position error over the training horizon (every per-sample run
    through :func:`tuning._objective.simulate_one`). With a task distribution, start ``i``
    runs the task of validation scenario ``i`` (held-out tasks).
    """
    from jaxhydro.batch._worst_case import worst_case

    from ._objective import simulate_one

    config = setup.config
    if not config.check_worst_case_starts:
        return {"searched": False}
    out = {
        "searched": True,
        "starts": config.check_worst_case_starts,
        "steps": config.check_worst_case_steps,
        "horizon_s": config.train_duration_s,
    }
    task = None
    if setup.val.task is not None:
        n = min(config.check_worst_case_starts, setup.val.size)
        which = np.arange(config.check_worst_case_starts) % n
        task = setup.val.take(which).task
        out["tasks"] = "held-out validation tasks"
    for label, theta in (("before", theta_before), ("after", theta_after)):
        res = worst_case(
            setup.param.gains(theta),
            setup.nominal,
            setup.uncertainty,
            setup.model,
            options=setup.objective.options,
            key=jax.random.key(config.seed + 77),
            starts=config.check_worst_case_starts,
            steps=config.check_worst_case_steps,
            simulate_fn=simulate_one,
            dtype=setup.dtype,
            task=task,
        )
        out[label] = {
            "worst_rms_position_error_m": res.worst,
            "invalid_found": res.invalid_found,
            "evaluations": res.evaluations,
            "worst_plant": res.parameters(0),
        }
    return out


def verdict(before: dict, after: dict, limits: dict, worst: dict) -> dict:
    """``{"improved": bool, "reasons": [...], "improvements": {...}}`` (never silently worse)."""
    reasons = []
    pb, pa = before["rms_position_error_m"], after["rms_position_error_m"]
    if pb["cvar90"] is None or pa["cvar90"] is None:
        reasons.append("no valid validation sample")
    else:
        if pa["cvar90"] > pb["cvar90"]:
            reasons.append(
                f"validation CVaR90 of the RMS position error got worse: "
                f"{pb['cvar90'] * 1e3:.4g} -> {pa['cvar90'] * 1e3:.4g} mm"
            )
        if pa["max"] > pb["max"]:
            reasons.append(
                f"validation max RMS position error got worse: {pb['max'] * 1e3:.4g} -> "
                f"{pa['max'] * 1e3:.4g} mm"
            )
        if pa["max"] > 5.0 * pa["cvar90"]:
            reasons.append(
                f"a validation plant looks like a limit cycle: max {pa['max'] * 1e3:.4g} mm > "
                f"5 x CVaR90 ({pa['cvar90'] * 1e3:.4g} mm)"
            )
    if after["failed"]["count"] > before["failed"]["count"]:
        reasons.append(
            f"more invalid validation runs: {before['failed']['count']} -> "
            f"{after['failed']['count']} ({after['failed']['reasons']})"
        )
    if worst.get("searched"):
        wb, wa = worst["before"], worst["after"]
        if wa["worst_rms_position_error_m"] > wb["worst_rms_position_error_m"]:
            reasons.append(
                "worst-case search error got worse: "
                f"{wb['worst_rms_position_error_m'] * 1e3:.4g} -> "
                f"{wa['worst_rms_position_error_m'] * 1e3:.4g} mm"
            )
        if wa["invalid_found"] > wb["invalid_found"]:
            reasons.append(
                f"the worst-case search found more invalid plants: {wb['invalid_found']} -> "
                f"{wa['invalid_found']}"
            )
    improvements = {}
    for stat in ("cvar90", "p95", "mean", "max"):
        if pb.get(stat) and pa.get(stat):
            improvements[f"rms_position_{stat}"] = pb[stat] / pa[stat]
    if worst.get("searched") and worst["after"]["worst_rms_position_error_m"] > 0:
        improvements["worst_case_search"] = (
            worst["before"]["worst_rms_position_error_m"]
            / worst["after"]["worst_rms_position_error_m"]
        )
    warnings = []
    if not limits["saturation_ok"]:
        warnings.append("mean saturated share above its limit")
    if not limits["chattering_ok"]:
        warnings.append("p95 control total variation above its limit")
    return {
        "improved": not reasons,
        "reasons": reasons,
        "warnings": warnings,
        "improvements": improvements,
    }


def _report_scenarios(setup: Setup, result_before, result_after):
    """Nominal plant, worst validation plant before and after, then eq. 19 sample plants."""
    rms_b = np.where(result_before.ok, result_before.metrics.rms_position_error_m, -np.inf)
    rms_a = np.where(result_after.ok, result_after.metrics.rms_position_error_m, -np.inf)
    worst_b, worst_a = int(np.argmax(rms_b)), int(np.argmax(rms_a))
    n_sl = min(setup.config.report_sliding_samples, setup.val.size)
    index = np.array([worst_b, worst_a, *range(n_sl)])
    nominal = jh.batch.nominal_scenario(setup.nominal, 1)
    nominal = jax.tree.map(
        lambda x: x.astype(setup.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        (nominal.plant, nominal.initial_pressures),
    )
    picked = setup.val.take(index)
    plant = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal[0], picked.plant)
    p0 = tuple(
        jnp.concatenate([a, b]) for a, b in zip(nominal[1], picked.initial_pressures, strict=False)
    )
    keys = jnp.concatenate([jax.random.split(jax.random.key(0), 1), picked.noise_key])
    task = None
    if picked.task is not None:  # the nominal plant runs the first picked plant's task
        task = jax.tree.map(lambda t: jnp.concatenate([t[:1], t]), picked.task)
    scen = jh.Scenarios(plant, p0, keys, setup.val.nominal, task)
    labels = ["nominal", f"worst before (#{worst_b})", f"worst after (#{worst_a})"]
    return scen, labels, index


def simulate_report_trajectories(setup: Setup, theta_before, theta_after, res_b, res_a):
    scen, labels, index = _report_scenarios(setup, res_b, res_a)

    def build():
        return jax.jit(
            lambda s, g: jh.batch.simulate_scenarios(
                s, g, setup.model, options=setup.val_options, save_trajectory=True
            )
        )

    fn = cached(setup, "report_trajectories", build)
    traj_b = fn(scen, setup.param.gains(theta_before))
    traj_a = fn(scen, setup.param.gains(theta_after))
    return scen, labels, index, traj_b, traj_a


def sliding_condition_table(setup: Setup, gains: jh.Gains, sim, box) -> dict:
    """eq. 19 along each simulated trajectory (nominal + sliding samples)."""
    n = int(np.shape(sim.status)[0])
    rows = []
    for i in [0, *range(3, n)]:
        if int(sim.status[i]) != 0:
            continue
        traj = jax.tree.map(lambda x, i=i: np.asarray(x[i], np.float64), sim.trajectory)
        model = jax.tree.map(lambda x: np.asarray(x, np.float64), setup.model)
        rows.append(
            jh.control.check_sliding_condition(jax.tree.map(float, gains), traj, model, box)
        )
    if not rows:
        return {"trajectories": 0}
    return {
        "trajectories": len(rows),
        "K": rows[0]["K"],
        "K_required_max": max(r["K_required_max"] for r in rows),
        "satisfied_fraction_mean": float(np.mean([r["satisfied_fraction"] for r in rows])),
        "satisfied_fraction_min": float(np.min([r["satisfied_fraction"] for r in rows])),
        "satisfied_all": bool(all(r["satisfied"] for r in rows)),
        "satisfied_trajectories": int(sum(r["satisfied"] for r in rows)),
    }


def _plots(out_dir: Path, setup: Setup, run: RunResult, labels, traj_b, traj_a, method):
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
        label=f"validation ({setup.config.val_duration_s:g} s, "
        f"first {val[-1].get('samples', setup.config.samples_val) if val else 0} plants)",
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
        f"{setup.config.val_duration_s:g} s)"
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


def _fmt(x, scale=1.0, digits=4):
    if x is None:
        return "n/a"
    return f"{x * scale:.{digits}g}"


def write_outputs(
    out_dir: str | Path, setup: Setup, run: RunResult, *, method: str, command: str
) -> dict:
    """Write every output file of a finished run, committed as one set
    (:func:`tuning._io.staged_outputs`); returns the validation.json content."""
    with staged_outputs(out_dir) as stage:
        return _write_outputs(stage, setup, run, method=method, command=command)


def _write_outputs(out_dir: Path, setup: Setup, run: RunResult, *, method: str, command: str):
    config = setup.config
    t_outputs = time.perf_counter()
    theta0 = setup.param.init(setup.dtype)
    gains_before = setup.param.gains_dict(theta0)
    gains_after = setup.param.gains_dict(run.theta)
    jh.control.gains_from_dict(gains_after)  # what the sweep CLI's --gains will do
    atomic_write_json(out_dir / "gains.json", gains_after)

    limits = limits_check(run.before, run.after, config)
    scen, labels, index, traj_b, traj_a = simulate_report_trajectories(
        setup, theta0, run.theta, run.before_result, run.after_result
    )
    boxes = {
        "design box": jh.control.SlidingConditionBox(),
        "uncertainty set": uncertainty_box(setup.uncertainty),
    }
    sliding = {
        name: {
            "box": {f.name: getattr(box, f.name) for f in dataclasses.fields(box)},
            "before": sliding_condition_table(setup, setup.param.gains(theta0), traj_b, box),
            "after": sliding_condition_table(setup, setup.param.gains(run.theta), traj_a, box),
        }
        for name, box in boxes.items()
    }
    t_worst = time.perf_counter()
    worst = worst_case_check(setup, theta0, run.theta)
    t_worst = time.perf_counter() - t_worst
    judged = verdict(run.before, run.after, limits, worst)
    cycles = limit_cycle_plants(setup, run.after_result, run.after)
    validation = {
        "improved": judged["improved"],
        "reasons": judged["reasons"],
        "warnings": judged["warnings"],
        "improvements": judged["improvements"],
        "worst_case": worst,
        "trajectories": run.after.get("trajectories"),
        "axis": config.axis,
        "method": method,
        "samples": config.samples_val,
        "seed": config.seed + config.val_seed_offset,
        "duration_s": config.val_duration_s,
        "dtype": config.dtype,
        "before": run.before,
        "after": run.after,
        "limits": limits,
        "sliding_condition": sliding,
        "limit_cycle_plants": cycles,
        # Where the time went [s]: the optimiser (training, monitor, adversarial searches),
        # the validation sweeps, the worst-case check, and the report's checks in all
        # (trajectories, eq. 19, the worst-case check; the plots after it are not counted).
        "wall_s": {
            "optimiser": run.wall_s - run.history.get("validation_wall_s", 0.0),
            "validation": run.history.get("validation_wall_s", 0.0),
            "worst_case_check": t_worst,
            "report_checks": time.perf_counter() - t_outputs,
        },
    }
    atomic_write_json(out_dir / "validation.json", validation)
    atomic_write_json(out_dir / "history.json", run.history)
    atomic_write_csv(out_dir / "history.csv", run.history["train"])
    atomic_write_csv(out_dir / "validation_history.csv", run.history["validation"])
    atomic_write_json(out_dir / "config.json", config.to_dict())
    files = _plots(out_dir, setup, run, labels, traj_b, traj_a, method)
    _write_markdown(
        out_dir,
        setup,
        run,
        validation,
        gains_before,
        gains_after,
        files,
        method,
        command,
        labels,
    )
    return validation


def _write_markdown(out_dir, setup, run, validation, g0, g1, files, method, command, labels):
    config = setup.config
    b, a, lim = run.before, run.after, validation["limits"]
    budget = (
        config.train_trajectories
        if method == "adam"
        else (run.history["train"][-1]["trajectories"] if run.history["train"] else 0)
    )
    batch = config.batch if method == "adam" else config.cmaes_batch
    lines = [
        f"# Robust gain tuning: {config.axis} axis ({method})",
        "",
        f"Command: `{command}`",
        "",
        f"- {method}: {config.steps if method == 'adam' else len(run.history['train'])} "
        f"{'steps' if method == 'adam' else 'generations'}, {budget} simulated training "
        f"trajectories of {config.train_duration_s:g} s (batch {batch}, "
        f"pool of {config.samples_train} plants, seed {config.seed}), {config.dtype}.",
        f"- Validation: {config.samples_val} held-out plants (seed "
        f"{config.seed + config.val_seed_offset}), the full {config.val_duration_s:g} s task, "
        "the same samples before and after; the learning curve on the first "
        f"{config.val_curve_samples or config.samples_val} of them "
        + (
            f"after steps {', '.join(str(k) for k in config.val_steps if k < config.steps)}."
            if config.val_steps and method == "adam"
            else f"every {config.val_every} steps."
        ),
        _monitor_line(run, config),
        f"- Wall time of the run: {run.wall_s:.0f} s on {platform.machine()} "
        f"({jax.devices()[0].platform}); update step traced {run.trace_count} time(s).",
        "",
        "## Validation before vs after",
        "",
        "| metric | design-rule gains | tuned gains | ratio |",
        "|---|---|---|---|",
    ]

    def row(name, key, stat, scale=1.0, unit=""):
        vb, va = b[key][stat], a[key][stat]
        ratio = f"{vb / va:.2f}x" if (vb and va) else "n/a"
        lines.append(f"| {name} {unit} | {_fmt(vb, scale)} | {_fmt(va, scale)} | {ratio} |")

    row("RMS position error CVaR90", "rms_position_error_m", "cvar90", 1e3, "[mm]")
    row("RMS position error p95", "rms_position_error_m", "p95", 1e3, "[mm]")
    row("RMS position error p50", "rms_position_error_m", "p50", 1e3, "[mm]")
    row("RMS position error mean", "rms_position_error_m", "mean", 1e3, "[mm]")
    row("RMS position error max", "rms_position_error_m", "max", 1e3, "[mm]")
    row("RMS force error p95", "rms_force_error_N", "p95", 1.0, "[N]")
    row("saturated share mean", "saturation_fraction", "mean")
    row("control total variation p95", "control_total_variation_V", "p95", 1.0, "[V]")
    lines += [
        f"| robust loss (validation) | {_fmt(b['loss']['loss'])} | {_fmt(a['loss']['loss'])} | "
        f"{b['loss']['loss'] / a['loss']['loss']:.2f}x |",
        f"| failed samples | {b['failed']['count']} | {a['failed']['count']} | |",
        "",
        "CVaR90 of the RMS position error improves "
        f"**{_fmt(lim['cvar90_rms_position_improvement'], 1, 3)}x**.",
        f"Limits: mean saturated share {_fmt(lim['saturation_mean_after'])} <= "
        f"{_fmt(lim['saturation_limit'])} (before + {config.saturation_limit_increase:g}): "
        f"**{'ok' if lim['saturation_ok'] else 'EXCEEDED'}**; p95 control total variation "
        f"{_fmt(lim['control_tv_p95_after_V'])} V <= {_fmt(lim['control_tv_limit_V'])} V "
        f"({config.chattering_limit_ratio:g}x before): "
        f"**{'ok' if lim['chattering_ok'] else 'EXCEEDED'}**.",
        "",
        "## Gains",
        "",
        "| gain | design rule | tuned | ratio | trainable |",
        "|---|---|---|---|---|",
    ]
    for k in jh.control.GAIN_NAMES:
        lines.append(
            f"| {k} | {g0[k]:.5g} | {g1[k]:.5g} | {g1[k] / g0[k]:.3f} | "
            f"{'yes' if k in setup.param.trainable else 'no'} |"
        )
    lines += [
        "",
        "## Sliding condition (eq. 19) on simulated trajectories",
        "",
        f"K against the eq. 19 bound evaluated along simulated {config.val_duration_s:g} s "
        "trajectories (the nominal "
        f"plant and {config.report_sliding_samples} validation plants), for the box the design "
        "rules use and for the box spanned by the uncertainty set (true C_gain = valve factor x "
        "bulk modulus).",
        "",
        "| box | gains | K | max required K | share of samples satisfied (mean / min) | "
        "trajectories fully satisfied |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in validation["sliding_condition"].items():
        for which in ("before", "after"):
            s = entry[which]
            if not s.get("trajectories"):
                lines.append(f"| {name} | {which} | n/a | n/a | n/a | 0 |")
                continue
            lines.append(
                f"| {name} (C ratio {entry['box']['c_gain_min']:.2f}-"
                f"{entry['box']['c_gain_max']:.2f}) | {which} | {s['K']:.4g} | "
                f"{s['K_required_max']:.4g} | {s['satisfied_fraction_mean']:.3f} / "
                f"{s['satisfied_fraction_min']:.3f} | {s['satisfied_trajectories']} of "
                f"{s['trajectories']} |"
            )
    lines += [
        "",
        "## Plots",
        "",
        f"![loss curve]({files['loss_curve']})",
        "",
        f"![validation error distribution]({files['validation_distribution']})",
        "",
        f"Tracking before vs after ({', '.join(labels)}):",
        "",
        f"![trajectories]({files['trajectories']})",
        "",
        "## Loss",
        "",
        _loss_text(setup),
        "",
        *_verdict_lines(validation),
    ]
    atomic_write_text(out_dir / "report.md", "\n".join(lines))


def _verdict_lines(validation: dict) -> list[str]:
    imp = validation["improvements"]
    lines = ["## Verdict", ""]
    if validation["improved"]:
        lines.append(
            "**Improved**: the tuned gains are not worse than the design-rule gains on the "
            "validation CVaR90, the validation max, the invalid-run count or the worst-case search."
        )
    else:
        lines.append("**NOT improved** (the CLI exits with code 3):")
        lines += [f"- {r}" for r in validation["reasons"]]
    lines.append("")
    if imp:
        lines.append(
            "Ratios design / tuned (> 1: better): "
            + ", ".join(f"{k.replace('_', ' ')} {v:.2f}x" for k, v in imp.items())
            + "."
        )
    wc = validation.get("worst_case", {})
    if wc.get("searched"):
        lines.append(
            f"Worst-case search ({wc['starts']} starts x {wc['steps']} ascent steps, "
            f"{wc['horizon_s']:g} s): RMS error "
            f"{wc['before']['worst_rms_position_error_m'] * 1e3:.4g} mm (design) vs "
            f"{wc['after']['worst_rms_position_error_m'] * 1e3:.4g} mm (tuned); "
            f"invalid plants found {wc['before']['invalid_found']} vs "
            f"{wc['after']['invalid_found']}."
        )
    cycles = validation.get("limit_cycle_plants", {})
    if cycles.get("count"):
        spans = ", ".join(f"{k} {lo:.3g}-{hi:.3g}" for k, (lo, hi) in cycles["ranges"].items())
        errors = [p["rms_position_error_m"] * 1e3 for p in cycles["plants"]]
        lines.append(
            f"Limit-cycle rule: {cycles['count']} of {validation['samples']} validation plants "
            f"above 5x the CVaR90 ({min(errors):.3g}-{max(errors):.3g} mm RMS); their uncertain "
            f"quantities (factor on nominal, or absolute): {spans} (validation.json: "
            "limit_cycle_plants)."
        )
    for w in validation["warnings"]:
        lines.append(f"Warning: {w}.")
    lim = validation["limits"]
    lines += [
        "",
        "What this means on a machine:",
        "",
        f"- Chattering: the p95 total variation of the valve command goes "
        f"{lim['control_tv_p95_before_V']:.4g} -> {lim['control_tv_p95_after_V']:.4g} V over the "
        "task ("
        + ("within" if lim["chattering_ok"] else "ABOVE")
        + " the stated limit). Total variation is valve wear and audible chatter; a real valve "
        "with its own bandwidth filters part of it, but a rise means more spool travel.",
    ]
    sl = validation["sliding_condition"].get("uncertainty set", {})
    after = sl.get("after", {})
    if after.get("trajectories"):
        lines.append(
            f"- Eq. 19: on the uncertainty set the tuned K satisfies the sliding condition on "
            f"{after['satisfied_trajectories']} of {after['trajectories']} simulated trajectories "
            f"(mean share of samples {after['satisfied_fraction_mean']:.2f}). Eq. 19 is a "
            "sufficient condition for reaching the boundary layer from anywhere; where it fails "
            "the force loop relies on the boundary layer's linear behaviour and the measured "
            "tracking, not on the paper's guarantee: validate on the machine with the largest "
            "expected C_gain before relying on the tuned gains."
        )
    return lines


def limit_cycle_plants(setup: Setup, result, summary: dict, limit: int = 20) -> dict:
    """The valid validation plants the verdict's limit-cycle rule flags (RMS position error
    above 5x the CVaR90), and where they sit in the uncertainty box: each uncertain
    quantity's value over its nominal (or absolute, for absolute-mode quantities)."""
    cvar = summary["rms_position_error_m"]["cvar90"]
    if cvar is None:
        return {"count": 0, "threshold_m": None, "plants": [], "ranges": {}}
    error = np.asarray(result.metrics.rms_position_error_m, np.float64)
    ok = np.asarray(result.status) == 0
    index = np.nonzero(ok & (error > 5.0 * cvar))[0]
    index = index[np.argsort(-error[index])]
    values = setup.val.values(setup.uncertainty.names)
    factors = {}
    for name in setup.uncertainty.names:
        v = np.asarray(values[name], np.float64)[index]
        spec = setup.uncertainty[name]
        nominal = getattr(setup.nominal, name, None)
        if spec.mode == "relative" and nominal is not None and float(nominal) != 0:
            v = v / float(nominal)
        factors[name] = v
    plants = [
        {
            "index": int(i),
            "rms_position_error_m": float(error[i]),
            "quantities": {k: float(v[j]) for k, v in factors.items()},
        }
        for j, i in enumerate(index[:limit])
    ]
    ranges = {k: [float(v.min()), float(v.max())] for k, v in factors.items() if v.size}
    return {
        "count": int(index.size),
        "threshold_m": 5.0 * cvar,
        "plants": plants,
        "ranges": ranges,
    }


def _monitor_line(run: RunResult, config) -> str:
    undone = [r["step"] for r in run.history["train"] if r.get("action", "accepted") != "accepted"]
    paired = ""
    if any(r.get("paired_ratio") is not None for r in run.history["train"]):
        paired = (
            f"- Paired acceptance test (consecutive minibatches share half their plants; a step "
            f"that raised one of their costs above {config.accept_factor:g}x, or failed too many "
            f"plants, is undone and the step size halved): {len(undone)} of "
            f"{len(run.history['train'])} steps undone"
            + (f" (at steps {', '.join(map(str, undone))})" if undone else "")
            + ".\n"
        )
    return paired + _pool_monitor_line(run, config)


def _pool_monitor_line(run: RunResult, config) -> str:
    checks = run.history.get("monitor", [])
    if not checks:
        return "- Pool monitor: off (the result is the last point)."
    rejected = [m["step"] for m in checks if str(m.get("action", "")).startswith("rejected")]
    selected = run.after.get("selected_step")
    text = (
        f"- Pool monitor: the robust loss of all {config.samples_train} training plants "
        f"({config.train_duration_s:g} s, forward only) at {len(checks)} points "
        f"({len(checks) * config.samples_train} extra trajectories); the result is the point "
        f"with the best pool loss (step {selected})."
    )
    if rejected:
        text += (
            f" Steps undone (pool loss above {config.reject_factor:g}x the best, learning "
            f"rate halved): {', '.join(map(str, rejected))}."
        )
    return text


def _loss_text(setup: Setup) -> str:
    c = setup.objective.loss_config
    return (
        "Per-sample cost: (e_rms / "
        f"{c.position_scale_m * 1e3:g} mm)^2 + {c.force_weight:g} "
        f"(F_rms / {c.force_scale_N:g} N)^2 "
        f"+ {c.chattering_weight:g} TV(u)/T / ({c.chattering_scale_V_per_s:g} V/s) + "
        f"{c.saturation_weight:g} saturated share; loss = mean + {c.cvar_weight:g} "
        f"CVaR_{c.cvar_alpha:g}. Failed samples are masked and counted (limit "
        f"{c.max_failure_fraction:g} of a batch)."
    )
