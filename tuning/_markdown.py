"""The text of a tuning run's report.md."""

from __future__ import annotations

import platform

import jax

import jaxhydro as jh

from ._io import atomic_write_text
from ._setup import RunResult, Setup


def _fmt(x, scale=1.0, digits=4):
    if x is None:
        return "n/a"
    return f"{x * scale:.{digits}g}"


def write_markdown(out_dir, setup, run, validation, g0, g1, files, method, command, labels):
    """Write ``report.md``: the run, validation before vs after, gains, eq. 19 tables, plots,
    the loss and the verdict (``g0``/``g1``: design and tuned gains by name; ``files``: the
    plots' file names from :func:`tuning._figures.write_plots`)."""
    lines = [
        *_run_lines(setup, run, method, command),
        *_validation_lines(setup.config, run, validation["limits"]),
        *_gain_lines(setup, g0, g1),
        *_sliding_lines(setup.config, validation),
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


def _run_lines(setup: Setup, run: RunResult, method: str, command: str) -> list[str]:
    """The report's title and the run: budget, validation set, paired test, wall time."""
    config = setup.config
    b, v = config.budget, config.validation
    budget = (
        b.train_trajectories
        if method == "adam"
        else (run.history["train"][-1]["trajectories"] if run.history["train"] else 0)
    )
    batch = b.batch if method == "adam" else config.cmaes.cmaes_batch
    return [
        f"# Robust gain tuning: {config.axis} axis ({method})",
        "",
        f"Command: `{command}`",
        "",
        f"- {method}: {b.steps if method == 'adam' else len(run.history['train'])} "
        f"{'steps' if method == 'adam' else 'generations'}, {budget} simulated training "
        f"trajectories of {b.train_duration_s:g} s (batch {batch}, "
        f"pool of {b.samples_train} plants, seed {config.seed}), {config.dtype}.",
        f"- Validation: {b.samples_val} held-out plants (seed "
        f"{config.seed + b.val_seed_offset}), the full {v.val_duration_s:g} s task, "
        "the same samples before and after; the learning curve on the first "
        f"{v.val_curve_samples or b.samples_val} of them "
        + (
            f"after steps {', '.join(str(k) for k in v.val_steps if k < b.steps)}."
            if v.val_steps and method == "adam"
            else f"every {v.val_every} steps."
        ),
        _paired_line(run, config, method),
        f"- Wall time of the run: {run.wall_s:.0f} s on {platform.machine()} "
        f"({jax.devices()[0].platform}); update step traced {run.trace_count} time(s).",
        "",
    ]


def _validation_lines(config, run: RunResult, lim: dict) -> list[str]:
    """The table of validation metrics before vs after and the stated limits."""
    b, a = run.before, run.after
    lines = [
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
    return [
        *lines,
        f"| robust loss (validation) | {_fmt(b['loss']['loss'])} | {_fmt(a['loss']['loss'])} | "
        f"{b['loss']['loss'] / a['loss']['loss']:.2f}x |",
        f"| failed samples | {b['failed']['count']} | {a['failed']['count']} | |",
        "",
        "CVaR90 of the RMS position error improves "
        f"**{_fmt(lim['cvar90_rms_position_improvement'], 1, 3)}x**.",
        f"Limits: mean saturated share {_fmt(lim['saturation_mean_after'])} <= "
        f"{_fmt(lim['saturation_limit'])} (before + {config.report.saturation_limit_increase:g}): "
        f"**{'ok' if lim['saturation_ok'] else 'EXCEEDED'}**; p95 control total variation "
        f"{_fmt(lim['control_tv_p95_after_V'])} V <= {_fmt(lim['control_tv_limit_V'])} V "
        f"({config.report.chattering_limit_ratio:g}x before): "
        f"**{'ok' if lim['chattering_ok'] else 'EXCEEDED'}**.",
        "",
    ]


def _gain_lines(setup: Setup, g0: dict, g1: dict) -> list[str]:
    """The table of design-rule and tuned gains."""
    lines = [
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
    return lines


def _sliding_lines(config, validation: dict) -> list[str]:
    """The eq. 19 table: K against the bound along simulated trajectories, by box."""
    lines = [
        "",
        "## Sliding condition (eq. 19) on simulated trajectories",
        "",
        "K against the eq. 19 bound evaluated along simulated "
        f"{config.validation.val_duration_s:g} s trajectories (the nominal plant and "
        f"{config.report.report_sliding_samples} validation plants), for the box the design "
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
    return lines


def _verdict_lines(validation: dict) -> list[str]:
    imp = validation["improvements"]
    lines = ["## Verdict", ""]
    if validation["improved"]:
        lines.append(
            "**Improved**: the tuned gains are not worse than the design-rule gains on the "
            "validation CVaR90, the validation max, the invalid-run count or the worst-case "
            "search, and the valve command's p95 total variation is within its limit."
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


def _paired_line(run: RunResult, config, method: str) -> str:
    """The report's line on the paired acceptance test (Adam) and the result's step."""
    if method != "adam":
        return "- The result is the distribution mean of the last generation."
    undone = [r["step"] for r in run.history["train"] if r.get("action", "accepted") != "accepted"]
    paired = ""
    if any(r.get("paired_ratio") is not None for r in run.history["train"]):
        paired = (
            "- Paired acceptance test (consecutive minibatches share half their plants; a step "
            f"that raised one of their costs above {config.optimiser.accept_factor:g}x, or failed "
            f"too many plants, is undone and the step size halved): {len(undone)} of "
            f"{len(run.history['train'])} steps undone"
            + (f" (at steps {', '.join(map(str, undone))})" if undone else "")
            + "."
        )
    return (paired or "- Paired acceptance test: off.") + " The result is the last point."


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
