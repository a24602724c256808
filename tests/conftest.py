"""Test configuration: float64 everywhere, and no silent dtype or rank promotion.

One persistent XLA compilation cache per test session
----------------------------------------------------
Compiling dominates the suite's time (a training step's gradient through the closed loop
takes 15-50 s of XLA compilation on a 2-core CPU, ``JAX_LOG_COMPILES=1``), and the same
programs compile in several processes: the two xdist workers, the CLI and notebook
subprocesses the tests start. The session's first process (the xdist controller, or the only
process with ``-n 0``) makes an empty directory; every process of the session, and every
subprocess (through ``JAX_COMPILATION_CACHE_DIR``, which they inherit), stores and loads its
compiled programs there; the controller deletes it at the end. So every program is still
compiled by this session (nothing comes from an earlier run or from the user's own cache,
``~/.cache/jaxhydro``), and results are bit-identical with and without the cache (JAX keys
entries by program, versions, flags and devices; ``tests/test_cache.py``).
``JAXHYDRO_TEST_COMPILATION_CACHE=0`` turns it off (each process compiles everything itself).
tests/test_cache.py and the tuning benchmark's runs use their own cache directories.

Two tiers
---------
The README's test command (what CI runs) skips the **slow tier**: end-to-end runs, most of
whose parts have a test of their own in the default tier. They are the quick modes of the
benchmark and experiment scripts that regenerate the README's tables, the training step split
over two host devices, the worst-case search under sampled tasks, the notebooks
(the paper reproduction, sensitivity, the tuning walkthrough, scaling, identification) and
the documentation build. Each compiles its own training or sweep programs, most in a
subprocess or a notebook kernel. ``--slow`` runs them
too (the whole suite), ``--slow -m slow`` only them. A test joins the tier by
``@pytest.mark.slow``, a notebook by ``SLOW_NOTEBOOKS``.

What only the slow tier checks (run it before a change to these lands):
- that each benchmark and experiment script runs end to end and writes its table; the
  benchmarks' other checks (tables rebuilt from run folders, reuse of a CMA-ES run, argument
  checks, help text; the sweep and simulate benchmarks' user errors are in the default
  tier's CLI error test, test_cli_errors.py);
- the tuner's training step on two host devices: the single-device costs and gradients, and
  one compile of the update step;
- the worst-case CLI's report (its error paths are in the default tier);
- the arm's gradients: of an open-loop trajectory loss and of the closed loop's tracking
  error against central differences, reverse mode against forward mode (the single axis's
  gradient checks are in the default tier);
- the arm with stick and bucket locked against the single-axis model over a closed loop and a
  1 mm open-loop motion (the reduction of the arm's vector field at random states is in the
  default tier);
- the tuner's whole loss (barrier and sliding penalty on, a failed plant masked) against
  central differences, forward against reverse mode (the closed loop's gain gradients against
  central differences are in the default tier, test_gradients.py);
- the tuning CLI interrupted and resumed, and ``--overwrite``, and its final worst-case
  check inside a run (one CLI run without the check, its outputs and its refusals are in the
  default tier; the search itself too, test_worst_case.py); the CMA-ES baseline's run,
  budget and resume; the early phase's minibatch sizes and the learning curve's plants in a
  run (the schedule itself is in the default tier); the paired acceptance test undoing steps
  in a run (its decision functions are in the default tier, test_tuning_transforms.py);
- a tuning run with the CLI's worker thread against one without it, bit for bit (the worker's
  ordering, errors and compile-ahead are in the default tier, and the default tier's CLI run
  uses the worker);
- the training programs' text being the same for every seed; the forward sweep sharded over
  two host devices against one device;
- sweeps over uncertain arms: chunked against a loop of ``simulate_arm``, a NaN arm flagged
  alone, progress (the sampling of uncertain arms and the sweep's refusals are in the default
  tier);
- the arm's closed loop under a tip load: a constant one against the constant force, the soil
  pushing a descending tip back (the tip loads' force laws are in the default tier);
- the arm's closed loop following a bucket-tip path (the path's inverse kinematics, its
  exact derivatives and its workspace checks are in the default tier), and the arm
  experiment's dig cycle in the air and in two soils (its refusals are in the default tier);
- the integrators that are not the default: the impact gradient through ``solver="etdrk4p"``,
  RK4 with projected stages (``"rk4p"``) against the independent reference on every open-loop
  case and its smaller valve-step error, the exponential step's stability at the stiffest
  corner and its reduction to RK4 without a stiff part, ``integrator="diffeqsolve"`` against
  the default's steps (the default's accuracy on every case, its impact gradient and the
  exponential weights are in the default tier);
- the notebooks as documents that run (their API paths: test_paper_simulation.py,
  test_gradients.py, test_tuning.py, test_sweep.py and test_estimation.py);
- ``mkdocs build --strict`` and the rendered API pages (the docs' links, cited files, API
  names and headings are checked in the default tier, test_docs.py), and the extension example
  of docs/simulation.md (the same kinds of component: test_components.py);
- the sensor noise's Box-Muller transform over every value of its two 23-bit fields (every
  61st value and random words in the default tier);
- a second process loading the compilation cache with identical results (the cache's
  switches and directories are in the default tier, test_cache.py).
"""

import os
import shutil
import tempfile

# XLA's backend (LLVM) optimisation level 0 for the session and its subprocesses, set before
# JAX starts: the tests' programs run for milliseconds and compile for seconds, and at level 0
# the code generation, most of the compile time, takes about a quarter less CPU time. The
# programs are the same HLO (XLA's own passes still run), only machine code is less optimised;
# no fast-math either way, so results agree to rounding. ``JAXHYDRO_TEST_XLA_OPTIMIZATION=
# default`` keeps XLA's default level, as does a level set in the user's own ``XLA_FLAGS``.
_OPT_SWITCH_ENV = "JAXHYDRO_TEST_XLA_OPTIMIZATION"
_OPT_FLAG = "--xla_backend_optimization_level"
if os.environ.get(_OPT_SWITCH_ENV, "0") != "default" and _OPT_FLAG not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_OPT_FLAG}=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from jaxhydro.io._cache import switched_off  # noqa: E402

_SESSION_DIR_ENV = "JAXHYDRO_TEST_SESSION_CACHE_DIR"  # set by the session's first process
_SWITCH_ENV = "JAXHYDRO_TEST_COMPILATION_CACHE"  # "0": no cache in the tests
# Every program is stored, down to single eager operations: the two workers and the
# subprocesses compile many of the same small ones.
_MIN_COMPILE_TIME_S = "0"


# Notebooks of the slow tier (nbmake items have no decorator): their API paths are tested in
# test_paper_simulation.py, test_gradients.py, test_tuning.py, test_sweep.py and
# test_estimation.py.
SLOW_NOTEBOOKS = frozenset(
    {
        "01_paper_reproduction.ipynb",
        "02_sensitivity.ipynb",
        "03_tuning_walkthrough.ipynb",
        "04_scaling.ipynb",
        "05_identification.ipynb",
    }
)


def pytest_addoption(parser):
    parser.addoption(
        "--slow",
        action="store_true",
        default=False,
        help="also run the slow tier (end-to-end runs, benchmark quick modes, notebooks)",
    )


def pytest_collection_modifyitems(config, items):
    missing = SLOW_NOTEBOOKS - {p.name for p in (config.rootpath / "notebooks").glob("*.ipynb")}
    if missing:  # a renamed notebook would otherwise leave the slow tier unnoticed
        raise pytest.UsageError(f"SLOW_NOTEBOOKS names no notebook: {sorted(missing)}")
    for item in items:
        if item.path.suffix == ".ipynb" and item.path.name in SLOW_NOTEBOOKS:
            item.add_marker(pytest.mark.slow)
    if config.getoption("--slow"):
        return
    skip = pytest.mark.skip(reason="slow tier: run with --slow (tests/conftest.py)")
    for item in items:
        if item.get_closest_marker("slow") is not None:
            item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: the slow tier, skipped unless --slow is given (tests/conftest.py)"
    )
    if switched_off(_SWITCH_ENV):
        # The CLIs' own cache off too: tests and their subprocesses compile what they test.
        os.environ["JAXHYDRO_COMPILATION_CACHE"] = "0"
        return
    path = os.environ.get(_SESSION_DIR_ENV)
    if path is None:  # the session's first process: xdist workers inherit the variable
        path = tempfile.mkdtemp(prefix="jaxhydro-test-xla-")
        os.environ[_SESSION_DIR_ENV] = path
        config.jaxhydro_session_cache_owner = path
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path  # subprocesses (CLIs, notebooks, scripts)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = _MIN_COMPILE_TIME_S
    os.environ.pop("JAXHYDRO_COMPILATION_CACHE", None)
    jax.config.update("jax_compilation_cache_dir", path)  # this process
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(_MIN_COMPILE_TIME_S))


def pytest_unconfigure(config):
    path = getattr(config, "jaxhydro_session_cache_owner", None)
    if path is not None:
        shutil.rmtree(path, ignore_errors=True)


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
