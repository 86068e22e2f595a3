"""One self-contained HTML report: figures, calibration, quality, settings, source, exports.

No network: the styles and scripts are inlined. The interactive 3-D view uses plotly.js taken from
the installed ``plotly`` package (MIT license), stored gzip-compressed and unpacked in the browser
(``DecompressionStream``) so that the page stays near 3 MB; the static figures carry the same
information for printing and for browsers without WebGL. Every number shown in the calibration
table also sits, at full precision, in a ``data-value`` attribute.
"""

from __future__ import annotations

import base64
import datetime as dt
import gzip
import html
import io as _io
from pathlib import Path

import numpy as np

from ..version import __version__
from ..calibration import CONVENTION, Calibration
from ..quality import GOOD
from .text import number
from ..output import strict_json
from . import figures

MAX_3D = 4000


def _png(fig) -> str:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    figures._plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def plotly_js() -> bytes | None:
    try:
        import plotly
    except ImportError:
        return None
    p = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    return p.read_bytes() if p.exists() else None


def _cell(v):
    return f'<td class="num" data-value="{float(v)!r}">{number(v)}</td>'


def _view_data(raw, cal):
    idx = figures.decimate(len(raw), max_points=MAX_3D)
    x = raw[idx]
    h = cal.apply(x)
    X, Y, Z = figures._ellipsoid_mesh(cal, n=20)
    r = lambda a: np.round(a, 6).tolist()  # noqa: E731
    return {"raw": r(x.T), "cal": r(h.T), "mesh": [r(X), r(Y), r(Z)], "field": cal.field,
            "units": cal.units or "raw units", "cal_units": cal.calibrated_units or cal.units or "raw units"}


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1180px;padding:16px 24px;
color:#1b1b1b;line-height:1.4}
h1{font-size:1.5em;margin:.2em 0}h2{font-size:1.15em;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:1.4em}
table{border-collapse:collapse;margin:.4em 0}td,th{border:1px solid #d0d0d0;padding:3px 8px;font-size:.92em}
td.num{font-family:ui-monospace,Menlo,Consolas,monospace;text-align:right}th{background:#f2f2f2;text-align:left}
.ok{color:#1d6b35;font-weight:600}.high{color:#a4161a;font-weight:600}
.warn{background:#fff4e5;border-left:4px solid #d9822b;padding:6px 10px;margin:4px 0}
.good{background:#eaf6ec;border-left:4px solid #2e7d32;padding:6px 10px}
img{max-width:100%;border:1px solid #e3e3e3;margin:6px 0}pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:.85em}
details{margin:4px 0}summary{cursor:pointer;font-weight:600}button{font-size:.85em;margin-left:8px}
#view3d{width:100%;height:560px;border:1px solid #e3e3e3}.meta{color:#555;font-size:.9em}
@media print{#view3d,#view-note,button{display:none}details{page-break-inside:avoid}img{page-break-inside:avoid;
max-height:95vh}details>pre{display:block}body{max-width:none}}
"""

_JS = """
async function spherecalView(){
  const note=document.getElementById('view-note');
  const data=JSON.parse(document.getElementById('view-data').textContent);
  const gz=document.getElementById('plotly-gz');
  if(!gz){note.textContent='plotly is not installed where this report was made: see the static figures';return;}
  if(typeof DecompressionStream==='undefined'){
    note.textContent='this browser cannot unpack the 3-D view; the static figures show the same clouds';return;}
  const bin=Uint8Array.from(atob(gz.textContent.trim()),c=>c.charCodeAt(0));
  const text=await new Response(new Blob([bin]).stream().pipeThrough(new DecompressionStream('gzip'))).text();
  const s=document.createElement('script');s.textContent=text;document.head.appendChild(s);
  const pts=(a,name,color)=>({type:'scatter3d',mode:'markers',name:name,x:a[0],y:a[1],z:a[2],
    marker:{size:2,color:color,opacity:0.6}});
  const traces=[pts(data.raw,'raw ('+data.units+')','#1f3a60'),
    {type:'surface',x:data.mesh[0],y:data.mesh[1],z:data.mesh[2],opacity:0.15,showscale:false,
     colorscale:[[0,'#888'],[1,'#888']],name:'fitted ellipsoid',hoverinfo:'skip'},
    Object.assign(pts(data.cal,'calibrated ('+data.cal_units+')','#d1495b'),{visible:'legendonly'})];
  const layout={margin:{l:0,r:0,t:30,b:0},scene:{aspectmode:'data'},legend:{x:0,y:1},
    title:{text:'drag to rotate; click a legend entry to show or hide it',font:{size:13}}};
  await Plotly.newPlot('view3d',traces,layout,{displaylogo:false,responsive:true});
  note.textContent='';document.getElementById('view3d').dataset.ready='1';
}
function copyText(id){navigator.clipboard.writeText(document.getElementById(id).textContent);}
window.addEventListener('load',()=>{spherecalView().catch(e=>{document.getElementById('view-note').textContent=
  'the 3-D view could not start ('+e+'); the static figures show the same clouds';});});
"""


def build(raw: np.ndarray, cal: Calibration, *, source: dict | None = None, time=None, title: str | None = None) -> str:
    """The report as one HTML string."""
    from ..export import FORMATS, export

    q = cal.quality
    src = source or cal.metadata.get("source") or {}
    u, cu = cal.units or "raw units", cal.calibrated_units or cal.units or "raw units"
    parts = ["<!doctype html><html lang='en'><head><meta charset='utf-8'>",
             f"<title>{html.escape(title or 'spherecal calibration report')}</title><style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>{html.escape(title or 'spherecal calibration report')}</h1>")
    parts.append(f"<p class='meta'>{html.escape(cal.sensor or 'sensor')} &middot; model {html.escape(cal.model)} &middot; "
                 f"method {html.escape(cal.method)} &middot; spherecal {__version__} &middot; "
                 f"{dt.datetime.now().strftime('%Y-%m-%d %H:%M')}</p>")
    if src:
        parts.append(f"<p class='meta'>input <b id='src-name'>{html.escape(str(src.get('name', src.get('path', ''))))}</b>"
                     f" ({html.escape(str(src.get('format', '')))}, {src.get('rows', len(raw))} rows, columns "
                     f"{html.escape(', '.join(map(str, src.get('columns', []))))}), sha256 "
                     f"<code id='src-sha'>{html.escape(str(src.get('sha256', '')))}</code></p>")
    # calibration
    parts.append("<h2>Calibration</h2>")
    parts.append(f"<p>Convention: <code>{html.escape(CONVENTION)}</code>, |calibrated| &asymp; field.</p>")
    parts.append("<table id='calibration'><tr><th></th><th>x</th><th>y</th><th>z</th><th>unit</th></tr>")
    parts.append("<tr><th>offset</th>" + "".join(_cell(v) for v in cal.offset) + f"<td>{html.escape(u)}</td></tr>")
    for i, row in enumerate(cal.matrix):
        parts.append(f"<tr><th>matrix row {i + 1}</th>" + "".join(_cell(v) for v in row) +
                     f"<td>{html.escape(cu)} per {html.escape(u)}</td></tr>")
    parts.append(f"<tr><th>field</th>{_cell(cal.field)}<td colspan='2'></td><td>{html.escape(cu)}</td></tr></table>")
    if q is not None and q.offset_std and np.all(np.isfinite(q.offset_std)):
        parts.append("<p class='meta'>offset standard deviation: " +
                     ", ".join(number(v, 3) for v in q.offset_std) + f" {html.escape(u)}</p>")
    # quality
    if q is not None:
        parts.append("<h2>Quality</h2>")
        if q.warnings:
            parts += [f"<div class='warn'>{html.escape(w)}</div>" for w in q.warnings]
        else:
            parts.append("<div class='good'>No warnings: the calibration is well determined by these readings.</div>")
        rows = [("readings", f"{q.n_samples} ({q.n_outliers} set aside as outliers; {html.escape(q.basis)})"),
                ("residual before", f"{number(q.residual_before_percent, 3)} %"),
                ("residual after (RMS of |calibrated| - field)",
                 f"<span id='q-residual'>{number(q.residual_rms_percent, 4)}</span> %"),
                ("cross-validated residual", f"{number(q.residual_rms_cv_percent, 4)} %"),
                ("noise", f"{number(q.noise_percent, 3)} %"),
                ("coverage", f"<span id='q-coverage'>{q.coverage_percent:.0f}</span> % of 100 equal-area cells"),
                ("predicted norm error, whole sphere", f"{number(q.predicted_norm_error_percent, 3)} % RMS, max "
                                                       f"{number(q.predicted_norm_error_max_percent, 3)} %"),
                ("predicted direction / heading error", f"{number(q.predicted_direction_error_deg, 3)} / "
                                                        f"{number(q.predicted_heading_error_deg, 3)} deg"),
                ("residual correlation time", f"{number(q.correlation_time, 3)} readings")]
        for key, label in (("gaps_percent", "gaps"), ("variance_percent", "variance"), ("wobble_percent", "wobble"),
                           ("fit_error_percent", "fit error")):
            v = getattr(q, key)
            ok = v is not None and np.isfinite(v) and v < GOOD[key]
            rows.append((f"MotionCal {label} (good below {GOOD[key]:g} %)",
                         f"{number(v, 3)} % <span class='{'ok' if ok else 'high'}'>{'ok' if ok else 'high'}</span>"))
        parts.append("<table id='quality'>" + "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows) + "</table>")
        for hld in q.held:
            parts.append(f"<p class='meta'>held: {html.escape(hld)}</p>")
    veh = cal.metadata.get("vehicle")
    if isinstance(veh, dict) and isinstance(veh.get("comparison"), dict):
        from .text import vehicle_lines

        verdict = veh["comparison"].get("verdict")
        keep = verdict in ("fine", "this-flight-only", "neither")
        parts.append("<h2>The vehicle's current calibration</h2>")
        parts.append(f"<div id='vehicle-verdict' class='{'warn' if keep else 'good'}'>verdict <b>{html.escape(str(verdict))}"
                     f"</b>: {html.escape(str(veh['comparison'].get('summary', '')))}</div>")
        parts.append("<pre id='vehicle'>" + html.escape("\n".join(vehicle_lines(veh))) + "</pre>")
    # figures
    parts.append("<h2>Figures</h2>")
    captions = {"clouds": "Before / after: the raw cloud on its fitted ellipsoid, the calibrated cloud on the sphere.",
                "coverage": "Coverage of the 100 equal-area cells by calibrated directions.",
                "residuals": "Magnitude error before and after, and against time.",
                "uncertainty": "Predicted norm error over the whole sphere, from the fit's covariance."}
    for k in figures.FIGURES:
        parts.append(f"<figure><img alt='{k}' id='fig-{k}' src='data:image/png;base64,{_png(figures.figure(k, raw, cal, time))}'>"
                     f"<figcaption class='meta'>{captions[k]}</figcaption></figure>")
    # 3-D view
    parts.append("<h2>Interactive 3-D view</h2><p id='view-note' class='meta'>loading the 3-D view...</p><div id='view3d'></div>")
    parts.append(f"<script id='view-data' type='application/json'>{strict_json(_view_data(raw, cal))}</script>")
    js = plotly_js()
    if js is not None:
        parts.append("<script id='plotly-gz' type='application/octet-stream'>" +
                     base64.b64encode(gzip.compress(js, 9)).decode() + "</script>")
        parts.append("<p class='meta'>3-D view: plotly.js (c) Plotly, Inc., MIT license, from the installed plotly package.</p>")
    # settings and exports
    parts.append("<h2>Fit settings</h2><pre id='settings'>" +
                 html.escape(strict_json(cal.metadata.get("fit", {}), indent=1)) + "</pre>")
    parts.append("<h2>Exports</h2><p class='meta'>Each states its own formula; copy the one your firmware or "
                 "autopilot reads.</p>")
    for fmt in FORMATS:
        try:
            text, warns = export(cal, fmt)
        except Exception as exc:  # an export that does not apply is shown as such
            text, warns = f"not available: {exc}", []
        w = "".join(f"<div class='warn'>{html.escape(x)}</div>" for x in warns)
        parts.append(f"<details><summary>{fmt}<button onclick=\"copyText('export-{fmt}')\">copy</button></summary>{w}"
                     f"<pre id='export-{fmt}'>{html.escape(text)}</pre></details>")
    parts.append(f"<script>{_JS}</script></body></html>")
    return "".join(parts)
