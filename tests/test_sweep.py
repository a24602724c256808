"""Sweep engine: vmapped chunks == a Python loop of simulate, padding, failed samples,
summary statistics, sharding over two host devices (subprocess) and the robustness CLI."""

import json
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _host_devices import run_json

import jaxhydro as jh

NOMINAL = jh.load_axis("bucket")
GAINS = jh.design_gains(NOMINAL)
# 0.4 s horizon (200 control periods): long enough for the initial-pressure transient and
# noise to matter, short enough for the suite.
# Substeps in a loop (the same arithmetic as run_sweep's unrolled default, which
# test_closed_loop.py and test_components.py run): programs that compile faster.
OPTIONS = jh.SimulationOptions(duration=0.4, metric_start=0.1, unroll_substeps=False)
N = 5


@pytest.fixture(scope="module")
def scenarios():
    return jh.sample_scenarios(jax.random.key(2024), NOMINAL, N)


@pytest.fixture(scope="module")
def sweep(scenarios):
    # chunk_size 2 for N = 5: three compiled calls of the same shape, the last one padded.
    return jh.run_sweep(scenarios, GAINS, options=OPTIONS, chunk_size=2)


def _metric_array(result):
    return np.stack([np.asarray(getattr(result.metrics, k)) for k in jh.loop.METRIC_NAMES])


def test_sweep_equals_python_loop_of_simulate(scenarios, sweep):
    model = jh.NominalModel.from_plant(NOMINAL)  # the controller keeps the nominal model
    one = jax.jit(
        lambda plant, p0, key: jh.simulate(
            plant,
            GAINS,
            model,
            options=OPTIONS,
            initial_pressures=p0,
            noise_key=key,
            save_trajectory=False,
        )
    )
    for i in range(N):
        sample = scenarios.take(i)
        r = one(sample.plant, sample.initial_pressures, sample.noise_key)
        assert int(r.status) == int(sweep.status[i]) == jh.RESULTS.ok
        for k in jh.loop.METRIC_NAMES:
            np.testing.assert_allclose(
                getattr(sweep.metrics, k)[i], getattr(r.metrics, k), rtol=1e-12, err_msg=k
            )
    # The samples really differ (the sweep is not N copies of one run).
    rms = np.asarray(sweep.metrics.rms_position_error_m)
    assert np.unique(rms).size == N


def test_options_that_are_numbers_share_one_compiled_program(scenarios, sweep):
    # metric_start and the validity thresholds are arguments of the sweep's program: a run
    # that changes only them compiles nothing, and still sees the new values.
    compiles = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    options = eqx.tree_at(
        lambda o: (o.metric_start, o.max_rms_error_fraction), OPTIONS, (0.3, 1e-9)
    )
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        other = jh.run_sweep(scenarios, GAINS, options=options, chunk_size=2)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []
    # A later metric_start scores a different window; a threshold no run meets fails all.
    assert not np.allclose(other.metrics.rms_position_error_m, sweep.metrics.rms_position_error_m)
    assert np.all(np.asarray(other.status) & jh.RESULTS.large_error)
    assert np.all(np.asarray(sweep.status) == jh.RESULTS.ok)


def test_chunked_equals_unchunked(scenarios, sweep):
    whole = jh.run_sweep(scenarios, GAINS, options=OPTIONS)  # auto chunk: one call of 5
    assert whole.size == sweep.size == N
    np.testing.assert_array_equal(whole.status, sweep.status)
    np.testing.assert_allclose(_metric_array(whole), _metric_array(sweep), rtol=1e-13, atol=0)
    # Same results through the pure, differentiable batch function.
    direct = jh.batch.simulate_scenarios(scenarios, GAINS, options=OPTIONS)
    np.testing.assert_allclose(_metric_array(direct), _metric_array(sweep), rtol=1e-12)


def test_float32_sweep_stays_float32(scenarios, sweep):
    # Same (float64-sampled) plants cast to float32; strict dtype promotion is on (conftest),
    # so any float64 leaking into the float32 loop would raise.
    f32 = jh.run_sweep(scenarios.astype(jnp.float32), GAINS, options=OPTIONS, chunk_size=2)
    assert f32.metrics.rms_position_error_m.dtype == np.float32
    assert np.all(f32.status == 0)
    # The runs differ by rounding and by the noise realisation (jax.random.normal draws
    # other numbers in float32 from the same key): compare at the 5 % level.
    for name in ("rms_position_error_m", "rms_force_error_N"):
        np.testing.assert_allclose(
            getattr(f32.metrics, name), getattr(sweep.metrics, name), rtol=5e-2, err_msg=name
        )


def test_failed_sample_is_counted_and_excluded(scenarios, sweep):
    bad = 3
    poisoned = eqx.tree_at(
        lambda s: s.plant.mass, scenarios, scenarios.plant.mass.at[bad].set(jnp.nan)
    )
    result = jh.run_sweep(poisoned, GAINS, options=OPTIONS, chunk_size=2)
    assert result.status[bad] & jh.RESULTS.nonfinite_state
    good = np.arange(N) != bad
    assert np.all(result.status[good] == jh.RESULTS.ok)
    # The other samples are untouched by their NaN neighbour in the same chunk.
    np.testing.assert_allclose(
        _metric_array(result)[:, good], _metric_array(sweep)[:, good], rtol=1e-13
    )
    summary = jh.summarize(result)
    assert summary["samples"] == N and summary["succeeded"] == N - 1
    assert summary["failed"]["count"] == 1
    ((reason, count),) = summary["failed"]["reasons"].items()
    assert count == 1 and reason == jh.loop.status_message(int(result.status[bad]))
    assert "non-finite" in reason
    rms = np.asarray(sweep.metrics.rms_position_error_m)[good]
    stats = summary["rms_position_error_m"]
    assert stats["mean"] == pytest.approx(rms.mean(), rel=1e-12)
    assert stats["max"] == pytest.approx(rms.max(), rel=1e-12)
    assert stats["p50"] == pytest.approx(np.median(rms), rel=1e-12)
    assert all(np.isfinite(v) for m in jh.loop.METRIC_NAMES for v in summary[m].values())
    json.dumps(summary, allow_nan=False)


def test_summary_excludes_failed_and_non_finite():
    n = 103
    values = np.concatenate([np.arange(1.0, 101.0), [np.nan, 1e9, 5.0]])
    status = np.zeros(n, np.int32)
    status[101] = jh.RESULTS.solver_failed  # a huge metric from a failed solve: excluded
    metrics = jh.loop.Metrics(*([values] * len(jh.loop.METRIC_NAMES)))
    s = jh.summarize(jh.SweepResult(metrics, status))
    assert s["samples"] == n and s["succeeded"] == 101
    # Sample 100 has status ok but a NaN metric: failed too, with its own reason.
    assert s["failed"] == {"count": 2, "reasons": {"non-finite metrics": 1, "solver failure": 1}}
    ok = np.concatenate([np.arange(1.0, 101.0), [5.0]])
    assert s["rms_force_error_N"]["max"] == 100.0
    assert s["rms_force_error_N"]["mean"] == pytest.approx(ok.mean(), rel=1e-14)


def test_summary_statistics_exact():
    n = 100
    values = np.arange(1.0, n + 1.0)  # 1..100
    status = np.zeros(n, np.int32)
    status[[10, 20]] = [
        jh.RESULTS.nonfinite_state,
        jh.RESULTS.solver_failed | jh.RESULTS.nonfinite_state,
    ]
    metrics = jh.loop.Metrics(*([values] * len(jh.loop.METRIC_NAMES)))
    s = jh.summarize(jh.SweepResult(metrics, status))
    assert s["failed"] == {
        "count": 2,
        "reasons": {"non-finite state": 1, "non-finite state, solver failure": 1},
    }
    ok = np.delete(values, [10, 20])  # 98 values: 1..100 without 11 and 21
    stats = s["rms_position_error_m"]
    assert stats["mean"] == pytest.approx(ok.sum() / 98)
    assert stats["max"] == 100.0
    # cvar90: mean of the worst ceil(9.8) = 10 values, 91..100.
    assert stats["cvar90"] == pytest.approx(95.5)
    # Linear-interpolation percentile of 98 sorted values: p50 between ranks 49 and 50.
    srt = np.sort(ok)
    assert stats["p50"] == pytest.approx(0.5 * (srt[48] + srt[49]))
    assert stats["p99"] == pytest.approx(srt[96] + 0.03 * (srt[97] - srt[96]))
    # No successful sample: statistics are None, never NaN.
    none = jh.summarize(jh.SweepResult(metrics, np.ones(n, np.int32)))
    assert none["succeeded"] == 0 and none["saturation_fraction"]["mean"] is None


def test_chunk_size_rules():
    opts = jh.SimulationOptions()  # 10,000 steps
    auto = jh.batch.auto_chunk_size
    # On a CPU: a power of two whose state (40 values per sample) fills <= 1/16 of the L2.
    kib = 1024
    assert auto(100_000, opts, itemsize=8, cache_bytes=512 * kib) == 64  # 20 KiB of 32
    assert auto(100_000, opts, itemsize=4, cache_bytes=512 * kib) == 128
    assert auto(100_000, opts, itemsize=8, cache_bytes=2048 * kib) == 256
    assert auto(100_000, opts, itemsize=8, cache_bytes=600 * kib) == 64  # 120 -> 64
    assert auto(100_000, opts, itemsize=8, cache_bytes=1) == jh.batch._chunks.MIN_CHUNK_SIZE
    assert auto(100_000, opts, itemsize=4, cache_bytes=2**40) == jh.batch._chunks.MAX_CHUNK_SIZE
    c = auto(100_000, opts, itemsize=8)  # this host's cache
    assert (
        c & (c - 1) == 0 and jh.batch._chunks.MIN_CHUNK_SIZE <= c <= jh.batch._chunks.MAX_CHUNK_SIZE
    )
    assert auto(100_000, opts, itemsize=4) >= c
    assert jh.batch._chunks.l2_cache_bytes() > 0
    # A small memory budget wins over the cache rule.
    small = auto(100_000, opts, budget_bytes=64 * 1024 * 40, cache_bytes=2**40)
    assert small == 32
    assert auto(5, opts) == 5
    assert auto(5, opts, devices=2) == 3  # per device
    assert auto(100_000, opts, devices=3) == c
    with pytest.raises(ValueError, match="chunk_size"):
        jh.run_sweep(jh.batch.nominal_scenario(NOMINAL, 2), GAINS, options=OPTIONS, chunk_size=0)


SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jaxhydro as jh
    import jaxhydro.batch._sweep as sweep_module

    seen = []
    to_host = sweep_module._to_host
    def spy(x):
        seen.append(len(x.sharding.device_set))
        return to_host(x)
    sweep_module._to_host = spy

    plant = jh.load_axis("bucket")
    gains = jh.design_gains(plant)
    # Substeps in a loop: the same arithmetic as unrolled, a program that compiles faster.
    options = jh.SimulationOptions(duration=0.4, metric_start=0.1, unroll_substeps=False)
    scen = jh.sample_scenarios(jax.random.key(5), plant, 7)
    single = jh.run_sweep(scen, gains, options=options, chunk_size=4)
    single_devices = sorted(set(seen)); seen.clear()
    # 4 samples per device: one call of 8 (7 + 1 padding) split over the two devices.
    multi = jh.run_sweep(scen, gains, options=options, chunk_size=4, sharded=True)
    out = {
        "devices": len(jax.devices()),
        "single_devices": single_devices,
        "sharded_devices": sorted(set(seen)),
        "single": [np.asarray(getattr(single.metrics, k)).tolist() for k in jh.loop.METRIC_NAMES],
        "multi": [np.asarray(getattr(multi.metrics, k)).tolist() for k in jh.loop.METRIC_NAMES],
        "status": [single.status.tolist(), multi.status.tolist()],
    }
    json.dump(out, sys.stdout)
    """
)


@pytest.mark.slow
def test_sharded_equals_single_device():
    out = run_json(SHARDED_SCRIPT, devices=2, timeout=300)
    assert out["devices"] == 2
    assert out["single_devices"] == [1] and out["sharded_devices"] == [2]
    assert out["status"][0] == out["status"][1] == [0] * 7
    single, multi = np.asarray(out["single"]), np.asarray(out["multi"])
    assert single.shape == (len(jh.loop.METRIC_NAMES), 7)
    # Identical up to the last bit of the final sum/count division (see jaxhydro.batch._sweep):
    # XLA computes it as x * (1/count) on one device and as x / count when partitioned.
    np.testing.assert_array_max_ulp(multi, single, maxulp=1)
    assert np.mean(multi == single) > 0.8


@pytest.mark.slow
def test_robustness_cli_smoke(tmp_path, capsys):
    from experiments import robustness

    gains_file = tmp_path / "gains.json"
    gains_file.write_text(json.dumps(jh.control.gains_to_dict(GAINS)))
    out = tmp_path / "out"
    argv = ["--axis", "bucket", "--samples", "6", "--duration", "1.2", "--seed", "3"]
    argv += ["--gains", str(gains_file), "--out", str(out), "--worst", "2", "--no-progress"]
    assert robustness.main(argv) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    # Terminal summary: absolute values with the CVaR90, and the ratio explained.
    cvar_mm = summary["rms_position_error_m"]["cvar90"] * 1e3
    assert f"CVaR90 (mean of the worst 10 %) {cvar_mm:.4g}" in printed
    assert "RMS position error [mm]: nominal plant" in printed
    assert "CVaR90 / nominal RMS position error =" in printed and "1 = no degradation" in printed
    # report.md: the CVaR90 of the RMS position error in mm, and the plots.
    report = (out / "report.md").read_text()
    row = next(line for line in report.splitlines() if line.startswith("| RMS position error"))
    assert row.split("|")[-2].strip() == f"{cvar_mm:.4g}"
    assert all(f"]({name})" in report for name in robustness.FIGURES)
    assert (out / ".jaxhydro-run.json").exists()
    assert all((p.stat().st_mode & 0o777) == 0o644 for p in out.iterdir())
    assert summary["samples"] == 6
    assert summary["failed"]["count"] + summary["succeeded"] == 6
    for name in ("rms_position_error_m", "rms_force_error_N", "saturation_fraction"):
        assert set(summary[name]) == {"mean", "p50", "p95", "p99", "max", "cvar90"}
    assert summary["config"]["seed"] == 3 and summary["config"]["dtype"] == "float64"
    data = np.load(out / "samples.npz")
    assert data["rms_position_error_m"].shape == (6,)
    assert set(jh.default_uncertainty().names) <= {
        k.removeprefix("param_") for k in data.files if k.startswith("param_")
    }
    # The summary agrees with the per-sample file (mean over the successful samples).
    ok = data["status"] == 0
    assert summary["rms_position_error_m"]["mean"] == pytest.approx(
        data["rms_position_error_m"][ok].mean(), rel=1e-12
    )
    # Same seed -> the same samples as the library call.
    scen = jh.sample_scenarios(jax.random.key(3), NOMINAL, 6)
    np.testing.assert_array_equal(data["param_mass"], np.asarray(scen.plant.mass))
    # Re-simulated worst samples (with trajectories) reproduce their sweep metrics.
    rms = data["rms_position_error_m"]
    assert [w["index"] for w in summary["worst"]] == list(np.argsort(rms)[::-1][:2])
    for w in summary["worst"]:
        assert w["resimulated_rms_position_error_m"] == pytest.approx(rms[w["index"]], rel=1e-12)
    assert len(summary["worst"]) == 2
    assert summary["nominal"]["status"] == "ok"
    csv = (out / "samples.csv").read_text().splitlines()
    assert len(csv) == 7 and csv[0].startswith("index,status,reason,")
    # Absolute SI values beside the factors the plots show.
    header = csv[0].split(",")
    first = dict(zip(header, csv[1].split(","), strict=True))
    mass, factor = float(first["mass [kg]"]), float(first["mass / nominal [1]"])
    assert mass == pytest.approx(factor * float(NOMINAL.mass), rel=1e-12)
    assert mass == data["param_mass"][0]
    assert "initial_pressure_cap / (P_S - P_T) [1]" in header
    for name in robustness.FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries
    # A second run into the same directory needs --overwrite (checked before any work).
    with pytest.raises(SystemExit) as err:
        robustness.main(argv)
    assert err.value.code == 2 and "--overwrite" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text()) == summary  # untouched
    # Bad configuration: argparse error naming the field.
    bad = tmp_path / "bad.toml"
    bad.write_text("[uncertainty.mass]\nlo = 2.0\nhi = 1.0\n")
    with pytest.raises(SystemExit):
        robustness.main(["--config", str(bad), "--out", str(out), "--samples", "2"])
    assert "uncertainty.mass.lo" in capsys.readouterr().err
