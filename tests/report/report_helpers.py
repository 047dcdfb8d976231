"""Helpers shared by the report tests."""
from __future__ import annotations

import io
import re
from html.parser import HTMLParser
from typing import List, Sequence

import numpy as np


def decode_png(data: bytes) -> np.ndarray:
    """PNG bytes -> ``(H, W, C)`` uint8 (raises if not a PNG)."""
    from PIL import Image

    image = Image.open(io.BytesIO(data))
    assert image.format == "PNG"
    return np.asarray(image.convert("RGB"))


class PageParser(HTMLParser):
    """Sections (id -> image sources) and tables (id -> rows of cell texts) of a page."""

    def __init__(self):
        super().__init__()
        self.sections, self.tables, self.external = {}, {}, []
        self._section, self._table, self._row, self._cell = None, None, None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self._section = attrs["id"]
            self.sections[self._section] = []
        elif tag == "img":
            self.sections[self._section].append(attrs["src"])
        elif tag == "table":
            self._table = attrs.get("id", f"table{len(self.tables)}")
            self.tables[self._table] = []
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = ""
        for name in ("src", "href"):
            if name in attrs and not attrs[name].startswith(("data:", "#")):
                self.external.append(attrs[name])

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr":
            self.tables[self._table].append(self._row)
        elif tag == "table":
            self._table = None


UNIT = re.compile(r"(\([^()]+\)|\[[^\[\]]+\])\s*$")  # "name (unit)" or "name [unit]"


def is_number(text: str) -> bool:
    """Whether a tick label or table cell reads as a number (matplotlib writes U+2212 for minus)."""
    try:
        float(text.replace("\u2212", "-"))
    except ValueError:
        return False
    return True


def axis_problems(figure) -> List[str]:
    """What a reader would miss on a drawn figure's axes: an axis with tick labels but no label,
    or one with numeric ticks whose label has no unit in brackets or parentheses. Axes switched
    off (images) are skipped; categorical axes (text ticks) need a label only."""
    figure.draw_without_rendering()
    problems = []
    for axes in figure.axes:
        if not axes.axison:
            continue
        for name, axis, label in (("x", axes.xaxis, axes.get_xlabel()), ("y", axes.yaxis, axes.get_ylabel())):
            ticks = [tick.get_text() for tick in axis.get_ticklabels() if tick.get_text()]
            if not axis.get_visible() or not ticks:
                continue
            where = f"{axes.get_title() or 'axes'} {name}"
            if not label:
                problems.append(f"{where}: no label")
            elif all(is_number(tick) for tick in ticks) and not UNIT.search(label):
                problems.append(f"{where}: {label!r} has no unit")
    return problems


def small_texts(figure, dpi: float, page_width_px: float, minimum_pt: float = 10.0) -> List[tuple]:
    """``(text, size)`` of every visible text smaller than ``minimum_pt`` points once the
    figure is saved at ``dpi`` and shrunk to at most ``page_width_px`` wide (as the page shows it)."""
    from matplotlib.text import Text

    figure.draw_without_rendering()
    fit = min(1.0, page_width_px / (figure.get_figwidth() * dpi))
    return [(text.get_text(), text.get_fontsize() * fit) for text in figure.findobj(Text)
            if text.get_visible() and text.get_text().strip() and text.get_fontsize() * fit < minimum_pt - 1e-9]


def legend_overlaps(figure) -> List[str]:
    """Every legend of a drawn figure that overlaps a bar (window extents of the artists after
    a draw) or reaches outside the figure."""
    figure.draw_without_rendering()
    renderer = figure.canvas.get_renderer()
    legends = list(figure.legends) + [axes.get_legend() for axes in figure.axes if axes.get_legend()]
    problems = []
    for legend in legends:
        box = legend.get_window_extent(renderer)
        if not (figure.bbox.x0 <= box.x0 and box.x1 <= figure.bbox.x1 and figure.bbox.y0 <= box.y0
                and box.y1 <= figure.bbox.y1):
            problems.append(f"legend {box} reaches outside the figure {figure.bbox}")
        for axes in figure.axes:
            bars = [bar for container in axes.containers for bar in getattr(container, "patches", [])
                    if bar.get_width() > 0 and bar.get_height() > 0]
            problems += [f"legend {box} covers a bar {bar.get_window_extent(renderer)}" for bar in bars
                         if box.overlaps(bar.get_window_extent(renderer))]
    return problems


def unitless_columns(rows: Sequence[Sequence[str]]) -> List[str]:
    """Headers of a table (``rows``: header first, as PageParser reads it) over numeric columns
    (every cell a number or a dash) without a unit in brackets or parentheses."""
    header, *body = rows
    missing = []
    for index, name in enumerate(header):
        cells = [row[index] for row in body if row[index] not in ("—", "")]
        if cells and all(is_number(cell) for cell in cells) and not UNIT.search(name):
            missing.append(name)
    return missing
