"""No module of the package over 700 lines: one that grows past it is split along a seam of its
responsibilities (as ``cad/synth/``, ``sweep/`` and ``data/sample_job.py`` were)."""

from __future__ import annotations

from pathlib import Path

import cadrecon

PACKAGE = Path(cadrecon.__file__).parent
MAX_LINES = 700


def test_no_module_is_over_the_line_limit() -> None:
    sizes = {str(path.relative_to(PACKAGE.parent)): len(path.read_text().splitlines())
             for path in PACKAGE.rglob("*.py")}
    assert {name: lines for name, lines in sizes.items() if lines > MAX_LINES} == {}
