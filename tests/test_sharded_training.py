"""The tuner's training step split over two host devices (subprocess: the device count is
fixed when JAX starts): the same per-plant costs and gradients as on one device, and a run
whose update step compiles once."""

import textwrap

import numpy as np
import pytest
from _host_devices import run_json

SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys, tempfile
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import tuning
    from tuning._steps import minibatch

    config = tuning.config_from_dict(
        {"steps": 3, "batch": 4, "samples_train": 8, "samples_val": 4,
         "early_batch": 0, "early_steps": 0,
         "train_duration_s": 0.4, "train_metric_start_s": 0.1, "val_duration_s": 0.5,
         "val_metric_start_s": 0.1, "val_steps": [], "report_sliding_samples": 1,
         "check_worst_case_starts": 0}  # no worst-case search: not what is tested here
    )
    setup = tuning.make_setup(config)
    sharded = setup.objective
    single = dataclasses.replace(sharded, sharded=False)
    trainable, fixed = setup.param.partition(setup.param.init(setup.dtype))
    batch = minibatch(setup.pool, jax.random.key(3), 0, 4)
    out = {"devices": len(jax.devices()), "objective_sharded": sharded.sharded}
    for name, objective in (("sharded", sharded), ("single", single)):
        # Jitted, as the tuner's update step runs it (run eagerly, the sharded gradient's
        # shard_map took 60 s to trace on a 2-core host, jitted 25 s).
        step = jax.jit(lambda t, f, b, o=objective: o.value_grad_and_costs(t, f, b))
        loss, grad, info, costs = step(trainable, fixed, batch)
        out[name] = {
            "loss": float(loss),
            "grad": [float(g) for g in jax.tree.leaves(grad)],
            "costs": np.asarray(costs.total).tolist(),
        }
    # A whole run: the update step is traced once, and the result is plain arrays.
    run = tuning.run_adam(setup, tempfile.mkdtemp(), progress=False)
    out["trace_count"] = run.trace_count
    # Compiled executables of the update step: one (a second would mean the inputs of
    # the second step came with other shardings than the first's).
    from tuning._setup import _CACHE
    (update,) = [v[1][1] for k, v in _CACHE.items() if k[0] == "adam_update"]
    out["compiled"] = update._cache_size()
    out["theta_devices"] = sorted({len(x.sharding.device_set) for x in jax.tree.leaves(run.theta)})
    json.dump(out, sys.stdout)
    """
)


@pytest.mark.slow
def test_sharded_gradient_equals_single_device_and_the_step_compiles_once():
    out = run_json(SCRIPT, devices=2, timeout=600)
    assert out["devices"] == 2 and out["objective_sharded"] is True
    a, b = out["sharded"], out["single"]
    # Each device runs the single-device program on its block: the same numbers up to the
    # last bits of XLA's reductions.
    np.testing.assert_allclose(a["costs"], b["costs"], rtol=1e-12)
    np.testing.assert_allclose(a["grad"], b["grad"], rtol=1e-9, atol=1e-12)
    assert a["loss"] == np.float64(b["loss"]) or abs(a["loss"] - b["loss"]) <= 1e-12 * abs(
        b["loss"]
    )
    assert np.linalg.norm(b["grad"]) > 0
    assert out["trace_count"] == 1 and out["compiled"] == 1
    assert out["theta_devices"] == [1]
