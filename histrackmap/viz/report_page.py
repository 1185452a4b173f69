"""`report.html`: one self-contained page to browse a run (no network: inline CSS, SVG and script).

- The pooled table: mAP, C-mAP and G-mAP per class and threshold (summary.json's `pooled`), over
  all scenes and per dataset.
- The scene table (scene_report rows): sortable by any column, filterable by dataset.
- Per scene a pan / zoom SVG map from its `scene_view` JSON (histrackmap.viz.scene_view: the
  GeoParquet global map, the rasterised global GT, G-mAP's verdicts, the ego path), with layer
  toggles and a hover card. Each scene's JSON sits in its own `<script type="application/json">`
  block and is parsed and drawn only when its row is clicked, so a run of 1,000 scenes loads as
  fast as its table.

The page holds what the report's files hold and nothing else (no times, no paths).
"""

from __future__ import annotations

import html
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from histrackmap.fileio import atomic_write_text
from histrackmap.viz.city_page import city_script, city_section
from histrackmap.viz.report_assets import CSS, JS

CLASS_LABELS = (("ped_crossing", "ped crossing"), ("divider", "divider"), ("boundary", "boundary"))
METRIC_LABELS = (("map", "mAP"), ("cmap", "C-mAP"), ("gmap", "G-mAP"))
SCENE_COLUMNS = (
    ("dataset", "dataset"), ("scene_id", "scene"), ("n_frames", "frames"),
    ("mAP", "mAP"), ("CmAP", "C-mAP"), ("GmAP", "G-mAP"),
    ("AP_ped", "AP ped"), ("AP_div", "AP div"), ("AP_bou", "AP bou"),
    ("CAP_ped", "CAP ped"), ("CAP_div", "CAP div"), ("CAP_bou", "CAP bou"),
    ("GmAP_ped", "G-mAP ped"), ("GmAP_div", "G-mAP div"), ("GmAP_bou", "G-mAP bou"),
    ("GMN_mGAP", "GlobalMapNet GAP"),
    ("n_gt_ped", "GT ped"), ("n_gt_div", "GT div"), ("n_gt_bou", "GT bou"),
    ("n_pred_ped", "pred ped"), ("n_pred_div", "pred div"), ("n_pred_bou", "pred bou"),
    ("error", "error"),
)
_TEXT_COLUMNS = frozenset({"dataset", "scene_id", "error"})
_COLOURS = {"divider": "#dc1e1e", "boundary": "#28a028", "ped crossing": "#1e5adc"}


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _fraction(value: float | None) -> str:
    return "&ndash;" if value is None else f"{100.0 * value:.1f}"


def _pooled_table(pooled: Mapping[str, Any] | None) -> str:
    """One row per (metric, class): AP at each threshold and the class AP (percent), then the mean."""
    if not pooled:
        return "<p>No scene was scored.</p>"
    out = ['<table class="pooled"><thead><tr><th class="t">metric</th><th class="t">class</th><th>GT</th>'
           '<th>pred</th><th>AP</th><th class="t">AP at each threshold</th></tr></thead><tbody>']
    for key, label in METRIC_LABELS:
        metric = pooled.get(key)
        if metric is None:
            continue
        for name, shown in CLASS_LABELS:
            c = metric["classes"].get(name, {})
            at = "".join(f'<span class="at">@{_e(t)} <b>{_fraction(ap)}</b></span>' for t, ap in c.get("AP_at", {}).items())
            out.append(f'<tr><td class="t m">{label}</td><td class="t">{shown}</td><td>{c.get("n_gt", 0)}</td>'
                       f'<td>{c.get("n_pred", 0)}</td><td>{_fraction(c.get("AP"))}</td><td class="t">{at}</td></tr>')
        out.append(f'<tr><td class="t m">{label}</td><td class="t"><b>mean</b></td><td></td><td></td>'
                   f'<td><b>{_fraction(metric.get("mean"))}</b></td><td class="t">over {metric.get("n_scenes", 0)} '
                   f'scene(s)</td></tr>')
    return "".join(out) + "</tbody></table>"


def _gmn_line(pooled: Mapping[str, Any] | None) -> str:
    """GlobalMapNet's GAP pooled over the scenes (runs that build city maps)."""
    if not pooled:
        return ""
    parts = "".join(f'<span class="at">{shown} <b>{_fraction(pooled.get(f"GMN_GAP_{short}"))}</b></span>'
                    for short, shown in (("ped", "ped crossing"), ("div", "divider"), ("bou", "boundary")))
    return (f'<p id="gmn">GlobalMapNet GAP (chamfer AP of the global maps, its scene_eval; not G-mAP): '
            f'<b>{_fraction(pooled.get("GMN_mGAP"))}</b> {parts}</p>')


def _cell(column: str, value: Any) -> str:
    if column in _TEXT_COLUMNS:
        css = ' class="err"' if column == "error" else ' class="t"'
        text = "" if value is None else value
        return f'<td{css} title="{_e(text)}">{_e(text)}</td>'
    if value is None:
        return '<td data-v="">&ndash;</td>'
    if isinstance(value, float):
        return f'<td data-v="{value!r}">{100.0 * value:.1f}</td>'
    return f'<td data-v="{int(value)}">{int(value)}</td>'


def _scene_table(rows: Sequence[Mapping[str, Any]]) -> str:
    head = "".join(f'<th class="t">{_e(label)}</th>' if column in _TEXT_COLUMNS else f"<th>{_e(label)}</th>"
                   for column, label in SCENE_COLUMNS)
    body = []
    for n, row in enumerate(rows):
        cells = "".join(_cell(column, row.get(column)) for column, _ in SCENE_COLUMNS)
        body.append(f'<tr data-view="{n}" data-dataset="{_e(row.get("dataset", ""))}">{cells}</tr>')
    return f'<table id="scenes"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _json_block(element_id: str, text: str) -> str:
    safe = text.replace("</", "<\\/")  # a "</script>" inside a string must not end the block
    return f'<script type="application/json" id="{element_id}">{safe}</script>'


def report_page(*, title: str, note: str, summary: Mapping[str, Any], rows: Sequence[Mapping[str, Any]],
                views: Sequence[str | None], city_rows: Sequence[Mapping[str, Any]] = (),
                city_views: Sequence[str | None] = ()) -> str:
    """The page's HTML. `rows`: scene_report rows; `views[n]`: scene n's scene_view JSON text or None."""
    if len(views) != len(rows):
        raise ValueError(f"report_page: {len(rows)} scene rows but {len(views)} scene views")
    datasets = sorted({str(r.get("dataset", "")) for r in rows})
    options = '<option value="">all datasets</option>' + "".join(f'<option value="{_e(d)}">{_e(d)}</option>'
                                                                  for d in datasets)
    sections = [f"<h2>Pooled over all scenes ({summary.get('n_scored', 0)} scored of {summary.get('n_scenes', 0)})</h2>",
                _pooled_table(summary.get("pooled")), _gmn_line(summary.get("pooled_gmn"))]
    for dataset, part in sorted((summary.get("by_dataset") or {}).items()):
        if len(datasets) > 1:
            sections += [f"<h2>{_e(dataset)} {_e(part.get('split', ''))} ({part.get('n_scored', 0)} scored)</h2>",
                         _pooled_table(part.get("pooled"))]
    legend = "".join(f'<span><i class="sw" style="background:{c}"></i>{_e(n)}</span>' for n, c in _COLOURS.items())
    legend += ('<span>faint band: GT &middot; solid: matched &middot; dashed + &times;: false positive &middot; '
               'ring: missed GT &middot; grey: not counted</span>')
    blocks = "".join(_json_block(f"view-{n}", text) for n, text in enumerate(views) if text is not None)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title><style>{CSS}</style></head>
<body><header><h1>{_e(title)}</h1><div class="note">{_e(note)}</div>
<div class="note">Metrics in percent. Click a column to sort, a row to open its scene's map.</div></header>
<main>{"".join(sections)}
<h2>Scenes (<span id="shown">{len(rows)}</span> of {len(rows)})</h2>
<p><label>dataset <select id="dataset">{options}</select></label></p>
<div class="wrap">{_scene_table(rows)}</div>
<section id="viewer"><h2 id="scene-title"></h2>
<div id="tools"><label><input type="checkbox" id="show-gt" checked> GT</label>
<label><input type="checkbox" id="show-pred" checked> predictions</label>
<label><input type="checkbox" id="show-ego" checked> ego path</label>
<label><input type="checkbox" id="show-marks" checked> FP / missed marks</label>
<button id="zoom-in" type="button">+</button><button id="zoom-out" type="button">&minus;</button>
<button id="zoom-fit" type="button">fit</button> <span id="thr" class="note"></span></div>
<div class="legend note">{legend}</div>
<svg id="map" xmlns="http://www.w3.org/2000/svg" preserveAspectRatio="xMidYMid meet"></svg></section>
{city_section(city_rows, city_views)}
</main><div id="card"></div>{blocks}<script>{JS}</script>{city_script(city_rows)}</body></html>
"""


def write_report_page(path: str | os.PathLike, **kwargs: Any) -> Path:
    """`report_page(**kwargs)` written to `path` atomically."""
    return atomic_write_text(path, report_page(**kwargs))

