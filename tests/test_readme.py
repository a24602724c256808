"""The README's example runs and says what it claims; its commands and numbers exist."""

import pathlib
import re
import shlex

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
FIRST_SCREEN = 40  # lines


def _python_blocks(path=README):
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def _commands(text):
    """Every ``python -m module ...`` command line in bash/text blocks and code spans."""
    blocks = re.findall(r"```(?:bash|text)\n(.*?)```", text, flags=re.S)
    spans = re.findall(r"`([^`\n]*python -m [^`\n]*)`", text)
    lines = [line for block in blocks for line in block.splitlines()] + spans
    out = []
    for line in lines:
        for part in line.split("&&"):
            part = part.strip()
            if part.startswith("python -m "):
                out.append(part)
    return out


def _module_source(module):
    """Source of a ``python -m`` module in the checkout, or None."""
    path = ROOT / module.replace(".", "/")
    for candidate in (path.with_suffix(".py"), path / "__main__.py"):
        if candidate.is_file():
            return candidate.read_text()
    return None


# Options that a CLI takes from a shared helper rather than its own source.
_SHARED_CLI = [
    *(ROOT / "jaxhydro" / "io").glob("*.py"),
    ROOT / "experiments" / "_runs.py",
    ROOT / "benchmarks" / "_common.py",
]


def _shared_cli_source():
    return "\n".join(p.read_text() for p in _SHARED_CLI if p.is_file())


def test_readme_api_example_runs(capsys):
    blocks = _python_blocks()
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert out.startswith("ok "), out
    # The nominal loop tracks to micrometres; over the uncertainty box the tail is worse.
    nominal_rms = float(namespace["result"].metrics.rms_position_error_m)
    assert nominal_rms < 1e-3
    cvar90 = namespace["summary"]["rms_position_error_m"]["cvar90"]
    assert np.isfinite(cvar90) and cvar90 > nominal_rms
    assert namespace["summary"]["samples"] == 256
    # Every gain gets a finite gradient.
    leaves = namespace["jax"].tree.leaves(namespace["grads"])
    assert len(leaves) == 8 and all(np.isfinite(np.asarray(x)) for x in leaves)
    assert float(np.asarray(namespace["grads"].K)) != 0.0


def test_readme_first_screen_holds_commands_and_example():
    lines = README.read_text().splitlines()
    screen = "\n".join(lines[:FIRST_SCREEN])
    assert "pip install -e . && python -m tuning.optimize --axis bucket" in screen
    assert 'pip install -e ".[test]" && python -m pytest' in screen
    assert re.search(r"!\[[^\]]*\]\(docs/images/[^)]+\.png\)", screen), "no picture"
    start = screen.index("```python")
    assert screen.index("```", start + 3) > start, "the API example ends after line 40"


def test_readme_sections_name_a_command_and_a_docs_page():
    text = README.read_text()
    sections = dict(re.findall(r"^## (.+?)\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S))
    for name in ("Simulate", "Sweeps", "Tune", "Identify", "Worst case", "Tasks", "Notebooks"):
        body = sections.get(name)
        assert body is not None, f"README has no section {name!r}"
        assert re.search(r"\]\(docs/[a-z_]+\.md\)", body), f"{name}: no link to docs/"
        assert "python -m " in body, f"{name}: no command"


def test_readme_commands_match_ci():
    text = README.read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = re.search(r'pip install -e "\.\[test\]" && (.+)', text).group(1).strip()
    assert test_cmd == "python -m pytest -n 2 --nbmake tests notebooks"
    assert test_cmd in ci, f"CI does not run the README's test command {test_cmd!r}"
    bash = re.search(r"```bash\n(.*?)```", text, flags=re.S).group(1).splitlines()
    assert bash[0].endswith("python -m tuning.optimize --axis bucket")


def test_every_command_named_exists():
    """Each ``python -m`` module in the README and docs exists, and so does each option."""
    shared = _shared_cli_source()
    pages = [README, *sorted(DOCS.glob("*.md"))]
    checked = 0
    for page in pages:
        for command in _commands(page.read_text()):
            words = shlex.split(command.replace("[", " ").replace("]", " "), comments=True)
            module = words[2]
            if module in ("pytest", "pip"):
                continue
            source = _module_source(module)
            assert source is not None, f"{page.name}: no module {module!r} ({command})"
            for word in words[3:]:
                if word.startswith("--"):
                    flag = word.split("=")[0]
                    assert f'"{flag}"' in source or f'"{flag}"' in shared, (
                        f"{page.name}: {module} has no option {flag} ({command})"
                    )
            checked += 1
    assert checked >= 10


def _headline_rows():
    text = README.read_text()
    table = text[text.index("## Headline numbers") :]
    rows = []
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[2].startswith("`python -m"):
            rows.append((cells[0], cells[1], cells[2].strip("`")))
    return rows


def test_headline_numbers_are_in_the_tables_their_commands_write():
    rows = _headline_rows()
    assert len(rows) >= 5
    for what, number, command in rows:
        words = shlex.split(command)
        option = "--table" if "--table" in words else "--out"
        if option in words:
            table = ROOT / words[words.index(option) + 1]
            if table.is_dir():  # a benchmark that writes <name>.md into the folder
                table = table / (words[2].rsplit(".", 1)[-1].removeprefix("bench_") + ".md")
            text = table.read_text()
        else:
            # The default tuning run: its output and validation summary are recorded.
            assert command == "python -m tuning.optimize --axis bucket", command
            text = (ROOT / "benchmarks" / "results" / "tuning_default.md").read_text()
        values = re.findall(r"\d+(?:\.\d+)?(?:e[-+]\d+)?", number)
        assert values, number
        for value in values:
            assert re.search(rf"(?<![\d.]){re.escape(value)}(?![\d])", text), (
                f"{what}: {value} is not in what `{command}` writes"
            )


@pytest.mark.slow
def test_extension_example_runs(capsys):
    """The worked extension (a reference, a load, a controller, a metric) in the docs."""
    page = DOCS / "simulation.md"
    blocks = [b for b in _python_blocks(page) if "(jh.loop.AbstractReference)" in b]
    assert len(blocks) == 1, "docs/simulation.md has no extension example"
    namespace: dict = {}
    exec(compile(blocks[0], str(page), "exec"), namespace)
    out = capsys.readouterr().out
    assert "sliding mode ok" in out and "proportional ok" in out, out
    runs = namespace["runs"]
    paper = float(runs["sliding mode"].metrics.rms_position_error_m)
    mine = float(runs["proportional"].metrics.rms_position_error_m)
    # A ramp at 0.02 m/s with a P loop of ~6 rad/s lags by millimetres; eq. 20-21 does not.
    assert paper < 1e-4 < mine < 1e-2
    # The spring load is in the force balance: at the end the piston pushes ~2e4 N/m * y.
    peak = float(runs["proportional"].extra_metrics["peak_pressure_Pa"])
    assert 0 < peak <= float(namespace["plant"].relief_pressure)
    sweep = namespace["sweep"]
    assert sweep.extra_metrics["peak_pressure_Pa"].shape == (64,)
