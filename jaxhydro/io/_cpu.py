"""XLA CPU settings that make the closed loop fast, applied before JAX starts its backend.

Process-wide settings that matter on a CPU (see docs/design.md, CPU settings):

- **Small while loops as one kernel.** XLA:CPU runs each iteration of a ``while`` loop (our
  ``lax.scan`` over 10,000 control periods) as a sequence of separately dispatched kernels
  unless the loop is "small"; the byte threshold of that test,
  ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default), is passed through
  ``--xla_backend_extra_options``. Raising it compiles the whole scan into one kernel, so
  neither single runs nor batched sweeps pay the thread pool's per-kernel dispatch and spin
  overhead.
- **Multi-output fusion (opt-in, forward-only work).** By default XLA:CPU fuses a cheap
  elementwise producer into each of its consumers, computing it once per consumer: in the
  unrolled Runge-Kutta stages of a sweep (each stage's rates feed the next stage and the
  step's final combination) the compiled loop body holds several times the multiplications
  and additions that one evaluation of each stage needs. The backend option
  ``xla_cpu_use_multi_output_fusion`` runs XLA's multi-output fusion pass, which fuses such a
  producer once with its consumers into one kernel with several outputs: faster forward
  sweeps, much slower reverse-mode gradients. The option holds for every program of the
  process: off by default, for processes that only run forward sweeps.
- **One host device per core.** ``jax_num_cpu_devices`` (the
  ``--xla_force_host_platform_device_count`` flag) splits the CPU into devices, so that a
  sweep sharded over ``jax.devices()`` (``run_sweep(..., sharded=True)``) uses every core.

All are read once, when JAX initialises its backend (the first computation or
``jax.devices()`` call), so :func:`configure_cpu` must run before that: command-line entry
points call it first thing in ``main``. A setting the user already made (in ``XLA_FLAGS``,
``JAX_NUM_CPU_DEVICES`` or ``jax.config``) is kept, never overridden, and reported.
"""

from __future__ import annotations

import os
import shlex
import warnings

import jax

SMALL_WHILE_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
# XLA:CPU enables its multi-output fusion pass when this backend option is present (any value).
MULTI_OUTPUT_FUSION_OPTION = "xla_cpu_use_multi_output_fusion"
# Large enough that every loop of a simulation qualifies (the cost model counts the bytes a
# loop touches over all its iterations: ~1e10 for 4096 samples x 10,000 steps).
DEFAULT_SMALL_WHILE_LOOP_BYTES = 10**15
_EXTRA_OPTIONS_FLAG = "--xla_backend_extra_options"
_DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def _user_device_count(tokens: list[str]) -> str | None:
    for tok in tokens:
        if tok.startswith(_DEVICE_COUNT_FLAG + "="):
            return f"XLA_FLAGS {tok}"
    if os.environ.get("JAX_NUM_CPU_DEVICES"):
        return f"JAX_NUM_CPU_DEVICES={os.environ['JAX_NUM_CPU_DEVICES']}"
    if jax.config.jax_num_cpu_devices not in (-1, None):
        return f"jax.config jax_num_cpu_devices={jax.config.jax_num_cpu_devices}"
    return None


def configure_cpu(
    devices: int | str | None = None,
    *,
    small_while_loops: bool = True,
    small_while_loop_bytes: int = DEFAULT_SMALL_WHILE_LOOP_BYTES,
    multi_output_fusion: bool = False,
    warn_if_started: bool = True,
) -> dict:
    """Set the XLA CPU options for fast simulation; call before any JAX computation.

    **Arguments:**

    - ``devices``: number of host CPU devices to create (``"auto"``: one per usable core;
      ``None``: leave JAX's default of one). Only sharded code
      (``run_sweep(..., sharded=True)``) uses more than the first one.
    - ``small_while_loops``: compile whole ``while`` loops (the simulation's scan) as one
      kernel by raising ``xla_cpu_small_while_loop_byte_threshold`` to
      ``small_while_loop_bytes``.
    - ``multi_output_fusion``: pass ``xla_cpu_use_multi_output_fusion`` (module docstring):
      faster forward sweeps, much slower reverse-mode gradients, so only for processes that
      do not differentiate. It changes how XLA groups the arithmetic: results differ from a
      run without it at the rounding level (float64 sweep metrics by ~5e-15 relative).

    A value the user already set in ``XLA_FLAGS`` (or ``JAX_NUM_CPU_DEVICES`` /
    ``jax.config``) wins and is reported under ``"kept"``; nothing the user set is removed.
    If JAX's backend has already started, nothing can change any more: a ``RuntimeWarning``
    says so (unless nothing was requested or ``warn_if_started=False``, as command-line
    entry points pass so that calling their ``main`` from a running session stays quiet) and
    ``"applied"`` is empty.

    Returns ``{"applied": [...], "kept": [...], "xla_flags": str, "backend_started": bool}``.
    """
    if devices == "auto":
        devices = _usable_cores()
    if devices is not None and not (isinstance(devices, int) and devices >= 1):
        raise ValueError(
            f"configure_cpu: devices must be 'auto', None or an int >= 1, got {devices!r}"
        )
    if not (isinstance(small_while_loop_bytes, int) and small_while_loop_bytes >= 0):
        raise ValueError(
            "configure_cpu: small_while_loop_bytes must be an int >= 0, "
            f"got {small_while_loop_bytes!r}"
        )
    flags = os.environ.get("XLA_FLAGS", "")
    tokens = shlex.split(flags)
    applied: list[str] = []
    kept: list[str] = []
    wanted = small_while_loops or multi_output_fusion or devices is not None
    started = _backend_started()
    if started:
        if wanted and warn_if_started:
            warnings.warn(
                "jaxhydro.configure_cpu: JAX's backend is already initialised, so XLA CPU "
                "options can no longer change; call configure_cpu() before the first JAX "
                "computation (settings in effect: XLA_FLAGS="
                f"{flags!r}, devices={len(jax.devices('cpu'))})",
                RuntimeWarning,
                stacklevel=2,
            )
        return {"applied": [], "kept": [], "xla_flags": flags, "backend_started": True}

    new_flags = flags
    options = []
    if small_while_loops:
        options.append((SMALL_WHILE_LOOP_OPTION, f"={small_while_loop_bytes}"))
    if multi_output_fusion:
        options.append((MULTI_OUTPUT_FUSION_OPTION, ""))
    extra = [t for t in tokens if t.startswith(_EXTRA_OPTIONS_FLAG + "=")]
    for name, value in options:
        user_value = next((t for t in extra if name in t), None)
        option = name + value
        if user_value is not None:
            kept.append(f"XLA_FLAGS {user_value}")
        elif extra and extra[-1] in new_flags:
            # Merge into the user's own extra-options list rather than adding a second flag
            # (the later of two such flags would replace the user's options).
            at = new_flags.rindex(extra[-1]) + len(extra[-1])
            new_flags = f"{new_flags[:at]},{option}{new_flags[at:]}"
            extra[-1] = f"{extra[-1]},{option}"
            applied.append(option)
        elif extra:
            kept.append(f"XLA_FLAGS {extra[-1]} (not merged: quoted; add {option} to it)")
        else:
            new_flags = f"{new_flags} {_EXTRA_OPTIONS_FLAG}={option}".strip()
            extra = [f"{_EXTRA_OPTIONS_FLAG}={option}"]
            applied.append(option)
    if devices is not None:
        user = _user_device_count(tokens)
        if user is not None:
            kept.append(user)
        else:
            jax.config.update("jax_num_cpu_devices", devices)
            applied.append(f"jax_num_cpu_devices={devices}")
    if new_flags != flags:
        os.environ["XLA_FLAGS"] = new_flags
    return {"applied": applied, "kept": kept, "xla_flags": new_flags, "backend_started": False}


__all__ = [
    "configure_cpu",
    "DEFAULT_SMALL_WHILE_LOOP_BYTES",
    "MULTI_OUTPUT_FUSION_OPTION",
    "SMALL_WHILE_LOOP_OPTION",
]
