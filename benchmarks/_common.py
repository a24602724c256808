"""Shared plumbing of the benchmark scripts: worker processes, machine info, markdown output.

Every measurement runs in a fresh worker process (``python -m benchmarks.<script> --worker
SPEC``), because the XLA CPU options and the number of host devices are fixed when JAX
starts, and so that peak memory (``ru_maxrss``) belongs to one configuration.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxhydro.io._files import atomic_write_text as write_atomic  # noqa: F401 (re-export)

REPO = Path(__file__).resolve().parents[1]
RESULT_MARK = "@@BENCH-RESULT@@ "
# Where a benchmark writes its table by default: a run output, never a tracked file (the
# tables in benchmarks/results/ are updated only when --out names them).
OUT_DIR = Path("runs") / "bench"


def default_substeps() -> int:
    """jaxhydro's default RK4 substeps per control period (``SimulationOptions().substeps``)."""
    import jaxhydro as jh

    return jh.SimulationOptions().substeps


def default_out(name: str) -> Path:
    """``runs/bench/<name>.md`` (relative to the working directory)."""
    return OUT_DIR / f"{name}.md"


def check_out_file(parser, path: Path) -> Path:
    """Refuse (``parser.error``: one line, exit 2) an ``--out`` that can not be written,
    before any measurement: a directory, or a place whose nearest existing folder is not
    writable."""
    path = Path(path)
    if path.is_dir():
        parser.error(f"--out: {path} is a directory; name the markdown file to write")
    existing = path.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        parser.error(f"--out: {path}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        parser.error(f"--out: {path}: {existing} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        parser.error(f"--out: {path} is not writable")
    return path


def int_list(parser, name: str, text: str, minimum: int = 1) -> list[int]:
    """``"1,64,1e3"`` -> ``[1, 64, 1000]``; ``parser.error`` naming ``name`` otherwise."""
    from jaxhydro.io._cli import count_arg

    out = []
    for part in text.split(","):
        try:
            value = count_arg(part.strip())
        except Exception as err:  # argparse.ArgumentTypeError
            parser.error(f"{name}: {err}")
        if value < minimum:
            parser.error(f"{name}: must be >= {minimum}, got {part!r}")
        out.append(value)
    return out


def positive_float(parser, name: str, value: float | None) -> None:
    """``parser.error`` unless ``value`` is ``None`` or a finite number > 0."""
    import math

    if value is not None and not (math.isfinite(value) and value > 0):
        parser.error(f"{name}: must be a finite number > 0, got {value!r}")


def run_workers(module: str, specs: list[dict], timeout: float) -> list[dict]:
    """Run ``python -m module --worker <json list>`` once; returns one result per spec.

    A failed worker gives results with an ``"error"`` entry instead of raising, so one bad
    configuration does not lose the others' numbers.
    """
    cmd = [sys.executable, "-m", module, "--worker", json.dumps(specs)]
    try:
        proc = subprocess.run(
            cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, check=False
        )
    except subprocess.TimeoutExpired:
        return [dict(spec, error=f"worker timed out after {timeout:.0f} s") for spec in specs]
    results = [
        json.loads(line[len(RESULT_MARK) :])
        for line in proc.stdout.splitlines()
        if line.startswith(RESULT_MARK)
    ]
    if proc.returncode != 0 or len(results) != len(specs):
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        error = f"worker exit {proc.returncode}: " + " | ".join(tail)
        done = {json.dumps(r.get("spec"), sort_keys=True) for r in results}
        results += [
            dict(spec=spec, error=error)
            for spec in specs
            if json.dumps(spec, sort_keys=True) not in done
        ]
    return results


def emit(result: dict) -> None:
    """Worker side: print one result line for :func:`run_workers`."""
    print(RESULT_MARK + json.dumps(result), flush=True)


def rss_mb() -> float:
    """Current resident set size of this process [MB] (Linux), else NaN."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far [MB] (``ru_maxrss``)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024 if sys.platform != "darwin" else peak / 2**20


# JAX's own compile-time events (tracing, lowering, XLA compilation), summed per call.
_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_compile_seconds = [0.0, False]


def _on_event(name, seconds, **kwargs):
    if name in _COMPILE_EVENTS:
        _compile_seconds[0] += seconds


def timed(fn, repeats: int):
    """``(first wall, [wall], [cpu], compile)``: a first call (compile + run), ``repeats`` more.

    ``compile`` [s] is what JAX reports spending on tracing, lowering and XLA compilation
    during the first call (``jax.monitoring`` events), independent of run-time noise.
    """
    import jax

    if not _compile_seconds[1]:
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        _compile_seconds[1] = True
    before = _compile_seconds[0]
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    compile_s = _compile_seconds[0] - before
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return first, walls, cpus, compile_s


def machine_info() -> dict:
    import jax  # the parent process never starts JAX's backend

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    return {
        "cpu": cpu,
        "cores": cores,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "user_xla_flags": os.environ.get("XLA_FLAGS", ""),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def load_average() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def fmt(x, spec: str = ".3g") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and x != x:
        return "-"
    return format(x, spec)


def write_report(
    out: Path, title: str, command: str, body: list[str], errors: list[str] | None = None
) -> int:
    """Write and print a benchmark's markdown report; returns the exit code (1 on errors).

    ``body``: the paragraphs and tables between the command line and the machine line.
    """
    lines = [f"# {title}", "", f"Command: `{command}`", "", *body, ""]
    lines.append(f"Machine: {machine_info()}; load average {load_average()}.")
    if errors:
        lines += ["", "Errors: " + "; ".join(errors)]
    text = "\n".join(lines) + "\n"
    write_atomic(out, text)
    print(text)
    return 0 if not errors else 1


def parse_dtypes(text: str) -> list[str] | None:
    """``--dtypes`` as a list; None (after printing the error) for one that is not float32 or
    float64."""
    dtypes = text.split(",")
    for d in dtypes:
        if d not in ("float32", "float64"):
            print(f"error: --dtypes: unknown dtype {d!r}", file=sys.stderr)
            return None
    return dtypes


def checkout_baseline(rev: str | None) -> tuple[Path | None, Path | None] | None:
    """A detached ``git worktree`` of ``rev`` (the "previous code" of a comparison) in a
    temporary folder: ``(folder, checkout)``; ``(None, None)`` without a revision; None (after
    printing git's error) for a revision git does not know. Undo with
    :func:`remove_baseline`."""
    if not rev:
        return None, None
    tmp = Path(tempfile.mkdtemp(prefix="jaxhydro-baseline-"))
    path = tmp / "src"
    cmd = ["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(path), rev]
    try:
        subprocess.run(cmd, check=True, capture_output=True)
    except subprocess.CalledProcessError as err:
        print(f"error: --baseline-rev: {err.stderr.decode().strip()}", file=sys.stderr)
        return None
    return tmp, path


def remove_baseline(path: Path | None) -> None:
    """Remove a checkout of :func:`checkout_baseline` (nothing for None)."""
    if path is not None:
        cmd = ["git", "-C", str(REPO), "worktree", "remove", "--force", str(path)]
        subprocess.run(cmd, check=False, capture_output=True)
        shutil.rmtree(path.parent, ignore_errors=True)
