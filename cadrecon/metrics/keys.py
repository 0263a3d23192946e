"""Every number an evaluation reports, declared once: its key, its label and how tables show it.

A key names the number in ``test_metrics.json``, in sweep runs and in ablation files' table
columns. Which metric computes it is :data:`cadrecon.metrics.suite.METRICS`; how it is shown is
derived here from its unit, in one of two styles:

* ``report`` (cadrecon's reports): as the literature quotes numbers, accuracies and rates in
  percent, Chamfer distances x10^3;
* ``paper`` (the paper's tables, :mod:`cadrecon.eval.tables`): as the paper prints them,
  fractions and Chamfer distances as computed, so a sweep's rows sit beside the paper's own.

Torch-free, so that reading and tabulating finished runs (``cadrecon report``) stays cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Unit = Literal["fraction", "distance", "millions"]
Better = Literal["higher", "lower"]
Style = Literal["report", "paper"]

# unit -> (label suffix, scale, decimals) per style
_STYLES: dict[str, dict[str, tuple[str, float, int]]] = {
    "report": {"fraction": (" %", 100.0, 2), "distance": (" ×10³", 1e3, 3), "millions": (" (M)", 1e-6, 2)},
    "paper": {"fraction": ("", 1.0, 4), "distance": ("", 1.0, 4), "millions": (" (M)", 1e-6, 2)},
}
_ARROWS = {"higher": " ↑", "lower": " ↓", None: ""}


@dataclass(frozen=True)
class MetricKey:
    """One reported number. ``summary``: a headline number (the quickstart's summary table)."""

    name: str
    label: str
    unit: Unit
    better: Better | None = None
    summary: bool = False

    def header(self, style: Style) -> str:
        suffix, _, _ = _STYLES[style][self.unit]
        return f"{self.label}{suffix}{_ARROWS[self.better]}"

    def scale(self, style: Style) -> float:
        return _STYLES[style][self.unit][1]

    def decimals(self, style: Style) -> int:
        return _STYLES[style][self.unit][2]

    def format(self, value: float | None, style: Style, decimals: int | None = None) -> str:
        """A table cell; "–" where the value is undefined (null or NaN)."""
        if value is None or math.isnan(value):
            return "–"
        return f"{value * self.scale(style):.{self.decimals(style) if decimals is None else decimals}f}"


def _keys(*keys: MetricKey) -> dict[str, MetricKey]:
    return {key.name: key for key in keys}


# DeepCAD's report and the paper's tables name these; the cadrille protocol's carry its name.
# Listed in the order the quickstart's summary shows the headline numbers.
METRIC_KEYS: dict[str, MetricKey] = _keys(
    MetricKey("acc_cmd", "ACC cmd", "fraction", "higher", summary=True),
    MetricKey("acc_param", "ACC param", "fraction", "higher", summary=True),
    # ACC_param averages over the shapes with a right curve/Ext command only: the share of
    # shapes it covers says what it is the accuracy of (a constant program may cover few)
    MetricKey("acc_param_shapes", "shapes in ACC param", "fraction", summary=True),
    MetricKey("acc_line", "Line", "fraction", "higher"),
    MetricKey("acc_arc", "Arc", "fraction", "higher"),
    MetricKey("acc_circle", "Circle", "fraction", "higher"),
    MetricKey("acc_ext_plane", "Ext-Plane", "fraction", "higher"),
    MetricKey("acc_ext_trans", "Ext-Trans", "fraction", "higher"),
    MetricKey("acc_ext_extent", "Ext-Extent", "fraction", "higher"),
    # DeepCAD's protocol: 2000-point Chamfer distance in the normalised frame, invalid ratio
    MetricKey("cd_mean", "Mean CD", "distance", "lower", summary=True),
    MetricKey("cd_trimmed_mean", "Trimmed CD", "distance", "lower"),
    MetricKey("cd_median", "Med CD", "distance", "lower", summary=True),
    MetricKey("cd_median_ci_low", "Med CD 95% low", "distance"),
    MetricKey("cd_median_ci_high", "Med CD 95% high", "distance"),
    MetricKey("invalid_ratio", "IR", "fraction", "lower", summary=True),
    # cadrille's protocol: IoU, 8192-point unit-cube Chamfer distance, its IR
    MetricKey("cadrille_iou_mean", "cadrille IoU", "fraction", "higher", summary=True),
    MetricKey("cadrille_iou_invalid_ratio", "cadrille no-IoU", "fraction", "lower"),
    MetricKey("cadrille_cd_mean", "cadrille Mean CD", "distance", "lower"),
    MetricKey("cadrille_cd_median", "cadrille Med CD", "distance", "lower", summary=True),
    MetricKey("cadrille_invalid_ratio", "cadrille IR", "fraction", "lower", summary=True),
    # recorded beside the test metrics by the sweep: the trained model's parameter counts
    MetricKey("params_trainable", "Params", "millions"),
    MetricKey("params_total", "Params total", "millions"),
)
SUMMARY_KEYS: tuple[str, ...] = tuple(name for name, key in METRIC_KEYS.items() if key.summary)
