"""The colon course: segments chained from the rectum to the caecum, regions and distances from the anal verge."""

import numpy as np
import pytest

from latticecad.pipeline import PipelineError
from latticecad.pipeline._colon_course import CAECUM_MM, RECTUM_MM, chain_segments, segment_centreline

# A colon frame in LPS mm (+x patient left, +z superior): rectum in the midline pelvis, sigmoid, descending
# on the left, splenic flexure high on the left, transverse, hepatic flexure on the right, ascending, caecum.
_FRAME = np.array([
    [0, 60, 0], [0, 50, 100], [40, 30, 140], [110, 20, 170],  # rectum, sigmoid
    [120, 30, 230], [120, 30, 330],  # descending
    [110, 0, 380],  # splenic flexure
    [0, -60, 330],  # transverse
    [-110, 0, 360],  # hepatic flexure
    [-120, 30, 260], [-115, 25, 170],  # ascending, caecum
], dtype=np.float64)  # fmt: skip


def _polyline(points: np.ndarray, step_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_mm`` along a polyline, and their arc length (as a flat s would run)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], step_mm)
    return s, np.stack([np.interp(s, arc, points[:, k]) for k in range(3)], axis=1)


def _course_at(course, segment, s_mm):
    return course.course_mm(segment, s_mm)


def test_one_whole_colon_is_named_from_the_rectum_to_the_caecum_whichever_way_it_was_flattened():
    s, pts = _polyline(_FRAME)
    for line in ((s, pts), (s, pts[::-1])):  # the flat map's s may start at either end
        course = chain_segments([line])
        assert course.rectal_end_in_field and course.length_mm == pytest.approx(s[-1], rel=1e-3)
        arc = s[-1]
        by_region = {course.region(d) for d in np.linspace(0, arc, 200)}
        assert by_region == {"rectum", "sigmoid", "descending", "transverse", "ascending", "caecum"}
        assert course.region(RECTUM_MM - 5) == "rectum" and course.region(RECTUM_MM + 10) == "sigmoid"
        assert course.region(arc - CAECUM_MM + 5) == "caecum" and course.region(arc - CAECUM_MM - 20) == "ascending"
        # The flexures are the highest points on each side.
        splenic = course.splenic_mm
        np.testing.assert_allclose(pts[int(np.argmin(np.abs(s - splenic)))], _FRAME[6], atol=1.5)
        assert course.region(splenic - 10) == "descending" and course.region(splenic + 10) == "transverse"
        # A point's course distance does not depend on the direction of its segment's s.
        d = course.course_mm(0, s[100])
        assert d == pytest.approx(s[100] if line[1] is pts else arc - s[100], abs=1.5)


def test_segments_in_any_order_chain_across_their_gaps():
    s, pts = _polyline(_FRAME)
    cut = np.searchsorted(s, 420.0), np.searchsorted(s, 450.0)  # a collapsed stretch of 30 mm
    first = (s[: cut[0]], pts[: cut[0]])
    second = (s[cut[1]:] - s[cut[1]], pts[cut[1]:][::-1])  # flattened the other way round, its own s
    course = chain_segments([second, first])
    assert course.order == (1, 0)
    assert course.length_mm == pytest.approx(s[-1], abs=3.0)  # the gap is bridged by a straight line
    # The last sample of the second segment (in its own s) is its rectal-side end, just past the gap.
    assert course.course_mm(0, second[0][-1]) == pytest.approx(s[cut[1]], abs=3.0)
    assert course.region(course.course_mm(0, 0.0)) == "caecum"


def test_an_inferior_cut_gives_no_anal_verge_distance_and_no_rectum():
    s, pts = _polyline(_FRAME[1:])
    course = chain_segments([(s, pts)], inferior_cut=True)
    assert not course.rectal_end_in_field and course.from_anal_verge_mm(10.0) is None
    assert course.region(10.0) == "sigmoid"


def test_a_segment_on_one_side_only_and_a_single_sample():
    s, pts = _polyline(_FRAME[4:7])  # the descending colon up to the splenic flexure
    course = chain_segments([(s, pts)], midline_x_mm=0.0)
    assert course.hepatic_mm is None and course.splenic_mm == pytest.approx(course.length_mm, abs=1.0)
    assert {course.region(d) for d in np.linspace(RECTUM_MM + 1, course.length_mm - 1, 20)} == {"descending"}
    one = chain_segments([(np.array([0.0]), np.array([[0.0, 0.0, 0.0]]))])
    assert one.length_mm == 0.0 and one.region(0.0) in ("rectum", "transverse", "sigmoid")
    with pytest.raises(PipelineError, match="at least one segment"):
        chain_segments([])


def test_ring_centroids_follow_the_tube():
    # A straight tube along z, radius 10 mm: the centroid of each ring lies on the axis.
    z, theta = np.meshgrid(np.linspace(0, 100, 101), np.linspace(0, 2 * np.pi, 32, endpoint=False), indexing="ij")
    v = np.stack([10 * np.cos(theta), 10 * np.sin(theta), z], axis=-1).reshape(-1, 3)
    s, pts = segment_centreline(v, z.ravel(), 100.0)
    np.testing.assert_allclose(pts[:, :2], 0.0, atol=1e-9)
    assert np.all(np.diff(s) > 0) and s[0] < 5 and s[-1] > 95


def test_many_segments_chain_nearest_end_first():
    """Beyond six segments the exhaustive search gives way to chaining the nearest free end."""
    s, pts = _polyline(_FRAME)
    cuts = np.linspace(0, len(s), 9).astype(int)  # eight pieces with 6 mm collapsed gaps between them
    pieces = [(s[a + 3 : b - 3] - s[a + 3], pts[a + 3 : b - 3]) for a, b in zip(cuts[:-1], cuts[1:])]
    rng = np.random.default_rng(5)
    shuffled = [pieces[i] if i % 2 else (pieces[i][0], pieces[i][1][::-1]) for i in range(8)]
    perm = rng.permutation(8)
    course = chain_segments([shuffled[i] for i in perm])
    # The chain runs through the pieces in anatomical order, rectum first.
    assert [int(perm[k]) for k in course.order] == list(range(8))
    assert course.length_mm == pytest.approx(s[-1], rel=0.02)
    assert course.region(5.0) == "rectum" and course.region(course.length_mm - 5.0) == "caecum"
