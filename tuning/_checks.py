"""The checks of a finished tuning run: the stated limits, the worst-case search, the eq. 19
sliding condition along simulated trajectories, limit-cycle plants and the verdict."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._setup import Setup, cached

# CLI exit code: the tuned gains are worse than the design gains, or chatter above the limit
EXIT_NOT_IMPROVED = 3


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
    sat_limit = sat_b + config.report.saturation_limit_increase
    tv_limit = tv_b * config.report.chattering_limit_ratio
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


def worst_case_check(setup: Setup, theta_before, theta_after, searches=None) -> dict:
    """Worst-case search (:func:`jaxhydro.worst_case`) for the design and the tuned gains.

    The same random starts of the uncertainty box for both, ``check_worst_case_steps``
    ascent steps of the RMS position error over the training horizon (every per-sample run
    through :func:`tuning._objective.simulate_one`). With a task distribution, start ``i``
    runs the task of validation scenario ``i`` (held-out tasks). ``searches``: a
    :class:`tuning._background.Background` that holds the jobs ``"worst_case_before"`` /
    ``"worst_case_after"`` (:func:`worst_case_search` of these gains, submitted earlier);
    a search not among them is run here.
    """
    config = setup.config
    if not config.validation.check_worst_case_starts:
        return {"searched": False}
    out = {
        "searched": True,
        "starts": config.validation.check_worst_case_starts,
        "steps": config.validation.check_worst_case_steps,
        "horizon_s": config.budget.train_duration_s,
    }
    if setup.val.task is not None:
        out["tasks"] = "held-out validation tasks"
    for label, theta in (("before", theta_before), ("after", theta_after)):
        name = f"worst_case_{label}"
        if searches is not None and name in searches:
            out[label] = searches.result(name)
        else:
            out[label] = worst_case_search(setup, theta)
    return out


def worst_case_search(setup: Setup, theta) -> dict:
    """One search of :func:`worst_case_check` (``theta``'s gains): ``{"worst_rms_position_
    error_m", "invalid_found", "evaluations", "worst_plant"}``; ``{}`` when the check is off
    (``check_worst_case_starts = 0``)."""
    from jaxhydro.batch._worst_case import worst_case

    from ._objective import simulate_one

    config = setup.config
    starts = config.validation.check_worst_case_starts
    if not starts:
        return {}
    task = None
    if setup.val.task is not None:
        which = np.arange(starts) % min(starts, setup.val.size)
        task = setup.val.take(which).task
    res = worst_case(
        setup.param.gains(theta),
        setup.nominal,
        setup.uncertainty,
        setup.model,
        options=setup.objective.options,
        key=jax.random.key(config.seed + 77),
        starts=starts,
        steps=config.validation.check_worst_case_steps,
        simulate_fn=simulate_one,
        dtype=setup.dtype,
        task=task,
    )
    return {
        "worst_rms_position_error_m": res.worst,
        "invalid_found": res.invalid_found,
        "evaluations": res.evaluations,
        "worst_plant": res.parameters(0),
    }


def chattering_reason(limits: dict) -> str:
    """The verdict's reason for valve activity above its limit (:func:`limits_check`): the
    p95 total variation of the valve command before and after, and the limit, in V."""
    text = "p95 total variation of the valve command above its limit (chattering)"
    if limits.get("control_tv_p95_after_V") is None:
        return text
    return (
        f"{text}: {limits['control_tv_p95_before_V']:.4g} -> "
        f"{limits['control_tv_p95_after_V']:.4g} V > limit {limits['control_tv_limit_V']:.4g} V"
    )


def verdict(before: dict, after: dict, limits: dict, worst: dict) -> dict:
    """``{"improved": bool, "reasons": [...], "warnings": [...], "improvements": {...}}``
    (never silently worse).

    ``improved`` is false, with one reason each, when the tuned gains are worse than the
    design gains on the validation CVaR90 or max of the RMS position error, look like a limit
    cycle on a validation plant (max > 5 x CVaR90), fail more validation runs, do worse in the
    worst-case search, or exceed the chattering limit (p95 total variation of the valve
    command above ``chattering_limit_ratio`` times the design gains'). A mean saturated share
    above its limit is a warning only.
    """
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
    if not limits["chattering_ok"]:
        reasons.append(chattering_reason(limits))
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
    return {
        "improved": not reasons,
        "reasons": reasons,
        "warnings": warnings,
        "improvements": improvements,
    }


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


def report_scenarios(setup: Setup, result_before, result_after):
    """Nominal plant, worst validation plant before and after, then eq. 19 sample plants."""
    rms_b = np.where(result_before.ok, result_before.metrics.rms_position_error_m, -np.inf)
    rms_a = np.where(result_after.ok, result_after.metrics.rms_position_error_m, -np.inf)
    return _report_scenarios_at(setup, int(np.argmax(rms_b)), int(np.argmax(rms_a)))


def _report_scenarios_at(setup: Setup, worst_b: int, worst_a: int):
    """:func:`report_scenarios` with the worst validation plants' indices given."""
    n_sl = min(setup.config.report.report_sliding_samples, setup.val.size)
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


def _report_trajectory_program(setup: Setup):
    """The jitted ``(scenarios, gains) -> simulate_scenarios(..., save_trajectory=True)`` of
    the report (one per setup, :func:`tuning._setup.cached`)."""

    def build():
        return jax.jit(
            lambda s, g: jh.batch.simulate_scenarios(
                s, g, setup.model, options=setup.val_options, save_trajectory=True
            )
        )

    return cached(setup, "report_trajectories", build)


def compile_report_trajectories(setup: Setup, theta) -> None:
    """Compile the report's trajectory program (:func:`simulate_report_trajectories`) ahead,
    for scenarios of the report's shapes (which plants they are does not change them) and
    ``theta``'s gains."""
    from ._background import compile_ahead

    scen = _report_scenarios_at(setup, 0, 0)[0]
    compile_ahead(_report_trajectory_program(setup), scen, setup.param.gains(theta))


def simulate_report_trajectories(
    setup: Setup, theta_before, theta_after, res_b, res_a, background=None
):
    """Trajectories of the report's plants (:func:`report_scenarios`) with both gain sets:
    ``(scenarios, labels, index, trajectories_before, trajectories_after)``. ``background``:
    a :class:`tuning._background.Background` whose job ``"compile_report_trajectories"``
    (:func:`compile_report_trajectories`), if it has one, is waited for first (the program
    is then not compiled twice)."""
    if background is not None and "compile_report_trajectories" in background:
        background.result("compile_report_trajectories")
    scen, labels, index = report_scenarios(setup, res_b, res_a)
    fn = _report_trajectory_program(setup)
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
