"""The README and the pages it links stay usable: the snippets for adding a registry entry
(docs/extending.md, linked from the README) run as written, each registering its entry, and the
entry builds from its registry (a renamed registry, import or base class fails here); every
relative link of the README and of docs/*.md names a file that exists (and a heading there, for
a link with an anchor)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
EXTENDING = ROOT / "docs" / "extending.md"
HEADING = "## Adding a backbone"

# After the snippets: build every entry they add, and report each family's names.
BUILD_EACH = """
import json
built = {
    "backbone": type(BACKBONES.build("my_backbone")).__name__,
    "aggregator": type(AGGREGATORS.build("median", in_channels=8, latent_dim=4)).__name__,
    "selection": type(SELECTION.build("farthest")).__name__,
    "loss": type(LOSSES.build("chamfer")).__name__,
    "source": type(SOURCES.build("abc", root="models")).__name__,
    "renderer": type(RENDERERS.build("my_renderer")).__name__,
    "style": type(STYLES.build("sepia")).__name__,
    "metric": type(METRICS.build("chamfer_max")).__name__,
}
print(json.dumps(built))
"""


def extension_snippets() -> str:
    section = EXTENDING.read_text().split(HEADING, 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_readme_extension_snippets_register_and_build(tmp_path: Path) -> None:
    # A fresh interpreter: the entries must not stay registered in this test session.
    result = subprocess.run([sys.executable, "-c", extension_snippets() + BUILD_EACH], cwd=tmp_path,
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1]) == {
        "backbone": "MyBackbone", "aggregator": "MedianAggregator", "selection": "FarthestCameras",
        "loss": "ChamferLoss", "source": "ABCSource", "renderer": "MyRenderer", "style": "SepiaStyle",
        "metric": "MaxChamfer"}


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.DOTALL | re.MULTILINE)


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    return {_anchor(line.lstrip("#")) for line in text.splitlines() if re.match(r"#{1,6} ", line)}


def test_the_readme_links_the_pages_it_moved_out():
    text = README.read_text()
    for page in ("docs/extending.md", "docs/cli.md", "docs/architecture.md", "docs/protocols.md",
                 "docs/formats.md", "benchmarks/results/quickstart.md"):
        assert f"]({page}" in text, page


def test_every_relative_link_of_the_readme_and_docs_resolves():
    broken = []
    for page in [README, *sorted((ROOT / "docs").glob("*.md"))]:
        for target in LINK.findall(FENCE.sub("", page.read_text())):
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, broken


def _table_rows(text: str) -> dict[str, list[str]]:
    """The body rows of the first markdown table in ``text``: label -> cells, bold marks removed."""
    lines = []
    for line in text.splitlines():
        if line.startswith("|"):
            lines.append([cell.strip().replace("**", "") for cell in line.strip().strip("|").split("|")])
        elif lines:
            break
    return {cells[0]: cells[1:] for cells in lines[2:]}  # after the header and the --- row


def test_the_readmes_quickstart_table_is_the_newest_results_entry():
    """The README copies the quickstart's numbers from benchmarks/results/quickstart.md: they must
    be the newest entry's (its first ``## `` section), cell for cell, in the columns it shows."""
    readme = README.read_text()
    results = (ROOT / "benchmarks" / "results" / "quickstart.md").read_text()
    newest = results.split("\n## ", 2)[1]
    title = newest.splitlines()[0]
    named = re.search(r"\s+".join(map(re.escape, f'"{title}"'.split())), readme)  # wrapped anywhere
    assert named, f"the README does not name the newest entry, {title!r}"
    shown = readme[named.end():]
    header = next(line for line in shown.splitlines() if line.startswith("|"))
    columns = [c.strip() for c in header.strip().strip("|").split("|")][1:]
    entry_header = next(line for line in newest.splitlines() if line.startswith("|"))
    entry_columns = [c.strip() for c in entry_header.strip().strip("|").split("|")][1:]
    entry = _table_rows(newest)
    copied = _table_rows(shown)
    assert copied, "no quickstart table after the entry's name in the README"
    for label, cells in copied.items():
        assert label in entry, f"README row {label!r} is not a row of the newest entry"
        for column, cell in zip(columns, cells):
            assert cell == entry[label][entry_columns.index(column)], (label, column)
