"""Test configuration: float64 everywhere, and no silent dtype or rank promotion."""

import os

import jax

# The CLIs turn on the persistent compilation cache (jaxhydro._cache); tests, and the CLI
# subprocesses they start (which inherit this), compile what they test.
# tests/test_cache.py turns it on explicitly where it tests it.
os.environ["JAXHYDRO_COMPILATION_CACHE"] = "0"

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
