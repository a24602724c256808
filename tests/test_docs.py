"""The documentation builds, its links resolve, and the README stays short."""

import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README_LIMIT = 12_000  # bytes
NAMESPACES = ("plant", "control", "loop", "batch", "estimation", "io", "arm")


def _pages():
    return [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted(DOCS.rglob("*.md"))]


def _relative_links(text):
    """Targets of Markdown links and images that are not URLs or in-page anchors."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    for target in re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        yield target.split("#", 1)[0]


def test_readme_size():
    size = (ROOT / "README.md").stat().st_size
    assert size <= README_LIMIT, f"README.md is {size} bytes (limit {README_LIMIT})"


def test_relative_links_point_to_files():
    broken = []
    checked = 0
    for page in _pages():
        for target in _relative_links(page.read_text()):
            checked += 1
            if not (page.parent / target).is_file():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)
    assert checked >= 20


def test_cited_repository_files_exist():
    """Paths such as ``tests/test_linear.py`` or ``jaxhydro/data/soil.toml`` that the README and
    the docs name exist in the checkout (globs and placeholders aside)."""
    tops = "jaxhydro|tuning|tests|benchmarks|experiments|notebooks|docs|\\.ci"
    pattern = rf"(?<![\w/.])((?:{tops})/[\w./-]+\.(?:py|toml|md|png|json|ipynb))"
    missing = []
    for page in _pages():
        text = page.read_text()
        for path in set(re.findall(pattern, text)):
            if "<" in path or "*" in path or "{" in path:
                continue
            if not (ROOT / path).is_file():
                missing.append(f"{page.relative_to(ROOT)}: {path}")
    assert not missing, "cited files that do not exist:\n" + "\n".join(sorted(missing))


def test_docs_cite_nothing_outside_the_repository():
    for page in _pages():
        text = page.read_text()
        # A path that climbs out of its folder must land on a file of this repository.
        for path in re.findall(r"(?:\.\./)+[\w./-]*", text):
            target = (page.parent / path).resolve()
            assert target.is_relative_to(ROOT) and target.exists(), (page, path)
        assert not re.search(r"\bcommit [0-9a-f]{7}|git show", text), page


def test_every_namespace_has_an_api_page():
    config = (ROOT / "mkdocs.yml").read_text()
    for name in NAMESPACES:
        page = DOCS / "api" / f"{name}.md"
        assert f"::: jaxhydro.{name}" in page.read_text(), page
        assert f"api/{name}.md" in config, f"mkdocs.yml nav lacks api/{name}.md"
    assert "::: jaxhydro\n" in (DOCS / "api" / "jaxhydro.md").read_text()
    assert "::: tuning\n" in (DOCS / "api" / "tuning.md").read_text()


def test_performance_tables_quote_the_result_files():
    """Each number in docs/performance.md's tables is in a table of benchmarks/results/."""
    results = "\n".join(p.read_text() for p in (ROOT / "benchmarks" / "results").glob("*.md"))
    missing = []
    for line in (DOCS / "performance.md").read_text().splitlines():
        if not line.startswith("|") or "python -m" in line:
            continue
        for value in re.findall(r"(?<![\w.])\d+\.\d+(?:e[-+]\d+)?", line):
            if not re.search(rf"(?<![\d.]){re.escape(value)}(?!\d)", results):
                missing.append(value)
    assert not missing, f"docs/performance.md quotes numbers no result table holds: {missing}"


def test_every_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text().split("\nnav:\n", 1)[1]
    listed = set(re.findall(r"(\S+\.md)\s*$", nav, flags=re.M))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages == listed, f"not in mkdocs.yml's nav: {sorted(pages - listed)}"


def test_parameters_page_documents_every_plant_field():
    import jaxhydro as jh

    text = (DOCS / "parameters.md").read_text()
    table = text[text.index("## Fields of `PlantParams`") :]
    documented = set(re.findall(r"`([a-z_0-9]+)`", table))
    missing = set(jh.plant.PLANT_FIELDS) - documented
    assert not missing, f"docs/parameters.md does not document {sorted(missing)}"


def test_tuning_page_documents_every_config_field_and_its_default():
    import dataclasses

    import tuning

    rows = dict(
        re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", (DOCS / "tuning.md").read_text(), flags=re.M)
    )
    fields = []
    for field in dataclasses.fields(tuning.TuningConfig):
        if field.default_factory is not dataclasses.MISSING:  # a group: its own fields
            fields += dataclasses.fields(field.default_factory)
        else:
            fields.append(field)
    for field in fields:
        default = field.default
        if isinstance(default, tuple):
            default = "(" + ", ".join(str(x) for x in default) + ")"
        elif isinstance(default, str):
            default = f'"{default}"'
        assert field.name in rows, f"docs/tuning.md does not document TuningConfig.{field.name}"
        assert rows[field.name] == str(default), (
            f"docs/tuning.md: {field.name} = {rows[field.name]}, the code's default is {default}"
        )


def test_every_api_name_the_docs_use_exists():
    """``jh.<name>`` and ``tuning.<name>`` in the README and docs resolve (TOML tables and file
    names such as ``[tuning.loss]`` or ``tuning.png`` aside)."""
    import jaxhydro
    import tuning

    roots = {"jh": jaxhydro, "jaxhydro": jaxhydro, "tuning": tuning}
    missing = []
    for page in [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]:
        pattern = r"(?<![\w\[/.])(jh|jaxhydro|tuning)\.([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)"
        for root, dotted in re.findall(pattern, page.read_text()):
            if dotted.split(".")[-1] in ("md", "png", "py", "toml", "json"):
                continue
            if root == "tuning" and dotted.split(".")[0] in ("optimize", "compare"):
                continue  # the command modules, imported only by python -m
            obj = roots[root]
            for part in dotted.split("."):
                if not hasattr(obj, part):
                    missing.append(f"{page.relative_to(ROOT)}: {root}.{dotted}")
                    break
                obj = getattr(obj, part)
    assert not missing, "names that do not exist:\n" + "\n".join(sorted(set(missing)))


def _design_pointers():
    """Topics named by ``See docs/design.md, <topic>.`` in the code, comments joined."""
    topics = {}
    for folder in ("jaxhydro", "tuning", "experiments", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            text = re.sub(r"\s*\n\s*(?:#\s*)?", " ", path.read_text())
            for topic in re.findall(r"docs/design\.md, ([^.;:()`\"]+)", text):
                topics.setdefault(topic.strip().lower(), path.relative_to(ROOT))
    return topics


def test_design_notes_pointers_name_a_heading():
    headings = {
        h.strip().lower()
        for h in re.findall(r"^#{2,4} (.+)$", (DOCS / "design.md").read_text(), flags=re.M)
    }
    missing = [
        f"{path}: {topic!r}"
        for topic, path in _design_pointers().items()
        if not any(h == topic or h.startswith(topic) for h in headings)
    ]
    assert not missing, "docs/design.md has no heading for:\n" + "\n".join(missing)


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    # mkdocs, mkdocstrings and mkdocstrings-python are in the [test] extras.
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for name in ("jaxhydro", *NAMESPACES, "tuning"):
        html = (site / "api" / name / "index.html").read_text()
        assert html.count('class="doc doc-heading"') >= 3, f"api/{name}: no members rendered"
    # Sphinx roles in prose render as code, not as ":class:" text.
    for name in ("jaxhydro", *NAMESPACES, "tuning"):
        html = (site / "api" / name / "index.html").read_text()
        assert not re.search(r":(class|func|meth|mod|attr|data):<code>", html), name
