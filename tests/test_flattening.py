"""The centre line of the colon (the first piece of the flattening stage)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from latticecad.flattening import extract_centreline
from latticecad.flattening.errors import CentreLineError
from latticecad.rendering import Volume
from latticecad.segmentation import SegmentationError, find_segment_ends, segment_colon
from latticecad.synthetic_phantoms import make_phantom
from scipy.spatial import cKDTree


@pytest.fixture(scope="module")
def segmented():
    phantom = make_phantom(seed=3, preset="tiny")
    return phantom, segment_colon(phantom.volume, surfaces=False)


def test_centreline_follows_the_true_centre_line(segmented):
    phantom, result = segmented
    line = extract_centreline(phantom.volume, find_segment_ends(phantom.volume, result.labels, 1), step_mm=1.0)
    np.testing.assert_allclose(np.diff(line.arc_mm), 1.0, rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(line.tangents, axis=1), 1.0)
    # Consecutive samples are about one step apart in space too (the spline is resampled by arc).
    np.testing.assert_allclose(
        np.linalg.norm(np.diff(line.points_lps_mm, axis=0), axis=1), 1.0, rtol=0.02
    )
    assert (
        line.points_lps_mm[0, 2] <= line.points_lps_mm[-1, 2]
    )  # from the inferior end
    idx = np.rint(phantom.volume.lps_to_index(line.points_lps_mm)).astype(int)
    assert np.mean(result.labels[idx[:, 0], idx[:, 1], idx[:, 2]] == 1) > 0.98
    distance, _ = cKDTree(phantom.truth.centreline_lps_mm).query(line.points_lps_mm)
    assert distance.mean() < 3.0
    assert (
        abs(line.length_mm - phantom.truth.colon_length_mm)
        < 0.1 * phantom.truth.colon_length_mm
    )
    assert np.all(np.diff(line.spline_parameter) > 0)


def test_each_segment_of_a_collapsed_colon_has_its_centre_line():
    phantom = make_phantom(seed=2, preset="tiny", collapsed=True)
    result = segment_colon(phantom.volume, surfaces=False)
    lengths = [
        extract_centreline(phantom.volume, find_segment_ends(phantom.volume, result.labels, s.label)).length_mm
        for s in result.lumen.segments
    ]
    assert len(lengths) == 2 and min(lengths) > 30
    assert sum(lengths) < 1.1 * phantom.truth.colon_length_mm


def test_centreline_errors_name_the_problem(segmented):
    phantom, result = segmented
    ends = find_segment_ends(phantom.volume, result.labels, 1)
    with pytest.raises(SegmentationError, match="7"):  # the segmentation finds no segment 7 to give ends of
        find_segment_ends(phantom.volume, result.labels, 7)
    with pytest.raises(CentreLineError, match="do not match"):
        extract_centreline(Volume(np.zeros((4, 4, 4), np.int16), (1, 1, 1)), ends)
    with pytest.raises(CentreLineError, match="empty"):
        extract_centreline(phantom.volume, dataclasses.replace(ends, mask=np.zeros_like(ends.mask)))
    with pytest.raises(CentreLineError, match="step_mm"):
        extract_centreline(phantom.volume, ends, step_mm=0)


# --- Conformal flattening (Ricci flow) -------------------------------------------------------

from latticecad.flattening import FlatteningError, flatten_colon, flatten_surface, register_cameras, ricci_flow
from latticecad.flattening._ricci import cylinder_targets
from latticecad.flattening._harmonic import harmonic_cylinder_map
from latticecad.flattening._intrinsic import intrinsic_delaunay, is_delaunay
from latticecad.flattening._mesh import lobachevsky
from latticecad.flattening._mesh import (
    corner_angles,
    cotan_laplacian,
    cotangents,
    side_lengths,
    triangle_areas,
    vertex_angle_sums,
)
from latticecad.flattening._ricci import _energy, _gradient, scaled_lengths
from latticecad.synthetic_phantoms import tube_mesh
from scipy.integrate import quad


def _tube_modulus(radius, n_around, length, n_rings):
    """Width/height of a straight tube of staggered n-gon rings, which is intrinsically flat.

    Developed, each ring is a straight line of n chords; consecutive rings are
    the triangles' height apart, which includes the half-step stagger's radial offset.
    """
    chord = 2 * radius * np.sin(np.pi / n_around)
    dz = length / (n_rings - 1)
    ring_gap = np.hypot(dz, radius * (1 - np.cos(np.pi / n_around)))
    return n_around * chord / ((n_rings - 1) * ring_gap)


@pytest.mark.parametrize(
    "x", [1e-6, 0.1, 0.7, np.pi / 2, 2.5, np.pi - 1e-6, np.pi, 4.0, -1.3, 10.0]
)
def test_lobachevsky_matches_its_integral(x):
    """Л(x) = -∫_0^x log|2 sin t| dt, integrated piecewise between the log singularities at k pi."""
    lo, hi = min(0.0, x), max(0.0, x)
    cuts = [
        k * np.pi
        for k in range(int(np.floor(lo / np.pi)), int(np.ceil(hi / np.pi)) + 1)
        if lo < k * np.pi < hi
    ]
    pts = [lo, *cuts, hi]
    integral = sum(
        quad(lambda t: -np.log(abs(2 * np.sin(t))), a, b, limit=200)[0]
        for a, b in zip(pts[:-1], pts[1:], strict=True)
    )
    assert lobachevsky(np.array([x]))[0] == pytest.approx(
        np.sign(x) * integral, abs=1e-12
    )


def test_lobachevsky_is_odd_periodic_and_zero_at_multiples_of_half_pi():
    x = np.linspace(-7, 7, 1001)
    np.testing.assert_allclose(lobachevsky(-x), -lobachevsky(x), atol=1e-15)
    np.testing.assert_allclose(lobachevsky(x + np.pi), lobachevsky(x), atol=1e-13)
    np.testing.assert_allclose(
        lobachevsky(np.array([0.0, np.pi / 2, np.pi])), 0.0, atol=1e-15
    )
    assert lobachevsky(np.array([np.pi / 6]))[0] == pytest.approx(
        0.5 * 1.0149416064096536, abs=1e-15
    )  # Cl2(pi/3) / 2, the maximum


def test_corner_angles_of_slivers_and_degenerate_triangles():
    angles, degenerate = corner_angles(
        np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [1.0, 1.0, 3.0], [1.0, 1e-9, 1.0]])
    )
    np.testing.assert_allclose(angles[0], np.pi / 3)
    # sides 3 (corner0->1), 4 (1->2), 5 (2->0): the right angle faces side 5, at corner 1.
    assert angles[1, 1] == pytest.approx(np.pi / 2)
    assert not degenerate[:2].any() and degenerate[2] and not degenerate[3]
    # Side 2 (corner 2 -> 0) is too long: the angle pi sits at corner 1, the others are 0.
    np.testing.assert_array_equal(angles[2], [0.0, np.pi, 0.0])
    assert angles[3].sum() == pytest.approx(np.pi, abs=1e-15)
    assert angles[3, 0] == pytest.approx(
        1e-9, rel=1e-6
    )  # facing the tiny side 1, accurately
    np.testing.assert_allclose(angles.sum(axis=1), np.pi, atol=1e-14)


@pytest.fixture(scope="module")
def bumpy_tube():
    return tube_mesh(length_mm=80, radius_mm=10, n_around=32, bend=1.5, fold_depth=0.3, bumps=3, jitter=0.6, seed=4)


def test_intrinsic_delaunay_keeps_the_surface_and_makes_weights_non_negative(
    bumpy_tube,
):
    m = bumpy_tube
    tri = intrinsic_delaunay(m.vertices_lps_mm, m.faces)
    assert tri.flips > 0 and is_delaunay(tri)
    before = side_lengths(m.vertices_lps_mm, m.faces)
    assert triangle_areas(tri.lengths).sum() == pytest.approx(
        triangle_areas(before).sum(), rel=1e-12
    )
    sums_before = vertex_angle_sums(
        m.faces, corner_angles(before)[0], len(m.vertices_lps_mm)
    )
    sums_after = vertex_angle_sums(
        tri.faces, corner_angles(tri.lengths)[0], tri.n_vertices
    )
    np.testing.assert_allclose(
        sums_after, sums_before, atol=1e-11
    )  # curvature is intrinsic
    cot = cotangents(tri.lengths).ravel()
    h = np.flatnonzero(tri.twin >= 0)
    assert np.all(cot[h] + cot[tri.twin[h]] >= -1e-9)


def test_energy_gradient_and_hessian_match_finite_differences(bumpy_tube):
    m = bumpy_tube
    tri = intrinsic_delaunay(m.vertices_lps_mm, m.faces)
    n = tri.n_vertices
    theta = cylinder_targets(n, np.r_[m.boundary_loops])
    rng = np.random.default_rng(0)
    u = rng.normal(0, 0.1, n)
    lengths = scaled_lengths(tri.faces, tri.lengths, u)
    grad, _ = _gradient(tri.faces, lengths, theta)
    hess = cotan_laplacian(tri.faces, cotangents(lengths), n)
    d = rng.normal(0, 1, n)
    eps = 1e-6
    log0 = np.log(tri.lengths)
    e_plus = _energy(tri.faces, log0, u + eps * d, theta)[0]
    e_minus = _energy(tri.faces, log0, u - eps * d, theta)[0]
    assert (e_plus - e_minus) / (2 * eps) == pytest.approx(grad @ d, rel=1e-6)
    g_plus, _ = _gradient(
        tri.faces, scaled_lengths(tri.faces, tri.lengths, u + eps * d), theta
    )
    g_minus, _ = _gradient(
        tri.faces, scaled_lengths(tri.faces, tri.lengths, u - eps * d), theta
    )
    np.testing.assert_allclose(
        (g_plus - g_minus) / (2 * eps), hess @ d, atol=1e-6 * np.abs(hess @ d).max()
    )


def test_straight_tube_flattens_exactly():
    m = tube_mesh(length_mm=100, radius_mm=10, n_around=32)
    flat = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    assert flat.flow.iterations == 0  # already flat: nothing to do
    assert flat.checks.modulus == pytest.approx(
        _tube_modulus(10, 32, 100, len(m.axis_lps_mm)), rel=1e-12
    )
    assert flat.checks.modulus_harmonic == pytest.approx(flat.checks.modulus, rel=1e-9)
    assert flat.checks.boundary_straightness < 1e-9 and flat.checks.seam_mismatch < 1e-9
    summary = flat.distortion.summary()
    assert (
        summary["max_angle_error_deg"] < 1e-6
        and summary["max_quasi_conformal"] < 1 + 1e-9
    )
    np.testing.assert_allclose(
        flat.wall_area_per_flat_area, 1.0, rtol=1e-9
    )  # a developable surface
    # Area-preserving scale on a developable tube: the height is the tube's length up to the
    # polygon's area deficit.
    assert flat.height_mm == pytest.approx(100.0, rel=2e-3)


def test_bumpy_tube_is_a_rectangle_that_the_harmonic_map_confirms(bumpy_tube):
    m = bumpy_tube
    flat = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    c = flat.checks
    assert c.max_angle_error_rad < 1e-10
    assert c.boundary_straightness < 1e-9 and c.seam_mismatch < 1e-9
    assert (
        c.modulus_relative_difference < 5e-3
    )  # a 6k-face mesh; ~1e-3 at 100k faces (benchmark)
    assert c.inverted_faces == 0 and c.inverted_flat_faces == 0
    # The rectangle: s from 0 (first loop) to the height, t periodic in [0, width).
    s, t = flat.uv_mm[:, 0], flat.uv_mm[:, 1]
    np.testing.assert_allclose(s[m.boundary_loops[0]], 0.0, atol=1e-8 * flat.height_mm)
    np.testing.assert_allclose(
        s[m.boundary_loops[1]], flat.height_mm, atol=1e-8 * flat.height_mm
    )
    assert s.min() >= -1e-8 and s.max() <= flat.height_mm * (1 + 1e-8)
    assert t.min() >= 0 and t.max() < flat.width_mm
    # Orientation: seen from the lumen, every face keeps its turning sense.
    fu = flat.face_uv_mm
    signed = (fu[:, 1, 0] - fu[:, 0, 0]) * (fu[:, 2, 1] - fu[:, 0, 1]) - (
        fu[:, 2, 0] - fu[:, 0, 0]
    ) * (fu[:, 1, 1] - fu[:, 0, 1])
    assert np.all(signed > 0)
    # Areas in millimetres: the flat area equals the wall area, and the scale maps one onto the other.
    wall = triangle_areas(side_lengths(m.vertices_lps_mm, m.faces))
    flat_area = 0.5 * signed
    assert flat_area.sum() == pytest.approx(wall.sum(), rel=1e-9)
    scale = flat.wall_area_per_flat_area[m.faces].mean(axis=1)
    assert (flat_area * scale).sum() == pytest.approx(wall.sum(), rel=0.02)
    assert np.corrcoef(np.log(wall / flat_area), np.log(scale))[0, 1] > 0.95


def test_flattening_is_deterministic(bumpy_tube):
    m = bumpy_tube
    a = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    b = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    assert a.uv_mm.tobytes() == b.uv_mm.tobytes()


def test_slivers_under_one_degree_flatten():
    m = tube_mesh(length_mm=60, radius_mm=8, n_around=24, slivers=6, jitter=0.2, seed=2)
    angles, _ = corner_angles(side_lengths(m.vertices_lps_mm, m.faces))
    assert np.degrees(angles.min()) < 1.0
    flat = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    assert flat.checks.boundary_straightness < 1e-9 and flat.checks.inverted_faces == 0
    assert flat.flow.min_angle_rad > 0
    ring_gap = np.hypot(np.diff(m.axis_lps_mm[:, 2]), 8 * (1 - np.cos(np.pi / 24)))
    assert flat.checks.modulus == pytest.approx(
        24 * 2 * 8 * np.sin(np.pi / 24) / ring_gap.sum(), rel=5e-3
    )
    assert flat.checks.modulus_relative_difference < 5e-3


@pytest.mark.parametrize(
    "length, radius, n_around",
    [(3000.0, 4.0, 8), (4.0, 25.0, 64), (60.0, 10.0, 12)],
    ids=["long-thin", "short", "1k-faces"],
)
def test_extreme_proportions(length, radius, n_around):
    m = tube_mesh(length_mm=length, radius_mm=radius, n_around=n_around, bend=0.5, fold_depth=0.1, seed=1)
    flat = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    assert flat.checks.boundary_straightness < 1e-9
    assert flat.checks.modulus_relative_difference < 2e-2
    assert flat.height_mm / flat.width_mm == pytest.approx(
        length / (2 * np.pi * radius), rel=0.15
    )


def test_without_flips_a_metric_that_needs_them_is_refused_not_returned():
    m = tube_mesh(length_mm=60, radius_mm=10, n_around=48, bend=1.5, fold_depth=0.3, bumps=2, jitter=0.6, seed=1)
    tri = intrinsic_delaunay(m.vertices_lps_mm, m.faces)
    theta = cylinder_targets(tri.n_vertices, np.r_[m.boundary_loops])
    with pytest.raises(FlatteningError, match="degenerate"):
        ricci_flow(tri, theta, pinned_vertex=int(m.boundary_loops[0][0]), flip=False)
    result = ricci_flow(tri, theta, pinned_vertex=int(m.boundary_loops[0][0]))
    assert result.flips > 0 and result.max_angle_error_rad < 1e-8
    assert np.all(corner_angles(result.lengths)[0] > 0)


def test_flow_failures_say_why(bumpy_tube):
    m = bumpy_tube
    tri = intrinsic_delaunay(m.vertices_lps_mm, m.faces)
    theta = cylinder_targets(tri.n_vertices, np.r_[m.boundary_loops])
    with pytest.raises(FlatteningError, match="Gauss-Bonnet"):
        ricci_flow(tri, theta + 0.01)
    with pytest.raises(FlatteningError, match="did not reach"):
        ricci_flow(tri, theta, max_iterations=1)
    with pytest.raises(FlatteningError, match="one value per vertex"):
        ricci_flow(tri, theta[:-1])


def test_bad_meshes_are_refused_with_the_reason(bumpy_tube):
    m = bumpy_tube
    v, f, loops = m.vertices_lps_mm, m.faces, m.boundary_loops
    with pytest.raises(FlatteningError, match="exactly 2 boundary loops"):
        flatten_surface(v, f, loops[:1])
    with pytest.raises(FlatteningError, match="not the mesh's boundary"):
        flatten_surface(v, f, (loops[0][:-1], loops[1]))
    bad = v.copy()
    bad[5] = np.nan
    with pytest.raises(FlatteningError, match="vertex 5 is not finite"):
        flatten_surface(bad, f, loops)
    flat_v = v.copy()
    flat_v[f[0, 2]] = 0.5 * (v[f[0, 0]] + v[f[0, 1]])  # a zero-area face
    with pytest.raises(FlatteningError, match="zero area"):
        flatten_surface(flat_v, f, loops)
    # A disk (one loop) is not a cylinder.
    keep = ~np.any(np.isin(f, loops[1]), axis=1)
    with pytest.raises(FlatteningError, match="Euler characteristic|boundary"):
        flatten_surface(v, f[keep], loops)
    with pytest.raises(FlatteningError, match="oriented manifold"):
        flatten_surface(v, np.r_[f, f[:1]], loops)


def test_harmonic_check_does_not_depend_on_its_seed(bumpy_tube):
    m = bumpy_tube
    flat = flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops)
    tri = intrinsic_delaunay(m.vertices_lps_mm, m.faces)
    corners = flat.uv_mm[tri.faces]  # unwrap per face of the intrinsic triangulation
    t = corners[..., 1] - flat.width_mm * np.round(
        (corners[..., 1] - corners[:, :1, 1]) / flat.width_mm
    )
    seed = t / flat.width_mm
    wobble = (
        seed + 0.05 * np.sin(2 * np.pi * seed) + 0.01 * corners[..., 0] / flat.height_mm
    )
    first, second = m.boundary_loops
    a = harmonic_cylinder_map(
        tri.faces, tri.lengths, tri.n_vertices, first, second, seed
    )
    b = harmonic_cylinder_map(
        tri.faces, tri.lengths, tri.n_vertices, first, second, wobble
    )
    assert a.modulus_conjugate == pytest.approx(b.modulus_conjugate, rel=1e-9)
    assert a.modulus_energy == pytest.approx(b.modulus_energy, rel=1e-9)
    assert a.modulus_conjugate == pytest.approx(flat.checks.modulus_harmonic, rel=1e-9)


def test_phantom_colon_flattens_and_every_vertex_has_a_camera_that_sees_it():
    phantom = make_phantom(seed=3, preset="tiny")
    result = segment_colon(phantom.volume)
    (surface,) = result.surfaces
    flat = flatten_colon(surface)
    c = flat.checks
    assert (
        c.boundary_straightness < 1e-9
        and c.seam_mismatch < 1e-9
        and c.inverted_faces == 0
    )
    assert c.modulus_relative_difference < 5e-3
    # The long side follows the colon from the rectal end.
    assert (
        abs(flat.height_mm - phantom.truth.colon_length_mm)
        < 0.15 * phantom.truth.colon_length_mm
    )
    assert flat.height_mm > 4 * flat.width_mm
    line = extract_centreline(phantom.volume, find_segment_ends(phantom.volume, result.labels, surface.label))
    reg = register_cameras(
        flat, line, volume=phantom.volume, lumen=result.labels == surface.label
    )
    assert reg.visible.all()
    assert np.all(np.diff(reg.band_cameras) >= 0)
    # Cameras advance with s: rank correlation of a vertex's height and its camera.
    order_s = np.argsort(np.argsort(flat.uv_mm[:, 0]))
    order_c = np.argsort(np.argsort(reg.camera_index))
    assert np.corrcoef(order_s, order_c)[0, 1] > 0.95
    assert np.array_equal(reg.spline_parameter, line.spline_parameter[reg.camera_index])
    # Each vertex's camera is nearby: within the colon's radius scale.
    dist = np.linalg.norm(
        line.points_lps_mm[reg.camera_index] - flat.vertices_lps_mm, axis=1
    )
    assert np.percentile(dist, 99) < 30.0
