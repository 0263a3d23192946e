"""The README's snippets for adding a registry entry run as written: each registers its entry,
and the entry builds from its registry (a renamed registry, import or base class fails here)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
HEADING = "### Adding a backbone"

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
    "metric": type(METRICS.build("chamfer_max")).__name__,
}
print(json.dumps(built))
"""


def extension_snippets() -> str:
    section = README.read_text().split(HEADING, 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_readme_extension_snippets_register_and_build(tmp_path: Path) -> None:
    # A fresh interpreter: the entries must not stay registered in this test session.
    result = subprocess.run([sys.executable, "-c", extension_snippets() + BUILD_EACH], cwd=tmp_path,
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1]) == {
        "backbone": "MyBackbone", "aggregator": "MedianAggregator", "selection": "FarthestCameras",
        "loss": "ChamferLoss", "source": "ABCSource", "renderer": "MyRenderer",
        "metric": "MaxChamfer"}
