"""Evaluation reports: tables of metrics, figures and a gallery of reconstructions, as Markdown and
as one self-contained HTML file (images embedded), so a report can be mailed or archived as it is."""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cadrecon.metrics.keys import METRIC_KEYS


def format_metric(key: str, value: float | str | None) -> str:
    """A cell: a number in its key's report style (:mod:`cadrecon.metrics.keys`: percentages,
    CDs x10^3, as papers report them); text (a cell formatted by its table) as it is."""
    if isinstance(value, str):
        return value
    if key in METRIC_KEYS:
        return METRIC_KEYS[key].format(value, "report")
    return "–" if value is None or math.isnan(value) else f"{value:.4f}"


@dataclass
class Figure:
    """A plot (PNG bytes) with its caption."""

    title: str
    png: bytes
    caption: str = ""


@dataclass
class Table:
    """Rows of metrics (row name -> {column key: value}) under a caption.

    A value is a number (shown as its key says, :func:`format_metric`) or an already formatted
    string. ``column_labels`` names columns that are not metric keys; ``sections`` maps a row to
    the heading of the group it opens; ``row_classes`` marks rows (``paper``: numbers quoted from
    the paper, ``absent``: no finished run), which the HTML styles. ``figure`` is shown below it.
    """

    title: str
    rows: dict[str, dict[str, float | str | None]]
    columns: Sequence[str]
    note: str = ""
    column_labels: dict[str, str] = field(default_factory=dict)
    sections: dict[str, str] = field(default_factory=dict)
    row_classes: dict[str, str] = field(default_factory=dict)
    figure: Figure | None = None

    def header(self, column: str) -> str:
        if column in self.column_labels:
            return self.column_labels[column]
        return METRIC_KEYS[column].header("report") if column in METRIC_KEYS else column


@dataclass
class GalleryItem:
    """One reconstruction: the input views (with their aggregator weights) and renders."""

    title: str
    views: list[np.ndarray]  # (H, W, 3) uint8 each
    view_captions: list[str]
    prediction: np.ndarray | None  # (H, W, 3) uint8 render of the predicted solid, None if invalid
    ground_truth: np.ndarray | None  # (H, W, 3) uint8 render of the GT solid, None if it did not build
    caption: str = ""
    # more renders shown between the prediction and the GT, e.g. ("retrieved: <training id>",
    # the retrieval baseline's program): (label, image or None if it did not build)
    others: list[tuple[str, np.ndarray | None]] = field(default_factory=list)


@dataclass
class Report:
    title: str
    intro: str = ""
    tables: list[Table] = field(default_factory=list)
    gallery: list[GalleryItem] = field(default_factory=list)
    appendix: dict[str, str] = field(default_factory=dict)  # heading -> preformatted text


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _markdown_table(table: Table) -> list[str]:
    header = [table.header(c) for c in table.columns]
    lines = [f"### {table.title}", "", "| | " + " | ".join(header) + " |",
             "|---|" + "---|" * len(header)]
    for name, values in table.rows.items():
        if name in table.sections:
            lines.append(f"| **{table.sections[name]}** |" + " |" * len(header))
        cells = [format_metric(c, values.get(c)) for c in table.columns]
        if table.row_classes.get(name) == "paper":  # quoted numbers, set apart from the runs'
            name, cells = f"*{name}*", [f"*{c}*" if c != "–" else c for c in cells]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if table.note:
        lines += ["", table.note]
    return lines + [""]


def _html_table(table: Table) -> str:
    cells = "".join(f"<th>{html.escape(table.header(c))}</th>" for c in table.columns)
    rows = []
    for name, values in table.rows.items():
        if name in table.sections:
            rows.append(f"<tr class='section'><th colspan='{len(table.columns) + 1}'>"
                        f"{html.escape(table.sections[name])}</th></tr>")
        css = table.row_classes.get(name)
        rows.append(f"<tr{f' class={css!r}' if css else ''}><th>{html.escape(name)}</th>"
                    + "".join(f"<td>{html.escape(format_metric(c, values.get(c)))}</td>" for c in table.columns)
                    + "</tr>")
    return f"<h2>{html.escape(table.title)}</h2><table><tr><th></th>{cells}</tr>{''.join(rows)}</table>"


def write_report(report: Report, out: str | Path) -> dict[str, Path]:
    """Write ``report.md`` (images beside it in ``images/``) and a self-contained ``report.html``."""
    out = Path(out)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)

    md = [f"# {report.title}", "", report.intro, ""]
    body = [f"<h1>{html.escape(report.title)}</h1>"]
    body += [f"<p>{html.escape(paragraph)}</p>" for paragraph in report.intro.split("\n\n")]
    figures = 0
    for table in report.tables:
        md += _markdown_table(table)
        body.append(_html_table(table))
        if table.note:
            body.append(f"<p class='note'>{html.escape(table.note)}</p>")
        if table.figure is not None:
            figure, name = table.figure, f"figure{figures:02d}.png"
            figures += 1
            (images_dir / name).write_bytes(figure.png)
            md += [f"![{figure.title}](images/{name})", "", figure.caption, ""]
            uri = "data:image/png;base64," + base64.b64encode(figure.png).decode()
            body.append(f"<img class='plot' alt={html.escape(figure.title)!r} src={uri!r}>"
                        f"<p class='note'>{html.escape(figure.caption)}</p>")

    if report.gallery:
        md += ["## Reconstructions", ""]
        body.append("<h2>Reconstructions</h2>")
    for index, item in enumerate(report.gallery):
        def save(image: np.ndarray, name: str) -> tuple[str, str]:
            data = _png_bytes(image)
            (images_dir / name).write_bytes(data)
            return f"images/{name}", "data:image/png;base64," + base64.b64encode(data).decode()

        md += [f"### {item.title}", "", item.caption, ""]
        figures = []
        for v, (view, caption) in enumerate(zip(item.views, item.view_captions)):
            rel, uri = save(view, f"{index:02d}_view{v}.png")
            md.append(f"![{caption}]({rel})")
            figures.append((uri, caption))
        renders = [("prediction", item.prediction, "prediction"),
                   *((label, image, f"other{k}") for k, (label, image) in enumerate(item.others)),
                   ("ground truth", item.ground_truth, "ground_truth")]
        for label, image, name in renders:
            if image is None:
                md.append(f"*{label}: invalid program, no solid*")
                figures.append((None, f"{label}: invalid"))
                continue
            rel, uri = save(image, f"{index:02d}_{name}.png")
            md.append(f"![{label}]({rel})")
            figures.append((uri, label))
        md.append("")
        cells = "".join(
            f"<figure>{f'<img src={uri!r}>' if uri else '<div class=missing>no solid</div>'}"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>" for uri, caption in figures)
        body.append(f"<h3>{html.escape(item.title)}</h3><p>{html.escape(item.caption)}</p>"
                    f"<div class='row'>{cells}</div>")

    for heading, text in report.appendix.items():
        md += [f"## {heading}", "", "```", text.rstrip(), "```", ""]
        # collapsed: a sweep's report carries one full config per run
        body.append(f"<details><summary>{html.escape(heading)}</summary><pre>{html.escape(text)}</pre></details>")

    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 10px;"
             "text-align:right}th:first-child{text-align:left}.row{display:flex;flex-wrap:wrap;gap:8px}"
             "figure{margin:0;text-align:center;font-size:12px}img{width:128px;height:128px;"
             "border:1px solid #ddd}.missing{width:128px;height:128px;background:#fee;line-height:128px}"
             "pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:12px}.note{color:#555}"
             "tr.paper{color:#666;font-style:italic;background:#f7f7fb}tr.absent{color:#a33}"
             "tr.section th{text-align:left;background:#eee}img.plot{width:auto;height:auto;max-width:100%}"
             "summary{cursor:pointer;margin:.4em 0}")
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(report.title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>")
    paths = {"md": out / "report.md", "html": out / "report.html"}
    paths["md"].write_text("\n".join(md), encoding="utf-8")
    paths["html"].write_text(page, encoding="utf-8")
    return paths
