"""Operations in the compiled loop body of a sweep: the float32 plant field divides once per
evaluation (docstring of :func:`jaxhydro.plant.plant_vector_field`), float64 keeps the
quotients of eqs. 1-3 as written."""

import collections
import re

import jax
import jax.numpy as jnp
import pytest

import jaxhydro as jh
from jaxhydro.batch import _sweep

_CHUNK_FUNCTION = _sweep._chunk_function  # run_sweep's jitted program for one chunk
_SKIP = {"fusion", "get-tuple-element", "parameter", "constant", "tuple", "bitcast", "broadcast"}


def count_ops(text: str) -> collections.Counter:
    """Operations by kind in the one while-loop body of an optimised HLO text, recursing into
    the computations it calls (fusions)."""
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?(%?[\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            cur = m.group(1)
            comps[cur] = []
        elif cur:
            comps[cur].append(line)
    bodies = re.findall(r"body=(%?[\w.\-]+)", text)
    assert len(bodies) == 1, f"expected one while loop, found {len(bodies)}"
    ops = collections.Counter()

    def walk(name):
        for line in comps[name]:
            m = re.search(r"\s([a-z][\w\-]*)\((?:%|\))", line)
            if not m:
                continue
            for callee in re.findall(r"calls=(%?[\w.\-]+)", line):
                walk(callee)
            if m.group(1) not in _SKIP:
                ops[m.group(1)] += 1

    walk(bodies[0])
    return ops


def _loop_body_ops(dtype, monkeypatch) -> collections.Counter:
    """Operations per control step and sample of run_sweep's chunk program (bucket, default
    box with noise, 128 samples, RK4 x 1)."""
    plant = jh.load_axis("bucket")
    scen = jh.sample_scenarios(jax.random.key(0), plant, 128).astype(jnp.dtype(dtype))
    opts = jh.SimulationOptions(duration=0.2, metric_start=0.1, substeps=1)
    text = {}

    def capture(*a, **k):
        fn = _CHUNK_FUNCTION(*a, **k)

        def call(*args):
            text["hlo"] = fn.lower(*args).compile().as_text()
            return fn(*args)

        return call

    monkeypatch.setattr(_sweep, "_chunk_function", capture)
    jh.run_sweep(scen, jh.design_gains(plant), options=opts, chunk_size=128)
    return count_ops(text["hlo"])


@pytest.mark.slow
def test_float32_plant_field_divides_once_per_evaluation(monkeypatch):
    """Eqs. 1-3 as written divide 7 times per evaluation of the plant's field (1/m, v/v_s,
    v/v_eps, beta/V1, beta/V2, two roots); folded in float32, once: at RK4 x 1 (4 evaluations
    per step) float32's loop body holds 6 x 4 divisions fewer than float64's."""
    f32 = _loop_body_ops("float32", monkeypatch)
    f64 = _loop_body_ops("float64", monkeypatch)
    assert f64["divide"] - f32["divide"] == 6 * 4
