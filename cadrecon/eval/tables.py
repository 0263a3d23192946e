"""The paper's tables: their layout as an ablation file states it, filled from sweep runs.

An ablation file's ``table`` section says which rows and columns a paper table has, which sweep
variant fills each row, and the paper's own numbers::

    table:
      title: Ablation study of feature aggregation strategies
      paper_label: tab:ablation_aggregator
      columns: [acc_cmd, acc_param, cd_mean, cd_median, invalid_ratio]
      rows:
        - {label: w/ Maxpool, variant: max, paper: {acc_cmd: 0.7598, ...}}
        - {section: Video-based Methods}            # a group heading
        - {label: TripoSR, paper: {cd_mean: 0.7207}} # no variant: another system, paper only

A column is a metric key of the runs' ``metrics.json`` (``{metric: cd_mean, decimals: 5}`` to
change its precision) or a text column (``{text: lambda_c, label: λc}``) whose cells each row
states under ``text``. ``transpose: true`` shows metrics as rows and the table rows as columns
(the paper's view-count table); ``plot`` draws the metrics against the row labels read as numbers.

Values are shown in the paper's units: accuracies and the invalid rate as fractions, Chamfer
distances as they are computed (squared distances, no x10^3), parameters in millions.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cadrecon.eval.report import Table
from cadrecon.metrics.keys import METRIC_KEYS


class TableSpecError(ValueError):
    """An ablation file's ``table`` section is malformed; the message names the file and key."""


@dataclass(frozen=True)
class ColumnSpec:
    key: str
    label: str
    is_metric: bool
    decimals: int = 4

    def format(self, value: float | str | None) -> str:
        """A metric column's cell in the paper's style (:mod:`cadrecon.metrics.keys`)."""
        if isinstance(value, str):
            return value
        return METRIC_KEYS[self.key].format(value, "paper", self.decimals)


@dataclass(frozen=True)
class RowSpec:
    label: str
    variant: str | None  # None: a system the project does not run (paper numbers only)
    paper: dict[str, float]
    text: dict[str, str]
    section: str | None = None  # the group heading this row opens, if any


@dataclass(frozen=True)
class PlotSpec:
    x_label: str
    metrics: list[str]


@dataclass(frozen=True)
class TableSpec:
    name: str  # the ablation file's stem
    title: str
    paper_label: str
    columns: list[ColumnSpec]
    rows: list[RowSpec]
    transpose: bool = False
    plot: PlotSpec | None = None
    note: str = ""

    @property
    def metric_columns(self) -> list[ColumnSpec]:
        return [c for c in self.columns if c.is_metric]

    @property
    def variants(self) -> list[str]:
        """The variants the table's rows need, in row order."""
        return [r.variant for r in self.rows if r.variant is not None]

    @classmethod
    def from_dict(cls, name: str, data: Any, where: str) -> TableSpec:
        """Validate an ablation file's ``table`` section; ``where`` names the file in errors."""
        def fail(message: str) -> TableSpecError:
            return TableSpecError(f"{where}: table: {message}")

        if not isinstance(data, Mapping):
            raise fail(f"must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"title", "paper_label", "columns", "rows", "transpose", "plot", "note"}
        if unknown:
            raise fail(f"unknown keys {sorted(unknown)}")
        columns = [_column(c, fail) for c in data.get("columns") or []]
        if not any(c.is_metric for c in columns):
            raise fail("columns must name at least one metric")
        keys = [c.key for c in columns]
        if len(set(keys)) != len(keys):
            raise fail(f"duplicate columns in {keys}")
        rows = _rows(data.get("rows"), columns, fail)
        plot = None
        if data.get("plot") is not None:
            plot_data = data["plot"]
            if not isinstance(plot_data, Mapping) or not isinstance(plot_data.get("x_label"), str):
                raise fail("plot must be a mapping with an x_label")
            metrics = list(plot_data.get("metrics") or [c.key for c in columns if c.is_metric])
            for metric in metrics:
                if metric not in keys:
                    raise fail(f"plot metric {metric!r} is not a column")
            for row in rows:
                try:
                    float(row.label)
                except ValueError:
                    raise fail(f"a plotted table's row labels are the x values; {row.label!r} is not a number")
            plot = PlotSpec(plot_data["x_label"], metrics)
        transpose = bool(data.get("transpose", False))
        if transpose and (any(r.variant is None or r.section or r.text for r in rows)
                          or any(not c.is_metric for c in columns)):
            raise fail("a transposed table has metric columns only and a variant for every row")
        return cls(name=name, title=str(data.get("title") or name), paper_label=str(data.get("paper_label", "")),
                   columns=columns, rows=rows, transpose=transpose, plot=plot,
                   note=str(data.get("note", "")))

    def to_dict(self) -> dict[str, Any]:
        """The ``table`` section this spec was read from, normalized (what sweep.json stores)."""
        columns = [{"metric": c.key, "decimals": c.decimals} if c.is_metric else {"text": c.key, "label": c.label}
                   for c in self.columns]
        rows = []
        for row in self.rows:
            if row.section is not None:
                rows.append({"section": row.section})
            entry: dict[str, Any] = {"label": row.label, "paper": dict(row.paper)}
            if row.variant is not None:
                entry["variant"] = row.variant
            if row.text:
                entry["text"] = dict(row.text)
            rows.append(entry)
        out: dict[str, Any] = {"title": self.title, "paper_label": self.paper_label, "columns": columns,
                               "rows": rows, "transpose": self.transpose, "note": self.note}
        if self.plot is not None:
            out["plot"] = {"x_label": self.plot.x_label, "metrics": list(self.plot.metrics)}
        return out


def _column(entry: Any, fail) -> ColumnSpec:
    if isinstance(entry, str):
        entry = {"metric": entry}
    if not isinstance(entry, Mapping) or ("metric" in entry) == ("text" in entry):
        raise fail(f"a column is a metric key, {{metric: KEY, decimals: N}} or {{text: KEY, label: L}}; got {entry!r}")
    if "text" in entry:
        return ColumnSpec(str(entry["text"]), str(entry.get("label", entry["text"])), is_metric=False)
    key = entry["metric"]
    if key not in METRIC_KEYS:
        raise fail(f"unknown metric {key!r} (known: {', '.join(METRIC_KEYS)})")
    metric = METRIC_KEYS[key]
    decimals = entry.get("decimals", metric.decimals("paper"))
    if not isinstance(decimals, int) or decimals < 0:
        raise fail(f"decimals of {key!r} must be a non-negative integer, got {decimals!r}")
    return ColumnSpec(key, metric.header("paper"), is_metric=True, decimals=decimals)


def _rows(entries: Any, columns: Sequence[ColumnSpec], fail) -> list[RowSpec]:
    if not isinstance(entries, list) or not entries:
        raise fail("rows must be a non-empty list")
    metric_keys = {c.key for c in columns if c.is_metric}
    text_keys = {c.key for c in columns if not c.is_metric}
    rows: list[RowSpec] = []
    section: str | None = None
    for entry in entries:
        if not isinstance(entry, Mapping):
            raise fail(f"a row is a mapping, got {entry!r}")
        if set(entry) == {"section"}:
            section = str(entry["section"])
            continue
        unknown = set(entry) - {"label", "variant", "paper", "text"}
        if unknown or "label" not in entry:
            raise fail(f"a row needs a label and may have variant, paper, text; got keys {sorted(entry)}")
        label = str(entry["label"])
        paper = dict(entry.get("paper") or {})
        for key, value in paper.items():
            if key not in metric_keys:
                raise fail(f"row {label!r}: paper value for {key!r}, which is not a metric column")
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise fail(f"row {label!r}: paper value of {key!r} must be a number, got {value!r}")
        text = {str(k): str(v) for k, v in (entry.get("text") or {}).items()}
        if set(text) - text_keys:
            raise fail(f"row {label!r}: text for {sorted(set(text) - text_keys)}, which are not text columns")
        variant = entry.get("variant")
        if variant is None and not paper:
            raise fail(f"row {label!r} has neither a variant nor paper numbers")
        rows.append(RowSpec(label, None if variant is None else str(variant), paper, text, section))
        section = None
    labels = [r.label for r in rows]
    if len(set(labels)) != len(labels):
        raise fail(f"row labels must be unique, got {labels}")
    return rows


# ---------------------------------------------------------------------------- filling
@dataclass
class FilledRow:
    spec: RowSpec
    status: str  # "done", "failed", "not run", "paper only"
    values: dict[str, float | None] = field(default_factory=dict)  # the run's metrics


@dataclass
class FilledTable:
    spec: TableSpec
    rows: list[FilledRow]
    source: str = ""  # the sweep folder the runs came from

    def to_dict(self) -> dict[str, Any]:
        """Row label -> the run's metric values (None where missing), status and variant."""
        return {row.spec.label: {"variant": row.spec.variant, "status": row.status,
                                 "values": {c.key: row.values.get(c.key) for c in self.spec.metric_columns},
                                 "paper": dict(row.spec.paper)}
                for row in self.rows}


def fill_table(spec: TableSpec, runs: Mapping[str, Mapping[str, Any]], source: str = "") -> FilledTable:
    """Fill ``spec`` from ``runs``: variant name -> {"status": ..., "metrics": {key: value}}."""
    rows = []
    for row in spec.rows:
        if row.variant is None:
            rows.append(FilledRow(row, "paper only"))
            continue
        run = runs.get(row.variant)
        if run is None:
            rows.append(FilledRow(row, "not run"))
            continue
        metrics = run.get("metrics") or {}
        values = {c.key: _number(metrics.get(c.key)) for c in spec.metric_columns}
        rows.append(FilledRow(row, str(run.get("status", "not run")), values))
    return FilledTable(spec, rows, source)


def _number(value: Any) -> float | None:
    return None if value is None else float(value)


PAPER_SUFFIX = " · paper"
PAPER_ONLY_SUFFIX = " (paper only)"


def _run_label(row: FilledRow) -> str:
    return row.spec.label if row.status == "done" else f"{row.spec.label} ({row.status})"


def to_report_table(filled: FilledTable, with_paper: bool) -> Table:
    """The report's :class:`Table` of ``filled``, cells formatted in the paper's units.

    Rows of other systems are always there, labelled "(paper only)"; with ``with_paper`` every
    run row is followed by the paper's numbers for it, labelled "· paper". Rows whose run is
    missing or failed say so in their label.
    """
    spec = filled.spec
    note = spec.note
    if filled.source:
        note = f"{note} Runs: {filled.source}.".strip()
    title = f"{spec.title} ({spec.paper_label})" if spec.paper_label else spec.title
    if spec.transpose:  # one row per metric (and per metric's paper numbers), one column per table row
        names = [_run_label(row) for row in filled.rows]
        rows: dict[str, dict[str, str]] = {}
        row_classes: dict[str, str] = {}
        for column in spec.metric_columns:
            rows[column.label] = {name: column.format(row.values.get(column.key))
                                  for name, row in zip(names, filled.rows)}
            if with_paper:
                rows[column.label + PAPER_SUFFIX] = {name: column.format(row.spec.paper.get(column.key))
                                                     for name, row in zip(names, filled.rows)}
                row_classes[column.label + PAPER_SUFFIX] = "paper"
        return Table(title=title, rows=rows, columns=names, note=note,
                     column_labels={name: name for name in names}, row_classes=row_classes)

    rows = {}
    sections: dict[str, str] = {}
    row_classes = {}
    for row in filled.rows:
        text = {c.key: row.spec.text.get(c.key, "") for c in spec.columns if not c.is_metric}
        paper_cells = {**text, **{c.key: c.format(row.spec.paper.get(c.key)) for c in spec.metric_columns}}
        if row.status == "paper only":
            name = row.spec.label + PAPER_ONLY_SUFFIX
            rows[name], row_classes[name] = paper_cells, "paper"
        else:
            name = _run_label(row)
            rows[name] = {**text, **{c.key: c.format(row.values.get(c.key)) for c in spec.metric_columns}}
            if row.status != "done":
                row_classes[name] = "absent"
        if row.spec.section is not None:
            sections[name] = row.spec.section
        if with_paper and row.status != "paper only" and row.spec.paper:
            rows[row.spec.label + PAPER_SUFFIX] = paper_cells
            row_classes[row.spec.label + PAPER_SUFFIX] = "paper"
    return Table(title=title, rows=rows, columns=[c.key for c in spec.columns], note=note,
                 column_labels={c.key: c.label for c in spec.columns}, sections=sections,
                 row_classes=row_classes)


def plot_png(filled: FilledTable, with_paper: bool) -> bytes:
    """The table's metrics against its row labels (x values): accuracies left, distances right."""
    import matplotlib

    matplotlib.use("Agg")  # headless, and never a GUI backend picked up from the environment
    import matplotlib.pyplot as plt

    spec = filled.spec
    assert spec.plot is not None, f"table {spec.name} has no plot section"
    rows = filled.rows  # a plotted table's rows all have variants and numeric labels
    xs = [float(r.spec.label) for r in rows]
    groups = [[m for m in spec.plot.metrics if METRIC_KEYS[m].unit != "distance"],
              [m for m in spec.plot.metrics if METRIC_KEYS[m].unit == "distance"]]
    groups = [g for g in groups if g]
    figure, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 3.6), squeeze=False)
    for axis, metrics in zip(axes[0], groups):
        for index, metric in enumerate(metrics):
            color = f"C{index}"
            label = METRIC_KEYS[metric].header("paper")
            ys = [r.values.get(metric) for r in rows]
            points = [(x, y) for x, y in zip(xs, ys) if y is not None]
            if points:
                axis.plot(*zip(*points), "o-", color=color, label=f"{label} (runs)")
            if with_paper:
                paper = [(x, r.spec.paper[metric]) for x, r in zip(xs, rows) if metric in r.spec.paper]
                if paper:
                    axis.plot(*zip(*paper), "s--", color=color, alpha=0.6, label=f"{label} (paper)")
        axis.set_xlabel(spec.plot.x_label)
        axis.set_xticks(xs)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle(spec.title, fontsize=10)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    return buffer.getvalue()
