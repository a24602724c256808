"""User errors of the command-line tools: one line naming the argument, exit 2, no traceback.

Subprocess runs (the real CLI, as a user meets it) of a representative set, started together
so that their JAX imports overlap; in-process runs of more cases (``main`` raises
``SystemExit(2)``). None of these simulates anything: every error is refused before any work,
and nothing is written.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import paper_simulation, robustness
from jaxhydro.io._cli import Progress, check_memory, count_arg, sweep_memory_bytes

REPO = Path(__file__).resolve().parents[1]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _cases(tmp: Path) -> list[tuple[list[str], str]]:
    """(argv after ``python -m``, text the error line must contain)."""
    taken = tmp / "taken"
    taken.mkdir()
    _write(taken / "summary.json", "{}")
    mass0 = _write(tmp / "mass0.toml", "[uncertainty.mass]\nlo = 0.0\nhi = 0.0\n")
    return [
        (["experiments.robustness", "--config", str(mass0)], "uncertainty.mass.lo"),
        (["experiments.robustness", "--samples", "1000000000000"], "--samples"),
        (["experiments.robustness", "--duration", "1e9"], "--duration"),
        (["experiments.robustness", "--out", str(taken)], "--overwrite"),
        (["experiments.paper_simulation", "--duration", "1e9"], "--duration"),
        (["benchmarks.bench_sweep", "--sizes", "10**12"], "--sizes"),
        (["benchmarks.bench_sweep", "--sizes", "1,x"], "--sizes"),
        (["benchmarks.bench_sweep", "--sizes", "1000000000000"], "--sizes"),
        (["benchmarks.bench_sweep", "--dtypes", "float16"], "--dtypes"),
        (["benchmarks.bench_sweep", "--duration", "-1"], "--duration"),
        (["benchmarks.bench_sweep", "--devices", "two"], "--devices"),
        (["benchmarks.bench_sweep", "--quick", "--out", str(tmp)], f"--out: {tmp} is a directory"),
        (["benchmarks.bench_simulate", "--duration", "1e9"], "--duration"),
        (["benchmarks.bench_simulate", "--xla", "maybe"], "--xla"),
        (["benchmarks.bench_simulate", "--repeats", "0"], "--repeats"),
        (["experiments.identify_chain", "--steps", "0"], "--steps"),
        (["experiments.identify_chain", "--out", str(taken)], "--overwrite"),
    ]


# Runs each case's ``main(argv)`` in one Python process started from the repository root
# (benchmarks are not importable from the tests): (exit code, stderr, stdout) per case.
_ALL_IN_ONE_PROCESS = """
import contextlib, importlib, io, json, sys
results = []
for module, *argv in json.loads(sys.argv[1]):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = importlib.import_module(module).main(argv)
        except SystemExit as exit:
            code = exit.code
    results.append([code, err.getvalue(), out.getvalue()])
print(json.dumps(results))
"""


def _check_error(argv, expected, code, stderr, stdout):
    assert code == 2, (argv, stderr)
    assert "Traceback" not in stderr, (argv, stderr)
    error = [line for line in stderr.splitlines() if ": error: " in line]
    assert len(error) == 1, (argv, stderr)
    assert expected in error[0], (argv, error[0])
    assert stdout == ""


def test_cli_user_errors_by_subprocess(tmp_path):
    cases = _cases(tmp_path)
    out = tmp_path / "out"  # the default output directories must not be created either
    argvs = [argv + (["--out", str(out)] if "--out" not in argv else []) for argv, _ in cases]
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"}
    # The real command line (as a user meets it) for the first case of each CLI, started
    # together so that their imports overlap; every case through main() in one more process.
    first = {}
    for i, argv in enumerate(argvs):
        first.setdefault(argv[0], i)
    procs = {
        i: subprocess.Popen(
            [sys.executable, "-m", *argvs[i]],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in first.values()
    }
    together = subprocess.Popen(
        [sys.executable, "-c", _ALL_IN_ONE_PROCESS, json.dumps(argvs)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    for i, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        _check_error(argvs[i], cases[i][1], proc.returncode, stderr, stdout)
    stdout, stderr = together.communicate(timeout=300)
    assert together.returncode == 0, stderr
    results = json.loads(stdout)
    assert len(results) == len(cases)
    for (argv, expected), (code, err, printed) in zip(cases, results, strict=True):
        _check_error(argv, expected, code, err, printed)
    assert not out.exists()
    assert not (tmp_path / "runs").exists()


def _in_process(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines and ": error: " in lines[-1]
    return lines[-1]


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ("[uncertainty.stribeck_ratio]\nlo = 0.5\nhi = 0.9\n", "uncertainty.stribeck_ratio.lo"),
        (
            '[uncertainty.tank_pressure]\nmode = "absolute"\nlo = 100e6\nhi = 200e6\n',
            "uncertainty.tank_pressure.lo",
        ),
        ("[uncertainty.supply_pressure]\nlo = 0.0\nhi = 0.0\n", "uncertainty.supply_pressure.lo"),
        ("[uncertainty.mass]\nlo = 2.0\nhi = 1.0\n", "uncertainty.mass.lo"),
        ("[uncertainty.mass\n", "not valid TOML"),
    ],
)
def test_robustness_refuses_boxes_with_invalid_plants(tmp_path, capsys, toml, field):
    config = _write(tmp_path / "box.toml", toml)
    out = tmp_path / "out"
    line = _in_process(robustness.main, ["--config", str(config), "--out", str(out)], capsys)
    assert "--config" in line and field in line
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["--samples", "5e7"], "--samples"),  # parsed as 50000000, refused for its memory
        (["--samples", "0"], "--samples"),
        (["--samples", "2.5"], "--samples"),
        (["--duration", "nan"], "--duration"),
        (["--worst", "-1"], "--worst"),
        (["--chunk-size", "0"], "--chunk-size"),
        (["--gains", "missing.json"], "--gains"),
        (["--out", "a_file"], "--out"),
    ],
)
def test_robustness_argument_errors(tmp_path, capsys, monkeypatch, argv, name):
    monkeypatch.setattr("jaxhydro.io._cli.available_memory_bytes", lambda: 16 * 2**30)
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / "a_file", "x")
    out = tmp_path / "out"
    line = _in_process(
        robustness.main, [*argv, "--out", str(out)] if "--out" not in argv else argv, capsys
    )
    assert name in line
    assert not out.exists()


def test_memory_refusal_gives_an_estimate(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("jaxhydro.io._cli.available_memory_bytes", lambda: 16 * 2**30)
    line = _in_process(robustness.main, ["--samples", "5e7", "--out", str(tmp_path / "o")], capsys)
    assert "GiB" in line and "--samples 50000000" in line and "16 GiB available" in line


def test_paper_simulation_refuses_a_taken_directory(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.mkdir()
    _write(taken / "metrics.json", "{}")
    line = _in_process(paper_simulation.main, ["--out", str(taken)], capsys)
    assert "--out" in line and "--overwrite" in line
    assert (taken / "metrics.json").read_text() == "{}"  # untouched


def test_help_shows_defaults_and_no_internal_references():
    for module in (robustness, paper_simulation):
        text = module._parser().format_help()
        assert "(default:" in text
        assert "issue" not in text.lower() and "``" not in text and ":func:" not in text


def test_help_of_the_tuner_and_other_clis_shows_defaults_without_markup(capsys):
    import tuning.compare
    import tuning.optimize
    from experiments import identify, worst_case

    text = tuning.optimize.build_parser().format_help()
    # The tuner's options default to "keep the config's value": the help shows that value.
    assert "(default: 135)" in text and "(default: 16)" in text and "(default: bucket)" in text
    assert "(default: None)" not in text
    assert "issue" not in text.lower() and "``" not in text
    for main in (tuning.compare.main, identify.main, worst_case.main):
        with pytest.raises(SystemExit):
            main(["--help"])
        out = capsys.readouterr().out
        assert "``" not in out and ":func:" not in out and "issue" not in out.lower()


@pytest.mark.slow
def test_help_of_benchmarks_shows_a_run_directory_default_and_no_markup():
    """The benchmarks write under runs/bench/ unless --out names a file (their committed
    tables change only then); their help has no markup."""
    names = ("sweep", "simulate")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", f"benchmarks.bench_{name}", "--help"],
            cwd=REPO,
            env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in names
    ]
    for name, proc in zip(names, procs, strict=True):
        text, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr
        assert f"(default: runs/bench/{name}.md)" in " ".join(text.split())
        assert "benchmarks/results" not in text
        assert "issue" not in text.lower() and "``" not in text and ":func:" not in text


# --- the helpers ------------------------------------------------------------------------------


def test_count_arg():
    assert count_arg("4096") == 4096 and count_arg("5e7") == 50_000_000
    for bad in ("0", "-3", "2.5", "1e400", "nan", "10**12", ""):
        with pytest.raises(Exception, match="integer|>= 1"):
            count_arg(bad)


def test_memory_estimate_scales_with_samples_and_horizon():
    small = sweep_memory_bytes(10, 1000)
    assert sweep_memory_bytes(1000, 1000) > small and sweep_memory_bytes(10, 100_000) > small
    check_memory(small, "--samples 10", available=2**30)  # fits
    with pytest.raises(ValueError, match=r"--samples 10\*\*9 needs about .* GiB"):
        check_memory(sweep_memory_bytes(10**9, 1000), "--samples 10**9", available=2**30)


def test_progress_plain_lines_exclude_compilation(tmp_path, monkeypatch):
    clock = iter([0.0, 40.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0])
    monkeypatch.setattr("jaxhydro.io._cli.time.perf_counter", lambda: next(clock))
    log = tmp_path / "log.txt"
    with open(log, "w") as f:  # a file, not a terminal: plain lines, no tqdm bar
        bar = Progress(4, "sweep", "sample", file=f, interval=5.0)
        bar.compiled()  # 40 s of compilation
        bar.update(1)  # t = 50: 1 done in 10 s after compilation -> ETA 30 s
        bar.close()
    lines = log.read_text().splitlines()
    assert lines[0] == "sweep: compiling ..."
    assert lines[1] == "sweep: compiled in 40.0 s"
    assert lines[2] == "sweep: 1/4 sample (25 %), 10 s elapsed, ETA 30 s"
    assert "\r" not in log.read_text()


def test_progress_disabled_prints_nothing(capsys):
    bar = Progress(3, "x", enabled=False)
    bar.compiled()
    bar.update(3)
    bar.close()
    assert capsys.readouterr().err == ""


def test_output_dir_needs_overwrite_for_a_second_run(tmp_path):
    # The convention: a second run into the same directory needs --overwrite.
    from jaxhydro.io._files import OutputDir

    first = OutputDir(tmp_path / "o", "first")
    (first.file("summary.json")).write_text(json.dumps({"samples": 1}))
    first.commit()
    with pytest.raises(ValueError, match="--overwrite"):
        OutputDir(tmp_path / "o", "second")
    OutputDir(tmp_path / "o", "second", overwrite=True).discard()
    assert json.loads((tmp_path / "o" / "summary.json").read_text()) == {"samples": 1}
