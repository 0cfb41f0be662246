"""Where on the colon a candidate lies: its segment's place in the course, its region, its distance from the anal verge.

A colon in CT colonography often comes in several lumen segments (a collapsed
stretch, a fold that closes the lumen, the scan range). Each segment is
flattened on its own; this module chains their centre lines into one course
from the rectum to the caecum and names the region of every point on it, the
way radiologists report a polyp's location:

* The segments are ordered so that the gaps between consecutive ends are
  shortest (a collapsed stretch is a short jump); of the chain's two free ends,
  the one farther to the patient's right is the caecum (the caecum lies in the
  right iliac fossa, the rectum in the midline).
* The **splenic flexure** is the course's highest point on the patient's left,
  the **hepatic flexure** its highest on the right; between them lies the
  transverse colon.
* Before the splenic flexure, the **descending** colon is the left-sided
  stretch above the iliac crest (taken at 45 % of the course's craniocaudal
  extent); below it, the sigmoid; the first 150 mm from the anal verge are the
  **rectum** (the clinical convention, where the rectal end is in the field).
* After the hepatic flexure, the last 60 mm before the caecal pole are the
  **caecum** (its typical length), the rest the ascending colon.

The distance from the anal verge is measured along the course (gaps bridged by
straight lines); it is ``None`` when the scan range cuts the colon's inferior
end (the rectal end is not in the field).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import PipelineError

__all__ = ["COLON_REGIONS", "ColonCourse", "chain_segments", "segment_centreline"]

COLON_REGIONS = ("rectum", "sigmoid", "descending", "transverse", "ascending", "caecum")
RECTUM_MM = 150.0  # from the anal verge: the rectosigmoid junction by clinical convention
CAECUM_MM = 60.0  # from the caecal pole: the caecum's typical length
ILIAC_CREST_SHARE = 0.45  # of the course's craniocaudal extent, from its lowest point
_BIN_MM = 5.0  # centre-line samples along each flattened segment


def segment_centreline(vertices_lps_mm: np.ndarray, along_mm: np.ndarray, length_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A flattened segment's centre line: the centroid of its wall ring every ~5 mm along it.

    Parameters
    ----------
    vertices_lps_mm : (n, 3) float
        The wall's vertices.
    along_mm : (n,) float
        Their flat coordinate along the colon (``uv_mm[:, 0]``), in ``[0, length_mm]``.
    length_mm : float

    Returns
    -------
    s_mm : (k,) float
        Position along the segment of each sample.
    points_lps_mm : (k, 3) float
    """
    v = np.asarray(vertices_lps_mm, dtype=np.float64)
    s = np.asarray(along_mm, dtype=np.float64)
    bins = max(1, int(np.ceil(max(float(length_mm), 1e-9) / _BIN_MM)))
    index = np.clip((s / max(float(length_mm), 1e-9) * bins).astype(np.int64), 0, bins - 1)
    count = np.bincount(index, minlength=bins)
    sums = np.stack([np.bincount(index, weights=v[:, k], minlength=bins) for k in range(3)], axis=1)
    s_sums = np.bincount(index, weights=s, minlength=bins)
    keep = count > 0
    return s_sums[keep] / count[keep], sums[keep] / count[keep, None]


@dataclass(frozen=True)
class ColonCourse:
    """The analysed segments chained from the rectum to the caecum.

    Attributes
    ----------
    order : tuple of int
        Indices of the segments (as given to :func:`chain_segments`), rectal end first.
    samples : tuple of (s_mm, course_mm) array pairs
        Per segment (by its index): its centre-line samples' flat coordinate and their course distance,
        the length along the centre line in 3D (mm) from the rectal end.
    length_mm : float
        The course from its rectal end to the caecal pole (gaps included).
    rectal_end_in_field : bool
        Whether the course starts at the anal verge (the scan range does not cut the colon's inferior end).
    splenic_mm, hepatic_mm : float or None
        Course distance of the flexures (None where the course has no point on that side).
    descending_from_mm : float or None
        Where the descending colon begins.
    """

    order: tuple[int, ...]
    samples: tuple[tuple[np.ndarray, np.ndarray], ...]
    length_mm: float
    rectal_end_in_field: bool
    splenic_mm: float | None
    hepatic_mm: float | None
    descending_from_mm: float | None

    def course_mm(self, segment: int, s_mm: float) -> float:
        """The course distance of the point at ``s_mm`` along segment ``segment`` (its own flat coordinate)."""
        s, course = self.samples[segment]
        return float(np.interp(s_mm, s, course))

    def region(self, course_mm: float) -> str:
        """The colon region at a course distance (one of :data:`COLON_REGIONS`)."""
        d = float(course_mm)
        if self.hepatic_mm is not None and d > self.hepatic_mm:
            return "caecum" if self.length_mm - d <= CAECUM_MM else "ascending"
        if self.splenic_mm is not None and d >= self.splenic_mm:
            return "transverse"
        if self.rectal_end_in_field and d <= RECTUM_MM:
            return "rectum"
        if self.descending_from_mm is not None and d >= self.descending_from_mm:
            return "descending"
        return "sigmoid"

    def from_anal_verge_mm(self, course_mm: float) -> float | None:
        """The distance from the anal verge along the course; None when the rectal end is not in the field."""
        return float(course_mm) if self.rectal_end_in_field else None


def _greedy_chain(ends: list[tuple[np.ndarray, np.ndarray]]) -> tuple[list[int], list[bool]]:
    """Chain segments by attaching, again and again, the free end nearest to either end of the chain."""
    order, flips = [0], {0: False}
    left = set(range(1, len(ends)))
    while left:
        head = ends[order[0]][1 if flips[order[0]] else 0]
        tail = ends[order[-1]][0 if flips[order[-1]] else 1]
        # (gap, segment, which of its ends, at the tail?)
        _, k, e, at_tail = min((float(np.linalg.norm(ends[k][e] - point)), k, e, at_tail)
                               for k in left for e in (0, 1) for at_tail, point in ((True, tail), (False, head)))
        # At the tail the segment must start there (flipped if it is its end); at the head, end there.
        flips[k] = (e == 1) if at_tail else (e == 0)
        if at_tail:
            order.append(k)
        else:
            order.insert(0, k)
        left.remove(k)
    return order, [flips[k] for k in range(len(ends))]


def chain_segments(centrelines: list[tuple[np.ndarray, np.ndarray]], *, inferior_cut: bool = False,
                   midline_x_mm: float | None = None) -> ColonCourse:
    """Order segments into one course and find its landmarks (see the module docstring).

    Parameters
    ----------
    centrelines : list of (s_mm, points_lps_mm)
        Per segment, from :func:`segment_centreline`.
    inferior_cut : bool
        The scan range cuts the colon's inferior end: the course does not start at the anal verge.
    midline_x_mm : float, optional
        The patient's midline (LPS x; e.g. the body's centroid). Default: the middle of the course's
        left-right extent, which is only right when the course reaches both sides.
    """
    n = len(centrelines)
    if n == 0:
        raise PipelineError("chain_segments needs at least one segment")
    ends = [(pts[0], pts[-1]) for _, pts in centrelines]
    # The chain with the shortest gaps: every order and direction for up to 6 segments (46 080
    # chains), nearest free end first beyond.
    if n <= 6:
        best: tuple[float, tuple[int, ...], tuple[bool, ...]] | None = None
        for order in itertools.permutations(range(n)):
            for flips in itertools.product((False, True), repeat=n):
                gaps = sum(float(np.linalg.norm(ends[a][0 if flips[a] else 1] - ends[b][1 if flips[b] else 0]))
                           for a, b in zip(order[:-1], order[1:], strict=True))  # fmt: skip
                if best is None or gaps < best[0] - 1e-9:
                    best = (gaps, order, flips)
        _, order, flips = best
    else:
        order, flips = _greedy_chain(ends)
    order, flips = list(order), list(flips)
    first = ends[order[0]][1 if flips[order[0]] else 0]
    last = ends[order[-1]][0 if flips[order[-1]] else 1]
    if first[0] < last[0]:  # LPS +x is the patient's left: the start lies right of the end, so it is the caecum
        order.reverse()
        flips = [not f for f in flips]
    # Course distances: the 3D length of the centre lines (the flat s is conformal, not mm along
    # the colon), with straight lines across the gaps.
    samples: list = [None] * n
    points, course = [], []
    d = 0.0
    previous_end = None
    for i in order:
        s, pts = centrelines[i]
        s_ordered, pts_ordered = (s[::-1], pts[::-1]) if flips[i] else (s, pts)
        if previous_end is not None:
            d += float(np.linalg.norm(pts_ordered[0] - previous_end))
        steps = np.linalg.norm(np.diff(pts_ordered, axis=0), axis=1)
        along = d + np.concatenate([[0.0], np.cumsum(steps)])
        # np.interp wants increasing s: store each segment's samples in its own s order.
        samples[i] = (s, along[::-1].copy() if flips[i] else along)
        points.append(pts_ordered)
        course.append(along)
        d = float(along[-1])
        previous_end = pts_ordered[-1]
    p = np.concatenate(points)
    c = np.concatenate(course)
    x_mid = 0.5 * (p[:, 0].min() + p[:, 0].max()) if midline_x_mm is None or not np.isfinite(midline_x_mm) else midline_x_mm
    z_lo, z_hi = float(p[:, 2].min()), float(p[:, 2].max())
    left, right = p[:, 0] > x_mid, p[:, 0] < x_mid
    splenic = float(c[left][np.argmax(p[left, 2])]) if left.any() else None
    hepatic = float(c[right][np.argmax(p[right, 2])]) if right.any() else None
    if splenic is not None and hepatic is not None and hepatic < splenic:
        splenic = hepatic = None  # no recognisable transverse colon: name by the left/right halves below
    descending_from = None
    if splenic is not None:
        crest = z_lo + ILIAC_CREST_SHARE * (z_hi - z_lo)
        before = np.flatnonzero(c <= splenic)
        low = before[(p[before, 2] < crest) | ~left[before]]
        descending_from = float(c[low.max()]) if low.size else float(c[before.min()])
    return ColonCourse(tuple(order), tuple(samples), float(d), not inferior_cut, splenic, hepatic, descending_from)
