"""MkDocs hooks: units in brackets are text, and Sphinx roles render as code.

Docstrings write units in brackets (``t[-1] - t[0] [s]``, ``[lo, hi] [Pa]``). Markdown reads
two adjacent bracket groups as a reference link, so mkdocs-autorefs would warn that it found no
target ``s`` or ``Pa`` and ``mkdocs build --strict`` would fail. This hook drops exactly those
warnings, whose target is made of SI units; any other unresolved reference still fails.

Docstrings also name objects with Sphinx roles (``:class:`Gains```, ``:func:`~jaxhydro.simulate```),
which Markdown renders as ``:class:<code>Gains</code>``; the page hook keeps the code span,
drops the role, and shortens ``~a.b.c`` to ``c`` as Sphinx does.
"""

import logging
import re

_UNITS = {
    *"s m N V W J A K".split(),
    *"Pa kPa MPa GPa bar kg g mm um cm km ms us rad Hz kN kW kV deg degC L min h".split(),
}
_MESSAGE = re.compile(r"Could not find cross-reference target '([^']*)'")
_TOKENS = re.compile(r"[A-Za-z]+")
_NON_UNIT = re.compile(r"[^A-Za-z0-9 /^*().+\-]")


def _is_unit(target: str) -> bool:
    tokens = _TOKENS.findall(target)
    return bool(tokens) and not _NON_UNIT.search(target) and all(t in _UNITS for t in tokens)


class _UnitReferenceFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        match = _MESSAGE.search(record.getMessage())
        return not (match and _is_unit(match.group(1)))


def on_startup(command, dirty):  # noqa: ARG001 (MkDocs hook signature)
    logger = logging.getLogger("mkdocs.plugins.mkdocs_autorefs._internal.plugin")
    if not any(isinstance(f, _UnitReferenceFilter) for f in logger.filters):
        logger.addFilter(_UnitReferenceFilter())


_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj|const):<code>(~?)([^<]*)</code>")


def _role(match: re.Match) -> str:
    name = match.group(2).rsplit(".", 1)[-1] if match.group(1) else match.group(2)
    return f"<code>{name}</code>"


def on_page_content(html, page, config, files):  # noqa: ARG001 (MkDocs hook signature)
    return _ROLE.sub(_role, html)
