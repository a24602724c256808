"""jaxhydro.configure_cpu: XLA CPU options set before JAX starts, never over the user's own.

The option takes effect only in a fresh process (JAX reads XLA_FLAGS once), so the checks run
small Python subprocesses (~3 s each, no compilation). One process tries several settings in
turn (each before JAX's backend starts), then starts the backend under the last one.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxhydro as jh

# argv[1]: JSON list of [devices, XLA_FLAGS or None, multi_output_fusion or None]. Each case
# starts from those XLA_FLAGS and JAX's default device count; the last case's settings stay,
# and the device count JAX then starts with is reported with it (each case reports the device
# count it asked JAX for, -1: JAX's default of one).
_PROBE = """
import json, os, sys
import jax
import jaxhydro as jh
out = []
for devices, flags, mof in json.loads(sys.argv[1]):
    if flags is None:
        os.environ.pop("XLA_FLAGS", None)
    else:
        os.environ["XLA_FLAGS"] = flags
    jax.config.update("jax_num_cpu_devices", -1)
    kwargs = {} if mof is None else {"multi_output_fusion": mof}
    info = jh.configure_cpu(devices=devices, **kwargs)
    env = os.environ.get("XLA_FLAGS", "")
    out.append({"info": info, "env": env, "num_cpu_devices": jax.config.jax_num_cpu_devices})
out[-1]["devices"] = jax.device_count()
print(json.dumps(out))
"""


MOF = "xla_cpu_use_multi_output_fusion"


def _run_python(code: str, *args: str, timeout=120):
    """Run ``code`` in a fresh Python without the caller's XLA settings; its last line's JSON."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    out = subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=timeout,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def _probe(*cases):
    """configure_cpu's result and XLA_FLAGS per case (devices, user XLA_FLAGS, fusion)."""
    return _run_python(_PROBE, json.dumps([list(c) for c in cases]))


def test_sets_options_when_user_set_none():
    fused, plain = _probe((2, None, True), (2, None, None))
    option = f"{jh.io._cpu.SMALL_WHILE_LOOP_OPTION}={jh.io._cpu.DEFAULT_SMALL_WHILE_LOOP_BYTES}"
    # multi-output fusion is opt-in (it slows reverse-mode gradients down)
    assert plain["env"] == f"--xla_backend_extra_options={option}"
    assert plain["devices"] == 2
    assert plain["info"]["applied"] == [option, "jax_num_cpu_devices=2"]
    assert plain["info"]["kept"] == []
    assert jh.io._cpu.MULTI_OUTPUT_FUSION_OPTION == MOF
    assert fused["env"] == f"--xla_backend_extra_options={option},{MOF}"
    assert fused["info"]["applied"] == [option, MOF, "jax_num_cpu_devices=2"]


def test_keeps_and_merges_user_flags():
    user = (
        "--xla_force_host_platform_device_count=3 "
        "--xla_backend_extra_options=xla_cpu_disable_loop_unrolling=false"
    )
    user_threshold = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=4096"
    user_both = f"--xla_backend_extra_options={MOF},xla_cpu_small_while_loop_byte_threshold=64"
    untouched, merged, both, r = _probe(
        (None, user_threshold, False),
        (None, user_threshold, True),
        (None, user_both, True),
        (2, user, True),
    )
    assert r["devices"] == 3  # the user's device count wins over devices=2
    option = f"{jh.io._cpu.SMALL_WHILE_LOOP_OPTION}={jh.io._cpu.DEFAULT_SMALL_WHILE_LOOP_BYTES}"
    # merged into the user's own extra-options flag, nothing removed
    assert r["env"] == user + "," + option + "," + MOF
    assert any("device_count=3" in k for k in r["info"]["kept"])

    assert untouched["env"] == user_threshold
    assert untouched["info"]["applied"] == [] and len(untouched["info"]["kept"]) == 1
    assert merged["env"] == user_threshold + "," + MOF  # kept; the fusion merged
    assert merged["info"]["applied"] == [MOF] and len(merged["info"]["kept"]) == 1
    assert both["env"] == user_both
    assert both["info"]["applied"] == [] and len(both["info"]["kept"]) == 2
    # Without devices=, JAX keeps its default of one device.
    assert [r["num_cpu_devices"] for r in (untouched, merged, both)] == [-1, -1, -1]


def test_warns_once_jax_has_started():
    import jax

    jax.devices()  # the test process's backend is running
    before = os.environ.get("XLA_FLAGS")
    with pytest.warns(RuntimeWarning, match="already initialised"):
        info = jh.configure_cpu(devices=2)
    assert info["applied"] == [] and info["backend_started"]
    assert os.environ.get("XLA_FLAGS") == before


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="devices"):
        jh.configure_cpu(devices=0)
    with pytest.raises(ValueError, match="small_while_loop_bytes"):
        jh.configure_cpu(small_while_loop_bytes=-1)


CLI_MODULES = (
    "tuning.optimize",
    "tuning.compare",
    "experiments.worst_case",
    "experiments.identify",
    "experiments.identify_chain",
    "experiments.digging",
    "experiments.robustness",
    "experiments.paper_simulation",
    "benchmarks.bench_tuning",
    "benchmarks.bench_sweep",
    "benchmarks.bench_simulate",
    "benchmarks.bench_throughput",
    "benchmarks.bench_gradient",
    "benchmarks.bench_gpu",
    "benchmarks.bench_train_step",
)


def test_importing_a_cli_does_not_start_jax():
    """Every CLI sets its XLA CPU options (whole scans as one kernel, one host device per core)
    in main(), which works only while JAX's backend has not started: importing the module (as
    ``python -m`` does before main runs) must not start it. TuningConfig() at import time once
    did, and the tuner ran at JAX's defaults on one device, about 3x slower per step."""
    # One process for all: a module that starts the backend when imported does so at its
    # first import, so the check after each top-level import catches it (and names the
    # top-level module whose import it was), as one fresh process per module would.
    code = (
        "import importlib, sys\n"
        "from jax._src import xla_bridge as xb\n"
        "for m in sys.argv[1:]:\n"
        "    importlib.import_module(m)\n"
        "    if xb._backends:\n"
        "        print(m)\n"
        "        break\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, *CLI_MODULES],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    started = proc.stdout.strip()
    assert started == "", f"importing {started} started JAX's backend"


_FUSION_PROBE = """
import json, sys
import jaxhydro as jh
jh.configure_cpu(devices=None, multi_output_fusion=sys.argv[1] == "1")
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
plant = jh.load_axis("bucket")
scen = jh.sample_scenarios(jax.random.key(3), plant, 8)
opts = jh.SimulationOptions(duration=0.4, metric_start=0.1)
r = jh.run_sweep(scen, jh.design_gains(plant), options=opts)
print(json.dumps({"rms": np.asarray(r.metrics.rms_position_error_m).tolist(),
                  "force": np.asarray(r.metrics.rms_force_error_N).tolist(),
                  "status": np.asarray(r.status).tolist()}))
"""


@pytest.mark.slow
def test_multi_output_fusion_changes_rounding_only():
    """The same float64 sweep (8 bucket plants, 0.4 s) with and without XLA's multi-output
    fusion: the same status, metrics equal to rounding (the option regroups the arithmetic,
    it must not change what is computed)."""
    on, off = (_run_python(_FUSION_PROBE, flag, timeout=300) for flag in ("1", "0"))
    assert on["status"] == off["status"] == [0] * 8
    np.testing.assert_allclose(on["rms"], off["rms"], rtol=1e-10)
    np.testing.assert_allclose(on["force"], off["force"], rtol=1e-10)
    assert min(on["rms"]) > 0
