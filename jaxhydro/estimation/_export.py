"""Files from a fit: the fitted axis TOML and the uncertainty box TOML."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from ..batch._uncertainty import (
    UNCERTAIN_QUANTITIES,
    Uncertain,
    UncertaintyModel,
    default_uncertainty,
)
from ..plant._params import AXES, PLANT_FIELDS, UNITS, axis_provenance
from ._fit import EstimationResult
from ._problem import LOG_FIELDS

FITTED_TAG = "F"  # provenance tag of an estimated value (S, C, E: see jaxhydro/data/*.toml)


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", " ") + '"'


def fitted_axis_text(
    result: EstimationResult, axis: str | Path = "bucket", source: str | None = None
) -> str:
    """An axis TOML (the schema of ``jaxhydro/data/*.toml``) for ``result.plant``.

    Fitted fields get tag ``"F"`` and source ``"estimated from <source>: value +- standard
    error"``; non-identifiable ones keep the prior value and provenance with a note; the
    others keep ``axis``'s provenance. ``jaxhydro.load_axis(path)`` loads the file.
    """
    _, prov = axis_provenance(axis)
    source = source or ", ".join(Path(s).name for s in result.sources if s) or "a log"
    name = axis if isinstance(axis, str) and axis in AXES else Path(axis).stem
    lines = [
        f"# {name} axis: parameters estimated from machine logs ({source}) by",
        "# jaxhydro.estimate_parameters. Tags: F fitted to the logs, S published value or",
        "# tool/datasheet default, C computed from other rows, E engineering estimate.",
        f"# Residual variance s^2 = {result.residual_variance['all']:.3g} (1 = model and "
        f"sensor noise consistent); condition number {result.condition_number:.3g}.",
        "",
        "[axis]",
        f"name = {_toml_string(name)}",
        "",
    ]
    for f in PLANT_FIELDS:
        value = float(getattr(result.plant, f))
        unit, tag, src = UNITS[f], prov[f].get("tag", ""), prov[f].get("source", "")
        if f in result.names and result.identifiable[f]:
            tag = FITTED_TAG
            src = (
                f"estimated from {source}: {value:.6g} +- {result.stderr[f]:.3g} {unit} "
                f"(1 standard error, {100 * result.relative_stderr[f]:.3g} %)"
            )
        elif f in result.names:
            src = (
                f"{src}; NOT identifiable from {source} (relative standard error "
                f"{100 * result.relative_stderr[f]:.3g} %): prior value kept"
            )
        lines += [
            f"[parameters.{f}]",
            f"value = {value!r}",
            f"unit = {_toml_string(unit)}",
            f"tag = {_toml_string(tag)}",
            f"source = {_toml_string(src)}",
            "",
        ]
    return "\n".join(lines)


def uncertainty_from_estimate(
    result: EstimationResult,
    k_sigma: float = 3.0,
    *,
    keep_default: bool = False,
    source: str | None = None,
) -> tuple[UncertaintyModel, list[str]]:
    """An uncertainty box centred on the estimate, ``+-k_sigma`` standard errors wide.

    Ranges are relative to the *fitted* nominal (load the fitted axis file as the nominal):
    log-parametrised fields ``uniform`` on ``[exp(-k s), exp(k s)]`` (``s`` the log-space
    standard error), linear ones ``absolute`` on ``value +- k SE`` (clipped at 0, which
    uncertainty files require). A non-identifiable parameter gets the default box's range
    (``jaxhydro.default_uncertainty``) or, if it has none, a factor-of-3 range, not a
    confident one. Fields that are geometry in jaxhydro's uncertainty model (dead volumes)
    can not be listed and are fixed at the estimate. ``keep_default``: also keep the default
    box's ranges of the quantities that were not fitted (initial pressures, supply pressure,
    payload, ...). Returns the model and notes on what was clipped or left out.

    Raises ``ValueError`` when ``k_sigma`` is not a finite number > 0.
    """
    if not (isinstance(k_sigma, (int, float)) and math.isfinite(k_sigma) and k_sigma > 0):
        raise ValueError(f"uncertainty_from_estimate: k_sigma must be > 0, got {k_sigma!r}")
    source = source or ", ".join(Path(s).name for s in result.sources if s) or "a log"
    default = default_uncertainty("bucket")  # relative, the same for every axis
    specs, notes = [], []
    for n in result.names:
        if n not in UNCERTAIN_QUANTITIES:
            notes.append(f"{n}: geometry in the uncertainty model, fixed at the estimate")
            continue
        v, se = result.estimate[n], result.stderr[n]
        if not result.identifiable[n]:
            if n in default.names:
                d = default[n]
                specs.append(
                    dataclasses.replace(d, note=f"not identifiable from {source}: default range")
                )
            else:
                specs.append(
                    Uncertain(n, "log_uniform", 1 / 3, 3.0, "relative", note="not identifiable")
                )
            notes.append(f"{n}: not identifiable, default/wide range kept")
            continue
        note = f"estimated from {source}: {v:.6g} +- {k_sigma:g} x {se:.3g}"
        if n in LOG_FIELDS:
            s = result.relative_stderr[n]
            specs.append(
                Uncertain(n, "uniform", math.exp(-k_sigma * s), math.exp(k_sigma * s), note=note)
            )
        else:  # linear, excess: absolute range
            lo, hi = v - k_sigma * se, v + k_sigma * se
            if hi <= 0 or (n == "stribeck_ratio" and hi <= 1):
                notes.append(f"{n}: range {lo:.4g}..{hi:.4g} not representable, fixed")
                continue
            if n == "stribeck_ratio" and lo < 1:
                lo = 1.0
                notes.append(f"{n}: lower bound clipped at 1")
            if lo < 0:
                lo = 0.0
                notes.append(f"{n}: lower bound clipped at 0")
            specs.append(Uncertain(n, "uniform", lo, hi, "absolute", note=note))
    if keep_default:
        for q in default.quantities:
            if q.quantity not in result.names:
                specs.append(q)
    return UncertaintyModel(tuple(specs)), notes


def uncertainty_toml_text(model: UncertaintyModel, header: str = "") -> str:
    """An uncertainty TOML of ``model``: one ``[uncertainty.<quantity>]`` table per quantity.

    ``header``: comment lines written first. :func:`~jaxhydro.load_uncertainty` reads the
    file back.
    """
    lines = [f"# {ln}" for ln in header.splitlines()] + ([""] if header else [])
    for name, spec in model.to_dict().items():
        lines.append(f"[uncertainty.{name}]")
        for k, v in spec.items():
            lines.append(f"{k} = {_toml_string(v) if isinstance(v, str) else repr(float(v))}")
        lines.append("")
    return "\n".join(lines)
