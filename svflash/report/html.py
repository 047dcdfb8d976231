"""A self-contained HTML page: sections with headings, tables and base64-embedded PNGs.

    page = html_page("svflash report", [Section("views", "Photos and renders", image_tag(png, "views"))])
"""
from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from typing import Iterable, Sequence

__all__ = ["Section", "escape", "image_tag", "table_html", "preformatted", "paragraph", "html_page", "PAGE_WIDTH_PX"]

PAGE_WIDTH_PX = 1100  # the body's width: wider images are shrunk to it (and their text with them)
STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: PAGE_WIDTHpx; color: #222; background: #fff; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: .85em; margin: .6em 0; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; } pre { background: #f7f7f7; padding: .8em; overflow: auto; font-size: .8em; }
nav a { margin-right: 1em; }
""".replace("PAGE_WIDTH", str(PAGE_WIDTH_PX))


@dataclass
class Section:
    """One ``<section id=...>`` with an ``<h2>`` heading and an HTML body."""
    id: str
    heading: str
    body: str


def escape(text: object) -> str:
    return html.escape(str(text), quote=True)


def image_tag(png: bytes, alt: str) -> str:
    """An ``<img>`` holding ``png`` as a base64 data URI."""
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{data}">'


def _cell(value: object) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.6g}"
    return escape(value)


def table_html(header: Sequence[str], rows: Iterable[Sequence[object]], table_id: str = "") -> str:
    """An HTML table; floats to 6 significant digits, None as a dash."""
    attribute = f' id="{escape(table_id)}"' if table_id else ""
    head = "".join(f"<th>{escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table{attribute}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def preformatted(text: str) -> str:
    return f"<pre>{escape(text)}</pre>"


def paragraph(text: str) -> str:
    return f"<p>{escape(text)}</p>"


def html_page(title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The whole page: title, a navigation line and the sections, with inline CSS only."""
    navigation = " ".join(f'<a href="#{escape(s.id)}">{escape(s.heading)}</a>' for s in sections)
    parts = [f'<section id="{escape(s.id)}"><h2>{escape(s.heading)}</h2>\n{s.body}\n</section>' for s in sections]
    lead = f"<p>{escape(subtitle)}</p>" if subtitle else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>\n"
            f"<h1>{escape(title)}</h1>{lead}<nav>{navigation}</nav>\n" + "\n".join(parts) + "\n</body></html>\n")
