"""The study report: one self-contained HTML page (images inline, no network), written atomically.

It shows the flattened biopsy image (drag to pan, wheel to zoom, double-click to
reset) with a marker for each candidate the image shows, a table of all
candidates, and for each an endoscopic view rendered at its position: the eye
20 mm from the candidate into the lumen, 30 degrees off the wall's normal so
that the headlight shows its outline, with the shaded opaque
``colon-endoscopic`` transfer function.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path

import numpy as np

from latticecad.rendering import (
    Camera,
    OpenCLRayCaster,
    RenderSettings,
    ShadingModel,
    Volume,
    png_bytes,
    transfer_function_preset,
)

from .artefacts import write_text_atomically

__all__ = ["endoscopic_views", "write_study_report"]

EYE_DISTANCE_MM = 20.0
OBLIQUE_DEG = 30.0  # off the normal, so that a headlight shows the candidate's outline


def _png_base64(rgba: np.ndarray) -> str:
    return base64.b64encode(png_bytes(rgba)).decode("ascii")


def endoscopic_views(volume: Volume, candidates: list[dict], size: int = 192) -> list[np.ndarray]:
    """For each candidate (``position_lps_mm``), an endoscopic RGBA view looking at it from the lumen."""
    if not candidates:
        return []
    from latticecad.detection import wall_shape

    positions = np.array([c["position_lps_mm"] for c in candidates], dtype=np.float64)
    # The wall's normal at the scale of a polyp (the CT smoothed over 2 mm), into the tissue.
    normals = wall_shape(volume, positions, sigma_mm=2.0).normal_lps
    caster = OpenCLRayCaster(volume)
    tf = transfer_function_preset("colon-endoscopic")
    settings = RenderSettings(step_voxels=0.5, shading=ShadingModel())
    views = []
    for p, n in zip(positions, normals, strict=True):
        if not np.all(np.isfinite(n)):
            n = np.array([0.0, 1.0, 0.0])  # flat CT here: look from anterior
        side = np.cross(n, [1.0, 0.0, 0.0])
        if np.linalg.norm(side) < 1e-3:
            side = np.cross(n, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        a = np.deg2rad(OBLIQUE_DEG)
        eye = p - EYE_DISTANCE_MM * (np.cos(a) * n + np.sin(a) * side)
        up = -n
        camera = Camera(tuple(eye), tuple(p), tuple(up), size, size, "perspective", 90.0)
        views.append(caster.render(tf, camera, settings).image)
    return views


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>latticecad: {study}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }}
#viewport {{ width: 100%; height: 360px; overflow: hidden; border: 1px solid #999; position: relative;
            background: #000; cursor: grab; }}
#layer {{ position: absolute; left: 0; top: 0; transform-origin: 0 0; }}
#layer img {{ display: block; image-rendering: pixelated; }}
.marker {{ position: absolute; border: 2px solid #0f0; box-sizing: border-box; }}
.marker span {{ position: absolute; top: -1.3em; left: 0; color: #0f0; font: bold 12px sans-serif; }}
table {{ border-collapse: collapse; margin-top: 1em; }}
td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; }}
.views {{ display: flex; flex-wrap: wrap; gap: 12px; margin-top: 1em; }}
figure {{ margin: 0; text-align: center; }}
</style></head><body>
<h1>Study {study}</h1>
<p>Study Instance UID {uid}; latticecad {version}, preset {preset}; {n} candidate(s). Positions are DICOM
patient coordinates (LPS), mm. Biopsy image: columns along the colon from the rectal end, rows around it;
drag to pan, wheel to zoom, double-click to reset.</p>
<div id="viewport"><div id="layer"><img id="biopsy" alt="biopsy image" width="{w}" height="{h}"
 src="data:image/png;base64,{biopsy}">{markers}</div></div>
<table id="candidates"><tr><th>id</th><th>x</th><th>y</th><th>z</th><th>diameter mm</th><th>score</th>
<th>found by</th></tr>{rows}</table>
<div class="views">{views}</div>
<script id="candidates-json" type="application/json">{candidates_json}</script>
<script>
(function() {{
  const vp = document.getElementById("viewport"), layer = document.getElementById("layer");
  let s = Math.min(1, vp.clientWidth / {w}), x = 0, y = 0, drag = null;
  const apply = () => {{ layer.style.transform = `translate(${{x}}px, ${{y}}px) scale(${{s}})`; }};
  const reset = () => {{ s = Math.min(1, vp.clientWidth / {w}); x = 0; y = 0; apply(); }};
  vp.addEventListener("wheel", e => {{
    e.preventDefault();
    const r = vp.getBoundingClientRect(), mx = e.clientX - r.left, my = e.clientY - r.top;
    const f = e.deltaY < 0 ? 1.2 : 1 / 1.2;
    x = mx - (mx - x) * f; y = my - (my - y) * f; s *= f; apply();
  }}, {{ passive: false }});
  vp.addEventListener("mousedown", e => {{ drag = [e.clientX - x, e.clientY - y]; }});
  window.addEventListener("mouseup", () => {{ drag = null; }});
  window.addEventListener("mousemove", e => {{ if (drag) {{ x = e.clientX - drag[0]; y = e.clientY - drag[1]; apply(); }} }});
  vp.addEventListener("dblclick", reset);
  reset();
}})();
</script></body></html>
"""


def write_study_report(
    path: str | os.PathLike,
    study: str,
    candidates_doc: dict,
    biopsy_rgba: np.ndarray,
    views: list[np.ndarray],
    version: str,
) -> Path:
    """Write the report page (see the module docstring); ``candidates_doc`` is ``candidates.json``'s content."""
    candidates = candidates_doc.get("candidates", [])
    h, w = biopsy_rgba.shape[:2]
    markers, rows, figures = [], [], []
    for c in candidates:
        r0, c0, r1, c1 = c.get("biopsy_bbox", (-1, -1, -1, -1))
        cid = html.escape(str(c["id"]))
        if r0 >= 0:
            for shift in (0, -h):  # a patch across the row seam shows at the top and the bottom
                top, bottom = r0 + shift, r1 + shift
                if bottom <= 0 or top >= h:
                    continue
                markers.append(f'<div class="marker" data-id="{cid}" style="left:{c0}px;top:{max(top, 0)}px;'
                               f'width:{c1 - c0}px;height:{min(bottom, h) - max(top, 0)}px"><span>{cid}</span></div>')  # fmt: skip
        x, y, z = c["position_lps_mm"]
        source = html.escape(str(c.get("features", {}).get("source", "")))
        rows.append(f"<tr><td>{cid}</td><td>{x:.1f}</td><td>{y:.1f}</td><td>{z:.1f}</td>"
                    f"<td>{c['diameter_mm']:.1f}</td><td>{c['score']:.3f}</td><td>{source}</td></tr>")  # fmt: skip
    for c, view in zip(candidates, views, strict=False):
        cid = html.escape(str(c["id"]))
        figures.append(f'<figure><img alt="endoscopic view of {cid}" src="data:image/png;base64,{_png_base64(view)}">'
                       f"<figcaption>{cid}: {c['diameter_mm']:.1f} mm, score {c['score']:.3f}</figcaption></figure>")  # fmt: skip
    page = _PAGE.format(
        study=html.escape(study),
        uid=html.escape(str(candidates_doc.get("study_instance_uid", ""))),
        version=html.escape(version),
        preset=html.escape(str(candidates_doc.get("preset", ""))),
        n=len(candidates),
        w=w,
        h=h,
        biopsy=_png_base64(biopsy_rgba),
        markers="".join(markers),
        rows="".join(rows),
        views="".join(figures),
        candidates_json=json.dumps(candidates).replace("</", "<\\/"),
    )
    return write_text_atomically(path, page)
