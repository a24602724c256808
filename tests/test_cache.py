"""The persistent compilation cache of the CLIs (jaxhydro.io._cache)."""

import os

import pytest
from _host_devices import run_json

import jaxhydro as jh
from jaxhydro.io import _cache as _cache

# One short closed-loop run, jitted; prints its metrics' exact bits, the cache hits and the
# cache directory's entries. Run in a fresh process (the cache is process-wide JAX state).
_SCRIPT = r"""
import json, sys
import jax
import numpy as np
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None
)
import jaxhydro as jh
info = jh.io.configure_compilation_cache(sys.argv[1], min_compile_time_s=0.0)
jax.config.update("jax_enable_x64", True)
if sys.argv[2] == "loop":
    plant = jh.load_axis("bucket")
    gains = jh.design_gains(plant)
    opts = jh.SimulationOptions(duration=0.2, metric_start=0.05)
    run = jax.jit(lambda g: jh.simulate(plant, g, options=opts, save_trajectory=False).metrics)
    m = run(gains)
else:  # a small program: where the cache goes, not what it holds, is checked
    m = jax.jit(lambda x: jax.numpy.cumsum(jax.numpy.sin(x)))(jax.numpy.arange(8.0))
bits = [np.asarray(x).tobytes().hex() for x in jax.tree.leaves(m)]
print(json.dumps({"info": info, "bits": bits, "hits": len(hits)}))
"""


def _run(cache_dir, env_extra=None, program="loop"):
    env = dict(os.environ)
    env.pop("JAXHYDRO_COMPILATION_CACHE", None)  # conftest turns it off for the other tests
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.update(env_extra or {})
    return run_json(_SCRIPT, devices=1, args=(cache_dir, program), env=env)


@pytest.mark.slow
def test_second_run_loads_from_the_cache_with_identical_results(tmp_path):
    cache = tmp_path / "xla"
    first = _run(cache)
    assert first["info"] == {"enabled": True, "dir": str(cache), "source": "jaxhydro default"}
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "nothing was written to the cache"
    second = _run(cache)
    # Programs compiled in the first run came from disk (the first run may already hit
    # entries it wrote itself, where two calls lower to the same program).
    assert second["hits"] > first["hits"]
    assert second["bits"] == first["bits"]  # bit for bit
    assert sorted(p.name for p in cache.iterdir()) == entries  # nothing new to compile


def test_disabled_by_environment_writes_nothing(tmp_path):
    cache = tmp_path / "xla"
    out = _run(cache, {"JAXHYDRO_COMPILATION_CACHE": "0"}, program="small")
    assert out["info"]["enabled"] is False
    assert "JAXHYDRO_COMPILATION_CACHE" in out["info"]["source"]
    assert not cache.exists()


def test_user_jax_cache_dir_is_kept(tmp_path):
    mine = tmp_path / "mine"
    out = _run(tmp_path / "xla", {"JAX_COMPILATION_CACHE_DIR": str(mine)}, program="small")
    assert out["info"]["dir"] == str(mine)
    assert out["info"]["source"].startswith("user")
    assert not (tmp_path / "xla").exists()


@pytest.fixture
def no_session_cache():
    """This process's JAX cache setting cleared (conftest points it at the session's cache):
    ``configure_compilation_cache`` keeps a directory already set, as it must for a user's."""
    import jax

    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    yield
    jax.config.update("jax_compilation_cache_dir", saved)


@pytest.mark.usefixtures("no_session_cache")
def test_enable_false_and_environment_switch(monkeypatch, tmp_path):
    # Neither touches the JAX configuration, so they can run in this process.
    assert jh.io.configure_compilation_cache(tmp_path / "a", enable=False)["enabled"] is False
    monkeypatch.setenv("JAXHYDRO_COMPILATION_CACHE", "off")
    assert jh.io.configure_compilation_cache(tmp_path / "b")["enabled"] is False
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.usefixtures("no_session_cache")
def test_uncreatable_directory_warns_and_disables(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXHYDRO_COMPILATION_CACHE", raising=False)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.warns(RuntimeWarning, match="compilation cache disabled"):
        info = jh.io.configure_compilation_cache(blocker / "xla")
    assert info["enabled"] is False


def test_default_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXHYDRO_CACHE_DIR", str(tmp_path / "c"))
    assert _cache.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("JAXHYDRO_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cache.default_cache_dir() == tmp_path / "xdg" / "jaxhydro" / "xla"


@pytest.mark.parametrize("kwargs", [{"min_compile_time_s": -1.0}, {"max_bytes": 0}])
def test_bad_arguments(kwargs, tmp_path):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        jh.io.configure_compilation_cache(tmp_path, **kwargs)


def test_tuning_cli_has_the_switch():
    from tuning.optimize import build_parser

    parser = build_parser()
    assert parser.parse_args(["--axis", "bucket", "--no-compile-cache"]).no_compile_cache
    assert not parser.parse_args(["--axis", "bucket"]).no_compile_cache
    assert "--no-compile-cache" in parser.format_help()


@pytest.mark.slow
def test_training_programs_are_the_same_for_every_seed():
    # A seed-dependent constant in the compiled step (the minibatch key or the chattering
    # limit closed over) would
    # give every seed its own cache entry: a later run would compile everything again.
    import jax
    import jax.numpy as jnp
    from test_tuning import TINY

    import tuning
    from tuning._cmaes import make_population_loss
    from tuning._steps import make_optimizer, make_update

    texts = []
    for seed in (0, 1):
        setup = tuning.make_setup(tuning.config_from_dict(dict(TINY, seed=seed)))
        theta = setup.param.init(setup.dtype)
        trainable, fixed = setup.param.partition(theta)
        optimizer, _ = make_optimizer(setup.config)
        with jax.numpy_dtype_promotion("standard"):
            state = optimizer.init(trainable)
        update = make_update(setup, optimizer)
        step, scale = jnp.asarray(0), jnp.asarray(1.0, setup.dtype)
        args = (trainable, fixed, state, setup.pool, step, scale, update.bound)
        pop = make_population_loss(setup)
        vectors = jnp.zeros((2, len(setup.param.trainable)), setup.dtype)
        pop_args = (vectors, setup.pool, jnp.asarray(0), pop.bound)
        texts.append((update.jitted.lower(*args).as_text(), pop.jitted.lower(*pop_args).as_text()))
    assert texts[0][0] == texts[1][0]
    assert texts[0][1] == texts[1][1]


def test_the_test_session_shares_one_fresh_cache():
    """conftest: this process and its subprocesses use the session's own directory."""
    import tempfile
    from pathlib import Path

    import jax

    if _cache.switched_off("JAXHYDRO_TEST_COMPILATION_CACHE"):
        pytest.skip("the session cache is turned off")
    session = os.environ["JAXHYDRO_TEST_SESSION_CACHE_DIR"]
    assert jax.config.jax_compilation_cache_dir == session
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == session  # what subprocesses inherit
    assert Path(session).parent == Path(tempfile.gettempdir())
    assert Path(session).name.startswith("jaxhydro-test-xla-")
    assert Path(session).is_dir()
