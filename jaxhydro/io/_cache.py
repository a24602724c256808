"""Persistent XLA compilation cache for the command-line tools.

A default tuning run compiles a few large programs (the training step's gradient through a
20 s closed loop, the worst-case search's gradient, the validation sweep); see
docs/design.md, Compilation cache. They depend on the shapes, the dtype and the static
configuration, not on the plant values or the seed, so a second run (another seed, a resumed
run, the benchmark's next seed) can load them from disk.
:func:`configure_compilation_cache` points JAX's persistent compilation cache
(``jax_compilation_cache_dir``) at a per-user directory. JAX keys every entry by the
program, the JAX / jaxlib version, the XLA flags and the devices, so a stale entry is never
used; the results are bit-identical with or without the cache.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import jax

DISABLE_ENV = "JAXHYDRO_COMPILATION_CACHE"  # "0", "off", "false", "no": no cache
DIR_ENV = "JAXHYDRO_CACHE_DIR"  # the directory (default: ~/.cache/jaxhydro/xla)
DEFAULT_MIN_COMPILE_TIME_S = 1.0  # only programs that took this long to compile are stored
DEFAULT_MAX_BYTES = 512 * 2**20  # JAX evicts the least recently used entries beyond this


def switched_off(name: str) -> bool:
    """Whether the environment variable ``name`` turns something off: ``0``, ``off``,
    ``false`` or ``no`` (any case); unset or anything else: on."""
    return os.environ.get(name, "").strip().lower() in ("0", "off", "false", "no")


def default_cache_dir() -> Path:
    """``$JAXHYDRO_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxhydro/xla`` (``~/.cache/...``)."""
    if os.environ.get(DIR_ENV):
        return Path(os.environ[DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxhydro" / "xla"


def configure_compilation_cache(
    path: str | os.PathLike | None = None,
    *,
    enable: bool = True,
    min_compile_time_s: float = DEFAULT_MIN_COMPILE_TIME_S,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> dict:
    """Turn on JAX's persistent compilation cache; call before the first compilation.

    **Arguments:**

    - ``path``: the cache directory (``None``: :func:`default_cache_dir`).
    - ``enable``: ``False`` leaves the cache off (the CLIs' ``--no-compile-cache``); so does
      the environment variable ``JAXHYDRO_COMPILATION_CACHE=0``.
    - ``min_compile_time_s``: programs that compiled faster are not stored [s].
    - ``max_bytes``: size bound of the directory [bytes]; JAX evicts the least recently used
      entries beyond it.

    A cache directory the user already chose (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax.config``) is kept. A directory that can not be created disables the cache with a
    warning instead of failing the run.

    **Returns** ``{"enabled": bool, "dir": str | None, "source": str}``.
    """
    if min_compile_time_s < 0:
        raise ValueError(f"min_compile_time_s must be >= 0, got {min_compile_time_s}")
    if max_bytes == 0 or max_bytes < -1:
        raise ValueError(f"max_bytes must be positive (or -1: unbounded), got {max_bytes}")
    user = jax.config.jax_compilation_cache_dir
    if user:
        return {"enabled": True, "dir": str(user), "source": "user (JAX setting kept)"}
    if not enable:
        return {"enabled": False, "dir": None, "source": "disabled (argument)"}
    if switched_off(DISABLE_ENV):
        return {"enabled": False, "dir": None, "source": f"disabled ({DISABLE_ENV})"}
    where = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        warnings.warn(
            f"compilation cache disabled: cannot create {where} ({err})",
            RuntimeWarning,
            stacklevel=2,
        )
        return {"enabled": False, "dir": None, "source": f"disabled ({err.strerror})"}
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
    return {"enabled": True, "dir": str(where), "source": "jaxhydro default"}
