"""Parameter estimation from logs: Jacobian, recovery, calibrated standard errors,
identifiability, excitation, synthetic logs, the identify CLI and the chain to the tuner.

Every fit here uses one problem shape (4 s logs at 2 ms, 1 s segments, the default free set),
so the suite compiles the fit once. Longer logs and more seeds: ``benchmarks/bench_identify.py``.
"""

import subprocess
import sys
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.estimation import (
    SensorNoise,
    estimate_parameters,
    excitation_signal,
    residual_function,
    simulate_log,
    uncertainty_from_estimate,
)
from jaxhydro.estimation._problem import DEFAULT_FREE
from jaxhydro.io._logs import write_log_csv

ROOT = Path(__file__).resolve().parents[1]
DT = 0.002
DURATION = 4.0
# The truth: every fitted parameter perturbed, up to +-30 % (the range).
FACTORS = {
    "valve_flow_gain": 1.25,
    "bulk_modulus": 0.75,
    "coulomb_friction": 1.3,
    "viscous_friction": 0.7,
    "external_load": 1.2,
    "mass": 1.3,
}


def _perturbed(factors=FACTORS):
    nom = jh.load_axis("bucket")
    names = list(factors)
    return eqx.tree_at(
        lambda p: [getattr(p, k) for k in names],
        nom,
        [getattr(nom, k) * factors[k] for k in names],
    )


def _excitation(duration=DURATION):
    return excitation_signal("chirp+prbs", duration, DT, amplitude=2.0, f1=6.0)[1]


@pytest.fixture(scope="module")
def truth():
    return _perturbed()


@pytest.fixture(scope="module")
def fits(truth):
    """Fits of 8 noise seeds of the same perturbed plant and excitation."""
    nom, u = jh.load_axis("bucket"), _excitation()
    out = []
    for seed in range(8):
        log = simulate_log(truth, u, DT, key=jax.random.key(1000 + seed))
        out.append((log, estimate_parameters(log, nom)))
    return out


def test_residual_jacobian_matches_finite_differences(truth):
    log = simulate_log(truth, _excitation(0.6), DT, key=jax.random.key(3))
    fn, (z0, a0) = residual_function(log, jh.load_axis("bucket"), segment_duration=0.3)
    z = z0 + jnp.asarray([0.1, -0.1, 0.2, -0.2, 0.1, 0.15])  # off the start point
    a = a0 + 0.5
    jz, ja = jax.jit(jax.jacfwd(fn))((z, a))
    fn = jax.jit(fn)
    rng = np.random.default_rng(0)
    directions = [("z", np.eye(6)[i]) for i in range(6)]
    directions += [("a", rng.standard_normal(a.shape)) for _ in range(2)]
    for kind, d in directions:
        d = jnp.asarray(d)
        h = 1e-5 if kind == "z" else 1e-3
        if kind == "z":
            fd = (fn((z + h * d, a)) - fn((z - h * d, a))) / (2 * h)
            ad = jz @ d
        else:
            fd = (fn((z, a + h * d)) - fn((z, a - h * d))) / (2 * h)
            ad = jnp.tensordot(ja, d, axes=2)
        err = float(jnp.linalg.norm(fd - ad) / jnp.linalg.norm(ad))
        assert err < 1e-5, (kind, err)


def test_recovers_a_perturbed_bucket_within_3_percent_or_2_se(fits, truth):
    _, res = fits[0]
    assert res.converged
    assert res.names == DEFAULT_FREE
    for name in ("valve_flow_gain", "coulomb_friction", "viscous_friction", "bulk_modulus"):
        true = float(getattr(truth, name))
        err = abs(res.estimate[name] - true)
        assert err <= max(0.03 * true, 2 * res.stderr[name]), (name, res.estimate[name], true)
        # and the fit moved: the start (nominal) is 20-30 % away
        assert abs(res.start[name] - true) > 0.15 * true
    assert all(res.identifiable.values()), res.summary()
    assert 0.8 < res.residual_variance["all"] < 1.25
    assert res.condition_number < 1e8 and not res.near_null
    # the fitted plant replays the log: simulated pressures within a few noise stds
    log = fits[0][0]
    sim = res.simulated[0]
    resid = np.asarray(log.p1) - sim["p1"]
    assert np.nanstd(resid) < 1.3 * 5e4


def test_standard_errors_are_calibrated_over_noise_seeds(fits, truth):
    """8 seeds: per parameter at most 2 of 8 outside +-2 SE (P = 0.4 % per parameter for a
    calibrated estimator with P(|z| > 2) = 4.6 %); and the z-scores have unit variance."""
    z = np.array(
        [
            [(r.estimate[n] - float(getattr(truth, n))) / r.stderr[n] for n in r.names]
            for _, r in fits
        ]
    )
    misses = (np.abs(z) > 2).sum(axis=0)
    assert np.all(misses <= 2), dict(zip(DEFAULT_FREE, misses, strict=True))
    # 48 z-scores: mean z^2 ~ chi2_48 / 48, 99.9 % interval [0.47, 1.75]
    assert 0.47 < float(np.mean(z**2)) < 1.75, np.round(z, 2)


def test_unexcited_parameter_is_reported_not_identifiable(truth):
    """A slow, small sine moves the piston at a few mm/s only: the viscous force w v is a few
    newtons beside 260 N of Coulomb friction, so the viscous friction is not identifiable. It
    is flagged, kept at its prior in ``plant`` and given the default box's wide range."""
    nom = jh.load_axis("bucket")
    t = np.arange(int(DURATION / DT) + 1) * DT
    u = 0.3 * np.sin(2 * np.pi * 0.25 * t)
    log = simulate_log(truth, u, DT, key=jax.random.key(7))
    res = estimate_parameters(log, nom)
    assert not res.identifiable["viscous_friction"], res.summary()
    assert res.relative_stderr["viscous_friction"] > res.max_relative_se
    assert res.identifiable["valve_flow_gain"] and res.identifiable["external_load"]
    assert any("viscous_friction" in comps for _, comps in res.near_null)
    # the prior is kept, not a confident number
    assert float(res.plant.viscous_friction) == float(nom.viscous_friction)
    model, notes = uncertainty_from_estimate(res, 3.0)
    spec = model["viscous_friction"]
    assert spec.note.startswith("not identifiable") and (spec.lo, spec.hi) == (0.5, 1.5)
    assert any(n.startswith("viscous_friction: not identifiable") for n in notes)
    # a well-excited log of the same plant identifies it (test_recovers_...)


def test_excitation_signals_respect_valve_limits():
    for kind in ("chirp", "multistep", "prbs", "chirp+prbs"):
        t, u = excitation_signal(kind, 10.0, DT, amplitude=3.0, seed=1)
        assert t.shape == u.shape == (5001,)
        assert np.max(np.abs(u)) <= 3.0
        assert abs(float(np.mean(u))) < 0.6, kind
    _, u = excitation_signal("prbs", 10.0, DT, amplitude=1.0, step_time=0.1)
    assert set(np.unique(u)) == {-1.0, 1.0}
    clocks = (np.flatnonzero(np.diff(u)) + 1) * DT / 0.1  # switch times in clock periods
    np.testing.assert_allclose(clocks, np.round(clocks), atol=1e-9)
    with pytest.raises(ValueError, match="amplitude"):
        excitation_signal("chirp", 5.0, DT, amplitude=12.0)
    with pytest.raises(ValueError, match="kind"):
        excitation_signal("sweep", 5.0, DT)


def test_simulate_log_is_seeded_quantised_noisy_and_inside_the_stroke(truth):
    u = _excitation()
    a = simulate_log(truth, u, DT, key=jax.random.key(5))
    b = simulate_log(truth, u, DT, key=jax.random.key(5))
    c = simulate_log(truth, u, DT, key=jax.random.key(6))
    np.testing.assert_array_equal(a.p1, b.p1)
    assert not np.array_equal(a.p1, c.p1)
    q = np.asarray(a.y) / 1e-5
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert 0 < np.min(a.y) and np.max(a.y) < float(truth.stroke)
    # pressure noise std from the second differences (the signal is smooth at 2 ms):
    # var(d2 p) = 6 sigma^2 for white noise; robust (MAD) against the PRBS steps
    d2 = np.diff(np.asarray(a.p1), 2)
    sigma = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6)
    assert 0.9 * 5e4 < sigma < 1.1 * 5e4, sigma
    assert SensorNoise().position_sigma == pytest.approx(np.sqrt(2e-6**2 + 1e-10 / 12))


def _write_synthetic_log(tmp_path, truth):
    log = simulate_log(truth, _excitation(), DT, key=jax.random.key(1000))
    return write_log_csv(tmp_path / "run.csv", log)


def _run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "experiments.identify", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_user_errors_exit_2_with_one_line(tmp_path, truth, capsys):
    good = _write_synthetic_log(tmp_path, truth)
    bad = tmp_path / "bad.csv"
    lines = good.read_text().splitlines()
    lines[30] = lines[30].replace(lines[30].split(",")[2], "nan", 1)
    bad.write_text("\n".join(lines) + "\n")
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "report.md").write_text("an earlier run")
    out = ["--out", str(tmp_path / "new")]
    cases = [
        (["--log", str(bad), *out], "column 'y', row 30"),
        (["--log", str(tmp_path / "absent.csv"), *out], "no such log file"),
        (["--log", str(good), "--free", "valve_flow_gain,area_cap"], "can not estimate area_cap"),
        (["--log", str(good), "--out", str(existing)], "--overwrite"),
        (["--log", str(good), "--k-sigma", "-1"], "--k-sigma"),
        (["--log", str(good), "--axis", "shovel"], "--axis"),
        (["--log", str(good), "--no-such-option"], "unrecognized arguments"),
    ]
    # One as a separate process (what a user sees: one line, exit 2, no traceback) ...
    for args, match in cases[:1]:
        proc = _run_cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "Traceback" not in proc.stderr
        err = proc.stderr.strip().splitlines()
        assert len(err) == 1 and match in err[0], (args, proc.stderr)
    # ... and all through main() (the same code path, without a JAX start per case).
    from experiments.identify import main

    for args, match in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], (args, err)
    assert (existing / "report.md").read_text() == "an earlier run"
    assert not (tmp_path / "new").exists()


def test_cli_writes_fitted_axis_uncertainty_and_report_for_the_tuner(tmp_path, truth, fits):
    from experiments.identify import main

    log_path = _write_synthetic_log(tmp_path, truth)
    out = tmp_path / "run"
    assert main(["--axis", "bucket", "--log", str(log_path), "--out", str(out)]) == 0
    res = fits[0][1]  # the same log (seed 1000) fitted in-process
    fitted = jh.load_axis(out / "fitted.toml")
    for n in res.names:
        assert float(getattr(fitted, n)) == pytest.approx(res.estimate[n], rel=1e-6)
    entry = tomllib.loads((out / "fitted.toml").read_text())["parameters"]["valve_flow_gain"]
    assert entry["tag"] == "F" and entry["source"].startswith("estimated from run.csv")
    unc = jh.load_uncertainty(out / "uncertainty.toml")
    assert set(unc.names) == set(DEFAULT_FREE)
    vg = unc["valve_flow_gain"]
    assert vg.mode == "relative" and vg.lo < 1 < vg.hi
    assert np.log(vg.hi) == pytest.approx(3 * res.relative_stderr["valve_flow_gain"], rel=1e-6)
    report = (out / "report.md").read_text()
    assert "## Identifiability verdict" in report and "| `mass` [kg] |" in report
    assert (out / "fit.png").stat().st_size > 0 and (out / "residuals.png").exists()
    # refuses to overwrite the run, then does with --overwrite
    assert main(["--log", str(log_path), "--out", str(out)]) == 2
    assert main(["--log", str(log_path), "--out", str(out), "--overwrite"]) == 0

    # The chain: the tuner takes the fitted axis file and the plain uncertainty file.
    from tuning._config import TuningConfig, load_config
    from tuning.optimize import build_parser, config_from_args

    parser = build_parser()
    args = parser.parse_args(
        ["--axis-file", str(out / "fitted.toml"), "--config", str(out / "uncertainty.toml")]
    )
    config = config_from_args(args, parser)
    assert config.axis == str(out / "fitted.toml")
    assert set(config.uncertainty_model().names) == set(DEFAULT_FREE)
    assert set(load_config(out / "uncertainty.toml").uncertainty_model().names) == set(unc.names)
    with pytest.raises(ValueError, match="tuning.axis"):
        TuningConfig(axis=str(tmp_path / "absent.toml"))
