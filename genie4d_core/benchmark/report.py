"""``report.html`` + ``results.json`` from the tables of :mod:`genie4d_core.benchmark.suite`.

The HTML prints each cell with :meth:`Table.cell`, results.json holds the raw values of the same rows, so the report
and the JSON agree by construction (and a test checks it)."""
from __future__ import annotations

import html
import json
from datetime import datetime, timezone
from pathlib import Path

from genie4d_core.benchmark.table import Table

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th { background: #eee; } td.text { text-align: left; }
section { margin-bottom: 2.5em; } .na { color: #a33; font-weight: 600; }
dl.meta { display: grid; grid-template-columns: max-content auto; gap: 2px 12px; font-size: 0.85em; color: #444; }
dl.meta dt { font-weight: 600; } code { background: #f4f4f4; padding: 1px 3px; }
img { max-width: 100%; border: 1px solid #ddd; }
"""


def _meta_html(meta: dict) -> str:
    items = []
    for k in ("machine", "data", "alignment", "command", "notes", "stage_wall_s"):
        if k in meta:
            v = html.escape(str(meta[k]))
            items.append(f"<dt>{k}</dt><dd>{f'<code>{v}</code>' if k == 'command' else v}</dd>")
    return f'<dl class="meta">{"".join(items)}</dl>'


def table_html(t: Table) -> str:
    head = f'<section id="{html.escape(t.key)}"><h2>{html.escape(t.title)}</h2>'
    if t.status != "ok":
        return f'{head}<p class="na" data-status="{t.status}">{html.escape(t.reason)}</p>{_meta_html(t.meta)}</section>'
    ths = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    trs = []
    for row in t.rows:
        tds = []
        for c, v in zip(t.columns, row, strict=True):
            cls = ' class="text"' if isinstance(v, str) else ""
            tds.append(f'<td{cls} data-col="{html.escape(c)}">{html.escape(t.cell(c, v))}</td>')
        trs.append(f"<tr>{''.join(tds)}</tr>")
    imgs = "".join(f'<p><img src="{html.escape(f)}" alt="{html.escape(f)}"></p>' for f in t.figures)
    return (f'{head}<table data-table="{html.escape(t.key)}"><thead><tr>{ths}</tr></thead>'
            f'<tbody>{"".join(trs)}</tbody></table>{_meta_html(t.meta)}{imgs}</section>')


def write_report(out_dir: str | Path, tables: list[Table], header: dict,
                 extra: dict | None = None) -> tuple[Path, Path]:
    """Write ``report.html`` and ``results.json`` into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    results = {"generated": stamp, **header, "tables": {t.key: t.to_json() for t in tables}, **(extra or {})}
    json_path = out / "results.json"
    json_path.write_text(json.dumps(results, indent=2, default=str))
    avail = [t for t in tables if t.status == "ok"]
    missing = [t for t in tables if t.status != "ok"]
    toc = "".join(f'<li><a href="#{t.key}">{html.escape(t.title)}</a>'
                  f'{"" if t.status == "ok" else " — <span class=na>not available</span>"}</li>' for t in tables)
    body = "".join(table_html(t) for t in tables)
    doc = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>genie4d evaluation report</title>'
           f"<style>{_STYLE}</style></head><body><h1>genie4d evaluation report</h1>"
           f"<p>Generated {stamp} by <code>{html.escape(str(header.get('command', '')))}</code>. "
           f"{len(avail)} of {len(tables)} tables available; every number below was computed in this run "
           f"(raw values in <code>results.json</code>).</p>"
           f"{_meta_html({'machine': header.get('machine', ''), 'data': header.get('data', '')})}"
           f"<ul>{toc}</ul>{body}"
           + ("<p>Missing tables appear as soon as the module of their issue exists.</p>" if missing else "")
           + "</body></html>")
    html_path = out / "report.html"
    html_path.write_text(doc)
    return html_path, json_path
