"""View-selection policies: which of a sample's (or a video's) frames the model sees.

Registry ``SELECTION`` ("selection"): ``random`` (seeded per sample), ``uniform`` (evenly
spread over the sequence), ``gad`` (the paper's geometry-aware deterministic selection).
Only numpy is imported here.
"""

from cadrecon.selection import baselines, gad  # noqa: F401  (register the entries)
from cadrecon.selection.base import (
    SELECTION,
    ViewCandidates,
    ViewSelectionPolicy,
    build_policy,
    select_views,
)
from cadrecon.selection.baselines import RandomSelection, UniformSelection
from cadrecon.selection.gad import GeometryAwareSelection

__all__ = [
    "SELECTION",
    "ViewCandidates",
    "ViewSelectionPolicy",
    "build_policy",
    "select_views",
    "RandomSelection",
    "UniformSelection",
    "GeometryAwareSelection",
]
