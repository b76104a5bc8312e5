"""``treeloc report``: one self-contained HTML page of a map (and its matches, its survey).

The page loads nothing from the network: figures are inline SVG (matplotlib) or inline PNG, the
plan view is hand-made SVG whose points carry their attributes (native hover tooltips, and a
click shows them in a panel), and the little JavaScript is inline. No WebGL. The number of
plants (features of the map's ``trees`` layer) is in the element ``#n-plants``.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from treeloc.treemap import TreeMap

__all__ = ["build_report"]

#: beyond these, the page samples (and says so): a browser chokes on 10^6 SVG circles
MAX_PLAN_POINTS = 20_000
MAX_ROW_FIGURES = 40

_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
.facts span{margin-right:1.5em}.plan{display:flex;gap:1em;align-items:flex-start}
#plan{border:1px solid #ccc;background:#fafafa}#details{min-width:16em;font-size:.9em}
circle.plant{cursor:pointer}circle.plant:hover{stroke:#d62728;stroke-width:2}
circle.missing{fill:none;stroke:#d62728}figure{margin:.5em 0}img,svg.fig{max-width:100%}
.note{color:#666;font-size:.85em}
"""

_JS = """
(function(){
  var panel=document.getElementById('details');
  document.querySelectorAll('circle.plant').forEach(function(c){
    c.addEventListener('click',function(){
      var d=c.dataset,rows=[];
      for(var k in d){rows.push('<tr><th>'+k+'</th><td>'+d[k]+'</td></tr>');}
      panel.innerHTML='<table>'+rows.join('')+'</table>';
    });
  });
  document.body.setAttribute('data-ready','1');
})();
"""


def _svg_of(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.StringIO()
    fig.savefig(buf, format="svg")
    plt.close(fig)
    text = buf.getvalue()
    start = text.find("<svg")
    return text[start:].replace("<svg", '<svg class="fig"', 1)


def _png_of(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode()
    return f'<img alt="figure" src="data:image/png;base64,{data}">'


def _features(tree_map: TreeMap) -> dict[str, np.ndarray]:
    """The features of the ``trees`` layer: plants where the map has them, else per-side trees."""
    plants = getattr(tree_map, "plants", None)
    if plants is not None and len(plants):
        cols = {
            c: np.asarray(getattr(plants, c)) for c in ("plant_id", "x", "y", "height", "width")
        }
        cols["n_sides"] = np.asarray(getattr(plants, "n_sides", np.ones(len(plants), int)))
        cols["status"] = np.asarray(getattr(plants, "status", np.full(len(plants), "present")))
        return cols
    t = tree_map.trees
    n = len(t)
    return {
        "plant_id": t.tree_id,
        "x": t.x,
        "y": t.y,
        "height": t.height,
        "width": t.width,
        "n_sides": np.ones(n, dtype=np.int64),
        "status": np.full(n, "present"),
    }


def _plan_svg(tree_map: TreeMap, feats: dict[str, np.ndarray]) -> tuple[str, str]:
    x, y = feats["x"], feats["y"]
    paths = list(tree_map.rows.paths)
    allx = np.concatenate([x, *[p[:, 0] for p in paths]]) if paths else x
    ally = np.concatenate([y, *[p[:, 1] for p in paths]]) if paths else y
    if allx.size == 0:
        return '<svg id="plan" width="10" height="10"></svg>', ""
    x0, x1, y0, y1 = allx.min(), allx.max(), ally.min(), ally.max()
    span = max(x1 - x0, y1 - y0, 1.0)
    size = 760.0
    pad = 12.0

    def px(a: np.ndarray) -> np.ndarray:
        return pad + (a - x0) / span * (size - 2 * pad)

    def py(b: np.ndarray) -> np.ndarray:
        return size - pad - (b - y0) / span * (size - 2 * pad)

    parts = [
        f'<svg id="plan" xmlns="http://www.w3.org/2000/svg" width="{size:.0f}" height="{size:.0f}">'
    ]
    for rid, p in zip(tree_map.rows.row_id, paths, strict=False):
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px(p[:, 0]), py(p[:, 1]), strict=True))
        parts.append(
            f'<polyline points="{pts}" fill="none" stroke="#aaa" stroke-width="1">'
            f"<title>row pass {int(rid)}</title></polyline>"
        )
    n = x.size
    pick = np.arange(n)
    note = ""
    if n > MAX_PLAN_POINTS:
        pick = np.sort(np.random.default_rng(0).choice(n, MAX_PLAN_POINTS, replace=False))
        note = f"plan view shows {MAX_PLAN_POINTS:,} of {n:,} plants (a random sample)"
    h = feats["height"]
    hmax = max(float(np.max(h)) if h.size else 1.0, 1e-6)
    r_scale = (size - 2 * pad) / span
    for i in pick:
        g = int(200 - 140 * min(float(h[i]) / hmax, 1.0))
        status = str(feats["status"][i])
        r = max(2.0, min(8.0, 0.25 * float(feats["width"][i]) * r_scale))
        attrs = {
            "plant": int(feats["plant_id"][i]),
            "height": f"{float(h[i]):.2f} m",
            "width": f"{float(feats['width'][i]):.2f} m",
            "n_sides": int(feats["n_sides"][i]),
            "status": status,
            "x": f"{float(x[i]):.2f}",
            "y": f"{float(y[i]):.2f}",
        }
        data = " ".join(
            f'data-{k.replace("_", "-")}="{html.escape(str(v))}"' for k, v in attrs.items()
        )
        tip = ", ".join(f"{k} {v}" for k, v in attrs.items())
        cls = "plant missing" if status == "missing" else "plant"
        parts.append(
            f'<circle class="{cls}" cx="{px(x[i : i + 1])[0]:.1f}" cy="{py(y[i : i + 1])[0]:.1f}" '
            f'r="{r:.1f}" '
            f'fill="rgb(40,{g},60)" {data}><title>{html.escape(tip)}</title></circle>'
        )
    parts.append("</svg>")
    return "".join(parts), note


def build_report(
    tree_map: TreeMap,
    matches: dict[str, np.ndarray] | None = None,
    survey_trees: Any | None = None,
    history: dict[str, np.ndarray] | None = None,
    title: str = "treeloc report",
) -> str:
    """The report page as one HTML string (module docstring).

    Parameters
    ----------
    tree_map : TreeMap
    matches : MATCHES.csv columns (``tree_id``, ``probability``), optional
    survey_trees : treeloc.pipeline.SurveyTrees of the map's survey, optional (side views)
    history : HISTORY.csv columns (``plant_id``, ``survey_id``, ``height``), optional
    """
    from treeloc import __version__
    from treeloc.viz import matches_figure, points_figure, row_figure

    feats = _features(tree_map)
    n_plants = int(feats["x"].size)
    plan, plan_note = _plan_svg(tree_map, feats)
    esc = html.escape
    prov = tree_map.provenance
    inputs = ", ".join(
        esc(Path(str(i.get("path", ""))).name)
        for i in prov.get("inputs", [])
        if isinstance(i, dict)
    )
    body = [
        f"<h1>{esc(title)}</h1>",
        '<p class="facts">',
        f'<span><b id="n-plants">{n_plants}</b> plants</span>',
        f"<span><b>{tree_map.n_trees}</b> trees seen per row side</span>",
        f"<span><b>{len(tree_map.rows)}</b> row passes</span>",
        f"<span>made by treeloc {esc(str(prov.get('treeloc_version', '?')))} from "
        f"{inputs or 'unknown inputs'}</span>",
        f"<span>report by treeloc {esc(__version__)}</span></p>",
        "<h2>Plan view</h2>",
        '<div class="plan">' + plan + '<div id="details"><p class="note">Hover a plant for its '
        "attributes; click to pin them here.</p></div></div>",
    ]
    if plan_note:
        body.append(f'<p class="note">{esc(plan_note)}</p>')
    if matches is not None:
        body += [
            "<h2>Localisation</h2>",
            f"<figure>{_svg_of(matches_figure(tree_map, matches))}</figure>",
        ]
    if history is not None and len(history.get("plant_id", [])):
        body += ["<h2>Plant history</h2>", f"<figure>{_svg_of(_history_figure(history))}</figure>"]
    body.append("<h2>Row passes: profile and segmentation</h2>")
    rows = [int(r) for r in tree_map.rows.row_id]
    if len(rows) > MAX_ROW_FIGURES:
        body.append(f'<p class="note">first {MAX_ROW_FIGURES} of {len(rows)} row passes</p>')
    passes = {p.row.row_id: p for p in survey_trees.passes} if survey_trees is not None else {}
    for rid in rows[:MAX_ROW_FIGURES]:
        if int(rid) not in tree_map.rows.slices:
            continue
        body.append(
            f'<h3 id="row-{rid}">Row pass '
            f"{rid}</h3><figure>{_svg_of(row_figure(tree_map, rid))}</figure>"
        )
        if rid in passes:
            body.append(f"<figure>{_png_of(points_figure(passes[rid]))}</figure>")
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>"
        + "\n".join(body)
        + f"<script>{_JS}</script></body></html>"
    )


def _history_figure(history: dict[str, np.ndarray]) -> Any:
    from treeloc.viz import _plt

    plt = _plt()
    pid = np.asarray(history["plant_id"])
    sid = np.asarray(history["survey_id"])
    h = np.asarray(history["height"], dtype=np.float64)
    fig, ax = plt.subplots(figsize=(10, 3.5))
    ids, counts = np.unique(pid, return_counts=True)
    shown = ids[np.argsort(-counts, kind="stable")][:30]
    for p in shown:
        m = pid == p
        order = np.argsort(sid[m])
        ax.plot(sid[m][order], h[m][order], marker="o", lw=0.8, ms=3)
    surveys = np.unique(sid)
    ax.set_xticks(surveys)  # survey ids are whole numbers
    ax.set_xlim(surveys[0] - 0.5, surveys[-1] + 0.5)
    ax.set_xlabel("survey")
    ax.set_ylabel("height [m]")
    ax.set_title(f"height over surveys ({shown.size} of {ids.size} plants shown)")
    fig.tight_layout()
    return fig
