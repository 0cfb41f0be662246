"""The study report: one self-contained HTML page (images inline, no network), written atomically.

What a radiologist works from, per study: a title from the study's own
headers (description, date, accession number or patient ID, each escaped);
the flattened biopsy image (drag to pan, wheel to zoom, double-click to
reset), sized to its content, with a marker on every candidate (an image
patch's box, or, for a candidate found by the area-scale route, the pixel
nearest to it, dashed); a table of the candidates with their colon region,
distance from the rectal end and size category; and per candidate an
endoscopic view and the axial, coronal and sagittal CT at it with a
crosshair, as candidates are confirmed on the 2D slices.

The endoscopic camera is aimed from the lumen at the candidate: of 97 lines
from the candidate (through its own tissue, then lumen only), the eye takes
the one with the longest free lumen, up to 1.5 diameters (at least 10 mm) so
that the whole polyp is in the 90 degree view; among nearly free lines, the
one from the lumen around the candidate, 30 degrees to the side so that the
headlight shows its outline. A head on a stalk, which the lumen surrounds,
is seen from the side or above, never through the wall.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from ..rendering import (
    Camera,
    OpenCLRayCaster,
    RenderSettings,
    ShadingModel,
    Volume,
    png_bytes,
)

from ..detection import colon_transfer_function

from ._artefacts import candidate_position, write_text_atomically
from ._logs import one_line

__all__ = ["candidate_context", "ct_crops", "endoscopic_views", "size_category",
           "write_study_report"]  # fmt: skip

OBLIQUE_DEG = 30.0  # off the line of sight from the lumen, so that a headlight shows the candidate's outline
LUMEN_HU = -600.0  # below this the cleansed CT is lumen (gas) for placing the eye
CROP_PX = 160
# A wide window, as polyps are read on 2D CT colonography slices (gas, wall and tagged fluid at once).
WINDOW_LEVEL_HU, WINDOW_WIDTH_HU = -250.0, 1500.0

def _png_base64(rgba: np.ndarray) -> str:
    return base64.b64encode(png_bytes(rgba)).decode("ascii")


def size_category(diameter_mm: float) -> str:
    """The size classes that decide management (C-RADS): ``"< 6 mm"``, ``"6-9 mm"``, ``">= 10 mm"``."""
    if not np.isfinite(diameter_mm):
        return "unknown"
    return "< 6 mm" if diameter_mm < 6.0 else "6-9 mm" if diameter_mm < 10.0 else ">= 10 mm"


def candidate_context(position_lps_mm, raster) -> dict:
    """Where a candidate lies on a flattened wall's biopsy image: the covered pixel nearest to it.

    Parameters
    ----------
    position_lps_mm : (3,) float
    raster : FlatRaster
        The biopsy image's raster.

    Returns
    -------
    dict
        ``pixel`` (row, col) of the covered pixel whose wall point is nearest (None when there is none)
        and ``pixel_distance_mm``.
    """
    p = np.asarray(position_lps_mm, dtype=np.float64)
    positions = raster.position_lps_mm
    if not np.all(np.isfinite(p)) or not raster.covered.any():
        return {"pixel": None, "pixel_distance_mm": None}
    d2 = np.where(raster.covered, np.sum((positions - p) ** 2, axis=-1), np.inf)
    row, col = np.unravel_index(int(np.nanargmin(d2)), d2.shape)
    return {"pixel": [int(row), int(col)], "pixel_distance_mm": round(float(np.sqrt(d2[row, col])), 2)}


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    return np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])


_DIRECTIONS = _fibonacci_sphere(96)


def _view_line(volume: Volume, p: np.ndarray, diameter_mm: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(eye, target) in the lumen looking at the candidate at ``p``, or None where no lumen is near.

    Every direction is tried: from ``p`` through the candidate's own tissue (up to its diameter and
    2 mm), then through lumen only. The eye goes where the free lumen is longest (up to 1.5 diameters,
    at least 10 mm), preferring, among nearly free lines, the one from the centroid of the lumen
    around the candidate, turned 30 degrees so that the headlight shows the outline. A head on a
    stalk, which the lumen surrounds, is thus seen from the side or from above, never through the wall.
    """
    want = max(10.0, 1.5 * diameter_mm)
    through = 0.5 * diameter_mm + 2.0  # the candidate's own tissue the line may cross first
    step = 0.5 * float(min(volume.spacing_mm))
    distances = np.arange(1, int((through + want) / step) + 1) * step
    # Preferred: away from the lumen's centroid around the candidate, turned to the side.
    reach = max(15.0, 2.0 * diameter_mm)
    offsets = _DIRECTIONS[:, None, :] * np.linspace(2.0, reach, 8)[None, :, None]
    lumen_near = _lumen_at(volume, (p + offsets).reshape(-1, 3)).reshape(len(_DIRECTIONS), -1)
    weight = lumen_near.sum(axis=1).astype(np.float64)
    preferred = (weight[:, None] * _DIRECTIONS).sum(axis=0)
    if np.linalg.norm(preferred) > 1e-9:
        preferred /= np.linalg.norm(preferred)
        side = np.cross(preferred, [0.0, 0.0, 1.0])
        if np.linalg.norm(side) < 1e-3:
            side = np.cross(preferred, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        a = np.deg2rad(OBLIQUE_DEG)
        preferred = np.cos(a) * preferred + np.sin(a) * side
        candidates = np.vstack([preferred, _DIRECTIONS])
    else:
        candidates = _DIRECTIONS
    points = p + candidates[:, None, :] * distances[None, :, None]
    lumen = _lumen_at(volume, points.reshape(-1, 3)).reshape(points.shape[:2])
    best, best_free, best_eye = None, 0.0, None
    for i, line in enumerate(lumen):
        first = np.flatnonzero(line)
        if first.size == 0 or distances[first[0]] > through:
            continue
        start = first[0]
        stop = np.flatnonzero(~line[start:])
        last = start + (stop[0] - 1 if stop.size else len(line) - start - 1)
        free = min(distances[last] - distances[start], want)
        # Nearly free lines tie; then the preferred (index 0) or the one most aligned with it wins.
        if best is None or free > best_free + 1.0:
            best, best_free = i, free
            best_eye = points[i, min(last, start + int(np.searchsorted(distances[start:] - distances[start], want)))]
    if best is None or best_free < 2.0:
        return None
    return best_eye, p


def _lumen_at(volume: Volume, points_lps: np.ndarray) -> np.ndarray:
    """Whether each point's nearest voxel is lumen (cleansed HU below ``LUMEN_HU``); False outside the grid."""
    zyx = np.rint(volume.lps_to_index(points_lps)).astype(np.int64)
    inside = np.all((zyx >= 0) & (zyx < np.array(volume.shape)), axis=1)
    out = np.zeros(len(points_lps), dtype=bool)
    z, y, x = zyx[inside].T
    out[inside] = volume.data[z, y, x] < LUMEN_HU
    return out


def endoscopic_views(volume: Volume, candidates: list[dict], size: int = 192) -> list[np.ndarray | None]:
    """For each candidate (``position_lps_mm``, ``diameter_mm``), an endoscopic RGBA view of it from the lumen.

    None for a candidate without a finite position or with no lumen around it.
    """
    if not candidates:
        return []
    caster = OpenCLRayCaster(volume)
    tf = colon_transfer_function("colon-endoscopic")
    settings = RenderSettings(step_voxels=0.5, shading=ShadingModel())
    views: list[np.ndarray | None] = []
    for c in candidates:
        p = candidate_position(c)
        line = None if p is None else _view_line(volume, p, float(c.get("diameter_mm") or 6.0))
        if line is None:
            views.append(None)
            continue
        eye, target = line
        sight = target - eye
        up = np.cross(sight, np.cross([0.0, 0.0, 1.0], sight))  # superior up where it can be
        if np.linalg.norm(up) < 1e-6:
            up = np.array([0.0, -1.0, 0.0])
        camera = Camera(tuple(eye), tuple(target), tuple(up / np.linalg.norm(up)), size, size, "perspective", 90.0)
        views.append(caster.render(tf, camera, settings).image)
    return views


def ct_crops(volume: Volume, position_lps_mm, field_mm: float = 50.0, size: int = CROP_PX) -> dict[str, np.ndarray]:
    """Axial, coronal and sagittal CT through a point, ``field_mm`` across, with a crosshair (RGBA, 0..1).

    Radiological display: axial seen from the feet (patient's right on the image's left, anterior up),
    coronal seen from the front (superior up), sagittal seen from the patient's left (anterior on the left).
    Sampled trilinearly in patient coordinates, so any slice direction and spacing display the same.
    """
    from scipy.ndimage import map_coordinates

    p = np.asarray(position_lps_mm, dtype=np.float64)
    offsets = (np.arange(size) + 0.5 - size / 2) * (field_mm / size)
    a, b = np.meshgrid(offsets, offsets, indexing="ij")  # a: down the image, b: across
    x, y, z = np.eye(3)
    planes = {"axial": (y, x), "coronal": (-z, x), "sagittal": (-z, y)}  # (down, across) in LPS
    out = {}
    for name, (down, across) in planes.items():
        pts = p + a[..., None] * down + b[..., None] * across
        zyx = volume.lps_to_index(pts.reshape(-1, 3)).T
        # Sampled from the volume as stored (no float copy of the whole CT for each plane).
        hu = map_coordinates(volume.data, zyx, output=np.float32, order=1, mode="constant",
                             cval=-1024.0).reshape(size, size)  # fmt: skip
        grey = np.clip((hu - (WINDOW_LEVEL_HU - WINDOW_WIDTH_HU / 2)) / WINDOW_WIDTH_HU, 0.0, 1.0)
        rgba = np.stack([grey, grey, grey, np.ones_like(grey)], axis=-1)
        c, gap, arm = size // 2, max(4, size // 16), max(10, size // 6)
        for lo, hi in ((c - gap - arm, c - gap), (c + gap, c + gap + arm)):  # a crosshair open at the centre
            rgba[c, lo:hi, :3] = (0.0, 1.0, 0.0)
            rgba[lo:hi, c, :3] = (0.0, 1.0, 0.0)
        out[name] = rgba.astype(np.float32)
    return out


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>latticecad: {title}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }}
.viewport {{ width: 100%; max-height: 480px; overflow: hidden; border: 1px solid #999;
            position: relative; background: #000; cursor: grab; }}
.layer {{ position: absolute; left: 0; top: 0; transform-origin: 0 0; }}
.layer img {{ display: block; image-rendering: pixelated; }}
.segment h2 {{ font-size: 1.05em; margin: 1em 0 0.3em; }}
.marker {{ position: absolute; border: 2px solid #0f0; box-sizing: border-box; }}
.marker.nearest {{ border-style: dashed; border-color: #0ff; }}
.marker span {{ position: absolute; top: -1.3em; left: 0; color: #0f0; font: bold 12px sans-serif; }}
.marker.nearest span {{ color: #0ff; }}
table {{ border-collapse: collapse; margin-top: 1em; }}
td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; }}
.candidate {{ display: flex; flex-wrap: wrap; gap: 10px; margin-top: 1em; align-items: flex-end; }}
.candidate h3 {{ width: 100%; margin: 0.6em 0 0; font-size: 1em; }}
figure {{ margin: 0; text-align: center; font-size: 0.85em; }}
.warning {{ color: #a40; }}
</style></head><body>
<h1>{title}</h1>
<p>{subtitle}latticecad {version}, preset {preset}; {n} candidate(s). Positions are DICOM patient
coordinates (LPS), mm. One biopsy image per lumen segment, from the rectal end: columns along the colon,
rows around it; drag to pan, wheel to zoom, double-click to reset. Solid boxes: candidates found on the
image; dashed: the wall point nearest to a candidate found in 3D.</p>
{segments}
{skipped}<table id="candidates"><tr><th>id</th><th>x</th><th>y</th><th>z</th><th>diameter mm</th><th>size</th>
<th>score</th><th>segment</th><th>region (estimated)</th><th>from anal verge mm</th><th>found by</th></tr>{rows}</table>
<div class="views">{views}</div>
<script id="candidates-json" type="application/json">{candidates_json}</script>
<script>
document.querySelectorAll(".viewport").forEach(vp => {{
  const layer = vp.querySelector(".layer"), img = vp.querySelector("img");
  const w = +img.getAttribute("width"), h = +img.getAttribute("height");
  let s = 1, x = 0, y = 0, drag = null;
  const apply = () => {{ layer.style.transform = `translate(${{x}}px, ${{y}}px) scale(${{s}})`; }};
  const reset = () => {{
    s = Math.min(4, vp.clientWidth / w); x = 0; y = 0;  // fill the width (narrow images up to 4x)
    vp.style.height = Math.max(40, Math.min(480, Math.ceil(h * s))) + "px";  // fits the image: no black band
    apply();
  }};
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
  window.addEventListener("resize", reset);
  reset();
}});
</script></body></html>
"""


def _title(study_title: dict, fallback: str) -> tuple[str, str]:
    """(title, subtitle) HTML from the study's header values, each escaped."""
    parts = [study_title.get("StudyDescription") or study_title.get("SeriesDescription") or f"Study {fallback}"]
    date = study_title.get("StudyDate", "")
    if len(date) == 8 and date.isdigit():
        parts.append(f"{date[:4]}-{date[4:6]}-{date[6:]}")
    if study_title.get("AccessionNumber"):
        parts.append(f"accession {study_title['AccessionNumber']}")
    elif study_title.get("PatientID"):
        parts.append(f"patient ID {study_title['PatientID']}")
    title = html.escape(", ".join(parts))
    return title, f"Output folder {html.escape(fallback)}. "


def write_study_report(
    path: str | os.PathLike,
    candidates_doc: dict,
    images: dict,
    volume: Volume,
    version: str,
    *,
    ct: Volume | None = None,
    study_title: dict | None = None,
    on_warning: Callable[[str], None] | None = None,
) -> Path:
    """Write the report page (see the module docstring).

    Parameters
    ----------
    candidates_doc : dict
        ``candidates.json``'s content: each candidate's ``segment`` places it on that segment's image;
        ``segments.analysed`` orders the images (rectal end first).
    images : dict of int to BiopsyImage
        Each analysed segment's biopsy image, by its label.
    volume : Volume
        The cleansed CT, for the endoscopic views.
    ct : Volume, optional
        The CT as acquired, for the slices (default ``volume``): tagged fluid shows as radiologists read it.
    study_title : dict, optional
        Header values for the title (``StudyDescription``, ``StudyDate``, ``AccessionNumber``, ``PatientID``).
    on_warning : callable, optional
        Told about each view that could not be made (the page says so too).
    """
    warn = on_warning or (lambda message: None)
    candidates = candidates_doc.get("candidates", [])
    order = [int(label) for label in (candidates_doc.get("segments") or {}).get("analysed", []) if int(label) in images]
    order += [label for label in images if label not in order]
    markers: dict[int, list[str]] = {label: [] for label in order}
    rows, sections, without_view = [], [], []
    try:
        views = endoscopic_views(volume, candidates)
    except Exception as exc:  # noqa: BLE001 - the views are a courtesy; the page stands without them
        warn(one_line(f"endoscopic views: {type(exc).__name__}: {exc}"))
        views = [None] * len(candidates)
    for c, view in zip(candidates, views, strict=True):
        cid = html.escape(str(c["id"]))
        position = candidate_position(c)
        finite = position is not None
        label = c.get("segment", order[0] if order else None)
        image = images.get(label)
        r0, c0, r1, c1 = c.get("biopsy_bbox", (-1, -1, -1, -1))
        where = (candidate_context([np.nan] * 3 if position is None else position, image.raster)
                 if image is not None else {"pixel": None})  # fmt: skip
        if image is not None and r0 >= 0:
            h = image.rgba.shape[0]
            for shift in (0, -h):  # a patch across the row seam shows at the top and the bottom
                top, bottom = r0 + shift, r1 + shift
                if bottom <= 0 or top >= h:
                    continue
                markers[label].append(f'<div class="marker" data-id="{cid}" style="left:{c0}px;top:{max(top, 0)}px;'
                                      f'width:{c1 - c0}px;height:{min(bottom, h) - max(top, 0)}px"><span>{cid}</span></div>')  # fmt: skip
        elif where["pixel"] is not None:
            row, col = where["pixel"]
            half = max(4, int(round(0.5 * float(c.get("diameter_mm") or 6.0) / image.raster.column_mm)))
            markers[label].append(f'<div class="marker nearest" data-id="{cid}" style="left:{max(col - half, 0)}px;'
                                  f'top:{max(row - half, 0)}px;width:{2 * half}px;height:{2 * half}px"><span>{cid}</span></div>')  # fmt: skip
        else:
            warn(f"candidate {c['id']}: no position to mark on the biopsy image")
        x, y, z = (f"{v:.1f}" for v in position) if finite else ("", "", "")
        source = html.escape(str((c.get("features") or {}).get("source", "")))
        diameter = float(c.get("diameter_mm") or np.nan)
        region = html.escape(str(c.get("region") or "unknown"))
        verge = c.get("from_anal_verge_mm")
        rows.append(f"<tr><td>{cid}</td><td>{x}</td><td>{y}</td><td>{z}</td><td>{diameter:.1f}</td>"
                    f"<td>{html.escape(size_category(diameter))}</td><td>{c['score']:.3f}</td>"
                    f"<td>{'' if label is None else int(label)}</td><td>{region}</td>"
                    f"<td>{'' if verge is None else f'{float(verge):.0f}'}</td><td>{source}</td></tr>")  # fmt: skip
        figures = []
        if view is not None:
            figures.append(f'<figure><img class="endoscopic" alt="endoscopic view of {cid}" '
                           f'src="data:image/png;base64,{_png_base64(view)}"><figcaption>endoscopic</figcaption></figure>')  # fmt: skip
        else:
            figures.append(f'<figure class="warning">no endoscopic view of {cid}: no lumen around it</figure>')
            without_view.append(str(c["id"]))
        if finite:
            field = max(40.0, 4.0 * diameter) if np.isfinite(diameter) else 40.0
            for plane, crop in ct_crops(volume if ct is None else ct, position, field_mm=field).items():
                figures.append(f'<figure><img class="slice" alt="{plane} CT at {cid}" '
                               f'src="data:image/png;base64,{_png_base64(crop)}">'
                               f"<figcaption>{plane}, {field:.0f} mm</figcaption></figure>")  # fmt: skip
        sections.append(f'<section class="candidate" id="candidate-{cid}"><h3>{cid}: {diameter:.1f} mm '
                        f"({html.escape(size_category(diameter))}), score {c['score']:.3f}, {region}"
                        f"</h3>{''.join(figures)}</section>")  # fmt: skip
    segments = []
    for label in order:
        rgba = images[label].rgba
        h, w = rgba.shape[:2]
        length = w * images[label].raster.column_mm
        segments.append(f'<section class="segment" id="segment-{label}"><h2>Segment {label} (its flat map '
                        f'{length:.0f} mm long)</h2><div class="viewport"><div class="layer"><img class="biopsy" '
                        f'alt="biopsy image of segment {label}" width="{w}" height="{h}" '
                        f'src="data:image/png;base64,{_png_base64(rgba)}">{"".join(markers[label])}</div></div></section>')  # fmt: skip
    if without_view:  # one warning for all of them
        shown = ", ".join(without_view[:5]) + (f" and {len(without_view) - 5} more" if len(without_view) > 5 else "")
        warn(f"no endoscopic view of {len(without_view)} candidate(s) ({shown}): no lumen around them to look from")
    skipped_rows = [f"<li>segment {int(g['label'])} ({float(g['volume_ml']):.0f} ml): {html.escape(str(g['reason']))}</li>"
                    for g in (candidates_doc.get("segments") or {}).get("skipped", [])]  # fmt: skip
    skipped = (f'<div id="skipped-segments" class="warning"><p>Not searched (no candidates can come from '
               f"these lumen segments):</p><ul>{''.join(skipped_rows)}</ul></div>" if skipped_rows else "")  # fmt: skip
    cut_at = [str(end) for end in candidates_doc.get("colon_cut_at") or []]
    if cut_at:
        skipped = (f'<div id="colon-incomplete" class="warning"><p>Incomplete colon: the scan range cuts through '
                   f"the colon at its {html.escape(' and '.join(cut_at))} end. The colon beyond the field was not "
                   "imaged and not searched.</p></div>" + skipped)  # fmt: skip
    title, subtitle = _title(study_title or {}, str(candidates_doc.get("study", "")))
    uid = candidates_doc.get("study_instance_uid")
    subtitle += f"Study Instance UID {html.escape(str(uid))}; " if uid else "No Study Instance UID in the series; "
    page = _PAGE.format(
        title=title,
        subtitle=subtitle,
        version=html.escape(version),
        preset=html.escape(str(candidates_doc.get("preset", ""))),
        n=len(candidates),
        segments="".join(segments),
        rows="".join(rows),
        views="".join(sections),
        skipped=skipped,
        candidates_json=json.dumps(candidates).replace("</", "<\\/"),
    )
    return write_text_atomically(path, page)
