"""Reports as one list of blocks (headings, paragraphs, tables, pictures), written both as markdown
(pictures linked by relative path) and as one self-contained HTML page (pictures embedded as base64
data URIs), so that the two say the same. Used by the quickstart's report and `ecd report --mode failures`."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Block:
    kind: str  # "h1", "h2", "p", "table" (rows: the header row, then the body rows), "img" (path, caption)
    text: str = ""
    rows: tuple[tuple[str, ...], ...] = ()
    path: Path | None = None


def image_data(path: Path) -> str:
    """A PNG file as a data URI."""
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def to_markdown(blocks: list[Block], base: Path) -> str:
    """Markdown of the blocks; pictures are linked relative to `base` (the folder the markdown file is in)."""
    out = []
    for b in blocks:
        if b.kind in ("h1", "h2"):
            out.append(("# " if b.kind == "h1" else "## ") + b.text)
        elif b.kind == "p":
            out.append(b.text)
        elif b.kind == "table":
            head, *body = b.rows
            out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            out += ["| " + " | ".join(r) + " |" for r in body]
        elif b.kind == "img" and b.path is not None:
            out.append(f"![{b.text}]({Path(b.path).resolve().relative_to(Path(base).resolve())})")
            out.append(f"*{b.text}*")
        out.append("")
    return "\n".join(out)


def to_html(blocks: list[Block], title: str) -> str:
    """One HTML page of the blocks, every picture embedded."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>"
             "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
             "table{border-collapse:collapse;font-size:0.85em}td,th{border:1px solid #ccc;padding:3px 8px}"
             "th{background:#f3f3f3}img{max-width:100%}figcaption{font-size:0.85em;color:#555}"
             "</style></head><body>"]  # fmt: skip
    for b in blocks:
        if b.kind in ("h1", "h2"):
            parts.append(f"<{b.kind}>{html.escape(b.text)}</{b.kind}>")
        elif b.kind == "p":
            parts.append(f"<p>{html.escape(b.text)}</p>")
        elif b.kind == "table":
            head, *body = b.rows
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body]
            parts.append("</table>")
        elif b.kind == "img" and b.path is not None:
            parts.append(f"<figure><img src='{image_data(b.path)}' alt='{html.escape(b.text)}'>"
                         f"<figcaption>{html.escape(b.text)}</figcaption></figure>")  # fmt: skip
    parts.append("</body></html>")
    return "\n".join(parts)
