"""The detection stage, first piece: rasterising the flattened colon."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from latticecad.detection import colon_transfer_function
from latticecad.detection import rasterize_flat_mesh
from latticecad.detection.errors import RasterError
from latticecad.flattening import flatten_surface
from latticecad.synthetic_phantoms import tube_mesh


@pytest.fixture(scope="module")
def flat_tube():
    m = tube_mesh(length_mm=40, radius_mm=6, n_around=20, bend=1.0, fold_depth=0.2, bumps=1, jitter=0.3, seed=5)
    return m, flatten_surface(m.vertices_lps_mm, m.faces, m.boundary_loops, harmonic_check=False)


def _raster(flat, pixel_mm, attributes=None):
    return rasterize_flat_mesh(
        flat.vertices_lps_mm, flat.flat_faces, flat.flat_face_uv_mm, flat.height_mm, flat.width_mm, pixel_mm=pixel_mm, attributes=attributes
    )


def _brute_force(flat, raster):
    """For each pixel centre, the first flat triangle (periodic in t) containing it, by testing every triangle."""
    rows, cols = raster.shape
    uv = flat.flat_face_uv_mm
    faces = np.full((rows, cols), -1)
    for r in range(rows):
        for c in range(cols):
            p = np.array([(c + 0.5) * raster.column_mm, (r + 0.5) * raster.row_mm])
            for shift in (-flat.width_mm, 0.0, flat.width_mm):
                q = p + [0.0, shift]
                a, b, cc = uv[:, 0], uv[:, 1], uv[:, 2]
                det = (b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (cc[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
                l1 = ((q[0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (cc[:, 0] - a[:, 0]) * (q[1] - a[:, 1])) / det
                l2 = ((b[:, 0] - a[:, 0]) * (q[1] - a[:, 1]) - (q[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
                hit = np.flatnonzero((l1 >= -1e-9) & (l2 >= -1e-9) & (1 - l1 - l2 >= -1e-9))
                if hit.size:
                    faces[r, c] = hit[0]
                    break
    return faces


def test_every_pixel_finds_its_triangle_as_brute_force_does(flat_tube):
    _, flat = flat_tube
    raster = _raster(flat, 1.5)
    assert raster.covered.all()
    reference = _brute_force(flat, raster)
    same = raster.face == reference
    # On a shared edge either triangle is right; then the interpolated points agree.
    if not same.all():
        r, c = np.nonzero(~same)
        uv = flat.flat_face_uv_mm
        for rr, cc in zip(r, c, strict=True):
            centre = np.array([(cc + 0.5) * raster.column_mm, (rr + 0.5) * raster.row_mm])
            for tri in (raster.face[rr, cc], reference[rr, cc]):
                lo, hi = uv[tri].min(axis=0), uv[tri].max(axis=0)
                assert np.all(centre[0] >= lo[0] - 1e-9) and np.all(centre[0] <= hi[0] + 1e-9)
    assert same.mean() > 0.99


def test_interpolation_is_exact_for_linear_attributes(flat_tube):
    _, flat = flat_tube
    raster = _raster(flat, 0.5, {"s": flat.uv_mm[:, 0]})
    rows, cols = raster.shape
    expected = (np.arange(cols) + 0.5) * raster.column_mm
    np.testing.assert_allclose(raster.attributes["s"], np.broadcast_to(expected, (rows, cols)), atol=1e-9)
    assert raster.column_mm == pytest.approx(0.5, rel=0.02) and raster.row_mm == pytest.approx(0.5, rel=0.02)
    assert rows * raster.row_mm == pytest.approx(flat.width_mm) and cols * raster.column_mm == pytest.approx(flat.height_mm)
    np.testing.assert_allclose(raster.barycentric.sum(axis=2), 1.0, atol=1e-9)


def test_pixels_show_points_on_the_wall(flat_tube):
    m, flat = flat_tube
    raster = _raster(flat, 0.5)
    from scipy.spatial import cKDTree

    # A chord point of a wall triangle: within a small fraction of an edge of the mesh's vertices' surface.
    distance, _ = cKDTree(m.vertices_lps_mm).query(raster.position_lps_mm.reshape(-1, 3))
    edge = np.linalg.norm(m.vertices_lps_mm[m.faces[:, 1]] - m.vertices_lps_mm[m.faces[:, 0]], axis=1).mean()
    assert distance.max() < edge


def test_raster_errors_name_the_value(flat_tube):
    _, flat = flat_tube
    with pytest.raises(RasterError, match="pixel_mm"):
        _raster(flat, 0.0)
    with pytest.raises(RasterError, match="attribute 'camera'"):
        _raster(flat, 1.0, {"camera": np.zeros(3)})
    with pytest.raises(RasterError, match="face_uv_mm"):
        rasterize_flat_mesh(flat.vertices_lps_mm, flat.flat_faces, flat.flat_face_uv_mm[:-1], flat.height_mm, flat.width_mm)


# --- The biopsy image on a phantom --------------------------------------------------------


@pytest.fixture(scope="module")
def phantom_flat():
    from latticecad.flattening import (
        extract_centreline,
        flatten_colon,
        register_cameras,
    )
    from latticecad.segmentation import find_segment_ends, segment_colon
    from latticecad.synthetic_phantoms import make_phantom

    phantom = make_phantom(seed=3, preset="tiny")
    seg = segment_colon(phantom.volume)
    (surface,) = seg.surfaces
    flat = flatten_colon(surface, harmonic_check=False)
    line = extract_centreline(phantom.volume, find_segment_ends(phantom.volume, seg.labels, surface.label))
    cams = register_cameras(flat, line)
    return phantom, seg, surface, flat, line, cams


def test_gradient_directions_point_into_the_wall(phantom_flat):
    from latticecad.rendering import field_gradient_directions as wall_gradient_directions

    phantom, seg, surface, *_ = phantom_flat
    d = wall_gradient_directions(phantom.volume.with_data(seg.cleansing.tissue_fraction), surface.vertices_lps_mm)
    # The mesh's normals point into the lumen: the gradient into the wall is opposite.
    v, f = surface.vertices_lps_mm, surface.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], n)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    cosine = np.einsum("ij,ij->i", d, -vn)
    assert np.nanmedian(cosine) > 0.9 and np.mean(cosine > 0) > 0.97
    np.testing.assert_allclose(np.linalg.norm(d, axis=1)[np.isfinite(d[:, 0])], 1.0)
    assert np.all(np.isnan(wall_gradient_directions(phantom.volume, np.full((2, 3), np.nan))))


@pytest.mark.parametrize("direction", ["gradient", "camera"])
def test_biopsy_image_of_a_phantom_colon(phantom_flat, direction):
    from latticecad.detection import CameraRays, biopsy_image
    from latticecad.rendering import field_gradient_directions as wall_gradient_directions
    from latticecad.rendering.renderers._constrained_rays import render_biopsy_reference

    phantom, seg, surface, flat, line, cams = phantom_flat
    lumen = seg.labels == surface.label
    rays = CameraRays(cams, line) if direction == "camera" else "gradient"
    image = biopsy_image(
        flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=1.0,
        rays=rays,
    )  # fmt: skip
    rows, cols = image.raster.shape
    assert image.rgba.shape == (rows, cols, 4) and cols > 4 * rows
    assert image.raster.covered.all() and np.isfinite(image.directions_lps).all()
    assert np.mean(image.rgba[..., 3] > 0.05) > 0.95  # every ray sees wall beneath the surface
    # Pixel areas add up to the wall's area.
    wall_area = 0.5 * np.linalg.norm(
        np.cross(surface.vertices_lps_mm[surface.faces[:, 1]] - surface.vertices_lps_mm[surface.faces[:, 0]],
                 surface.vertices_lps_mm[surface.faces[:, 2]] - surface.vertices_lps_mm[surface.faces[:, 0]]), axis=1
    ).sum()  # fmt: skip
    assert image.wall_mm2_per_pixel.sum() == pytest.approx(wall_area, rel=0.05)
    # The kernel's image is the reference's on a strip of pixels.
    strip = np.s_[:, :40]
    ref = render_biopsy_reference(
        seg.cleansing.volume, image.raster.position_lps_mm[strip], image.directions_lps[strip],
        colon_transfer_function("colon-biopsy"), lumen=lumen,
    )  # fmt: skip
    assert np.percentile(np.abs(ref.image - image.rgba[strip]), 99) < 2e-3
    # On a GPU only the reachable part of the volume is uploaded (a CPU reads it in place): the
    # cropped volume gives the same image as the whole one.
    from latticecad.detection._biopsy_image import _cropped, _ray_box
    from latticecad.rendering import BiopsyRenderer

    box = _ray_box(seg.cleansing.volume, image.raster.position_lps_mm, 20.0)
    assert np.prod([b.stop - b.start for b in box]) < np.prod(seg.cleansing.volume.shape)
    field = seg.cleansing.tissue_fraction[box] if direction == "gradient" else None
    cropped = BiopsyRenderer(_cropped(seg.cleansing.volume, box), lumen[box], field)
    whole = biopsy_image(
        flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=1.0,
        rays=rays, renderer=cropped,
    )  # fmt: skip
    # Float32 index arithmetic differs by the crop offset: rounding apart, nothing more; a sample
    # within rounding of a lumen voxel's edge can fall either way (a pixel in 10,000 here).
    diff = np.abs(whole.rgba - image.rgba)
    assert np.percentile(diff, 99.9) < 1e-4 and np.mean(diff.max(axis=-1) > 1e-4) < 1e-3
    if direction == "gradient":
        # The kernel's directions are the host's (float64) ones; a renderer without the field gets those.
        host = wall_gradient_directions(seg.cleansing.volume.with_data(seg.cleansing.tissue_fraction),
                                        image.raster.position_lps_mm)  # fmt: skip
        off = np.abs(image.directions_lps - host).max(axis=-1) > 1e-4  # float32 rounding: ~2e-5 at most
        assert np.mean(off) < 1e-3
        # Where they differ, the point lies on a face between voxel cells (the mesh's vertices lie on
        # grid edges): the trilinear gradient jumps there, and float32 rounding picks the other cell.
        zyx = seg.cleansing.volume.lps_to_index(image.raster.position_lps_mm[off])
        assert np.all(np.abs(zyx - np.rint(zyx)).min(axis=-1) < 1e-4)
        on_host = biopsy_image(
            flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=1.0,
            renderer=BiopsyRenderer(seg.cleansing.volume, lumen),
        )  # fmt: skip
        np.testing.assert_array_equal(on_host.directions_lps, host)
        # Either way the same image, but where a sample is within rounding of a lumen voxel's edge.
        diff = np.abs(on_host.rgba - image.rgba)
        assert np.percentile(diff, 99.9) < 1e-4 and np.mean(diff.max(axis=-1) > 1e-4) < 1e-3


def test_biopsy_image_options_are_checked(phantom_flat):
    from latticecad.detection import biopsy_image

    phantom, seg, surface, flat, line, cams = phantom_flat
    with pytest.raises(RasterError, match="rays must be 'gradient' or CameraRays"):
        biopsy_image(flat, seg.cleansing.volume, rays="sideways")
    with pytest.raises(RasterError, match="rays must be"):
        biopsy_image(flat, seg.cleansing.volume, rays="camera")  # cameras are given with their centre line


# --- Features, the K-L transform, clustering and the size filter ----------------------------

from latticecad.detection import suspicious_patches
from latticecad.detection._clustering import NEIGHBOUR_OFFSETS, cluster_mask, fit_cluster_model, load_cluster_model, pixel_features, save_cluster_model
from latticecad.detection.errors import ClusterModelError


def test_features_are_the_pixel_and_its_twelve_nearest_neighbours():
    assert len(NEIGHBOUR_OFFSETS) == 13 and len(set(NEIGHBOUR_OFFSETS)) == 13
    assert all(dr * dr + dc * dc <= 4 for dr, dc in NEIGHBOUR_OFFSETS)
    assert [dr * dr + dc * dc for dr, dc in NEIGHBOUR_OFFSETS] == sorted(dr * dr + dc * dc for dr, dc in NEIGHBOUR_OFFSETS)
    img = np.zeros((6, 7, 3), np.float32)
    img[0, 3] = (1, 2, 3)  # on the first row: its upper neighbours wrap to the last rows
    f = pixel_features(img)
    assert f.shape == (6, 7, 39)
    np.testing.assert_array_equal(f[0, 3, :3], (1, 2, 3))
    for k, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        # The pixel at (0, 3) appears in slot k of the pixel at (-dr, 3 - dc), rows modulo 6.
        np.testing.assert_array_equal(f[(-dr) % 6, 3 - dc, 3 * k : 3 * k + 3], (1, 2, 3))
    # Columns repeat their edge instead of wrapping.
    edge = np.zeros((4, 5, 3), np.float32)
    edge[:, 0] = 1.0
    fe = pixel_features(edge)
    assert fe[0, 0, 3 * NEIGHBOUR_OFFSETS.index((0, -2))] == 1.0
    assert fe[0, 4, 3 * NEIGHBOUR_OFFSETS.index((0, 2))] == 0.0
    with pytest.raises(ClusterModelError, match="RGB image"):
        pixel_features(np.zeros((4, 4)))


def _disk_image(seed, centres_radii, rows=60, cols=200):
    """Noisy wall colour with disks of a polyp colour; returns the image and the disk mask."""
    rng = np.random.default_rng(seed)
    img = np.empty((rows, cols, 3), np.float32)
    img[:] = (0.8, 0.35, 0.3)
    img += rng.normal(0, 0.04, img.shape).astype(np.float32)
    r, c = np.indices((rows, cols))
    disks = np.zeros((rows, cols), bool)
    for (rc, cc), radius in centres_radii:
        dr = np.minimum(np.abs(r - rc), rows - np.abs(r - rc))  # around the colon
        disks |= dr**2 + (c - cc) ** 2 <= radius**2
    img[disks] = (0.35, 0.75, 0.35) + rng.normal(0, 0.04, (int(disks.sum()), 3))
    return img, disks


def test_pca_matches_an_svd_reference_and_keeps_the_stated_variance():
    img, disks = _disk_image(0, [((30, 50), 8)])
    f = pixel_features(img).reshape(-1, 39).astype(np.float64)
    model = fit_cluster_model(f, disks.ravel())
    k = model.components.shape[0]
    assert model.explained_variance_ratio.sum() >= 0.965 - 1e-12 and 1 <= k <= 39
    np.testing.assert_allclose(model.components @ model.components.T, np.eye(k), atol=1e-10)
    # Reference: SVD of the centred data, float64.
    centred = f - f.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    ratio = s**2 / np.sum(s**2)
    assert int(np.searchsorted(np.cumsum(ratio), 0.965) + 1) == k
    np.testing.assert_allclose(np.abs(model.components @ vt[:k].T), np.eye(k), atol=1e-6)
    np.testing.assert_allclose(model.explained_variance_ratio, ratio[:k], rtol=1e-8)


def test_clustering_finds_large_polyps_and_the_size_filter_works_in_millimetres(tmp_path):
    train_img, train_disks = _disk_image(1, [((30, 40), 7), ((10, 150), 5)])
    model = fit_cluster_model(pixel_features(train_img).reshape(-1, 39), train_disks.ravel(), threshold_scale=2.0)
    # A new study: a big polyp, a small one, and one across the row seam.
    img, disks = _disk_image(2, [((20, 60), 6), ((40, 120), 1.5), ((0, 170), 5)])
    mask = cluster_mask(pixel_features(img), model)
    assert mask[disks].mean() > 0.9 and mask[~disks].mean() < 0.01
    pixel_area = np.full(mask.shape, 0.25)  # 0.5 mm pixels
    labels, patches = suspicious_patches(mask, pixel_area, min_diameter_mm=5.0)
    # The 3 mm one is dropped; the seam one is a single patch.
    assert len(patches) == 2
    diameters = sorted(p.diameter_mm for p in patches)
    assert diameters[0] == pytest.approx(2 * 0.5 * 5, rel=0.15) and diameters[1] == pytest.approx(2 * 0.5 * 6, rel=0.15)
    seam = [p for p in patches if p.bbox[2] > mask.shape[0]]
    assert len(seam) == 1 and seam[0].centroid_pixel[0] == pytest.approx(60, abs=1.5)
    assert set(np.unique(labels)) == {0, 1, 2}
    # The same patch in millimetres needs a smaller threshold when pixels cover more wall.
    _, bigger = suspicious_patches(mask, pixel_area * 4, min_diameter_mm=5.0)
    assert len(bigger) == 2 and min(p.diameter_mm for p in bigger) == pytest.approx(2 * diameters[0], rel=1e-9)
    # Saving and loading gives the same model; a bad file says what is wrong.
    path = save_cluster_model(model, tmp_path / "model.json", {"seed": 1})
    loaded = load_cluster_model(path)
    np.testing.assert_array_equal(cluster_mask(pixel_features(img), loaded), mask)
    (tmp_path / "bad.json").write_text('{"format": "something-else"}')
    with pytest.raises(ClusterModelError, match="bad.json: not a latticecad-cluster-model"):
        load_cluster_model(tmp_path / "bad.json")
    with pytest.raises(ClusterModelError, match="needs polyp pixels"):
        fit_cluster_model(pixel_features(img).reshape(-1, 39), np.zeros(mask.size, bool))
    empty_labels, none = suspicious_patches(np.zeros((5, 5), bool), np.ones((5, 5)))
    assert none == [] and not empty_labels.any()


# --- Shape index and curvedness ------------------------------------------------------------

from latticecad.detection import wall_shape
from latticecad.detection.errors import ShapeError
from latticecad.detection._shape import shape_index_curvedness
from latticecad.rendering import Volume


def _wall_phantom():
    """Tissue (40 HU) below z = 20 mm, gas above; a cap (r 5), a fold (a half cylinder, r 3), a cup (r 5).

    Anisotropic voxels (1.0 x 0.7 x 0.8 mm), partial volume by a Gaussian blur like a scanner's.
    """
    from scipy.ndimage import gaussian_filter

    spacing = (1.0, 0.7, 0.8)
    shape = (40, 100, 120)
    z, y, x = (np.indices(shape)[k] * spacing[k] for k in range(3))  # mm
    tissue = z < 20.0
    tissue |= (z - 20.0) ** 2 + (y - 35.0) ** 2 + (x - 25.0) ** 2 < 5.0**2  # cap
    tissue |= ((z - 20.0) ** 2 + (x - 60.0) ** 2 < 3.0**2) & (y > 10) & (y < 60)  # fold along y
    tissue &= ~((z - 20.0) ** 2 + (y - 35.0) ** 2 + (x - 85.0) ** 2 < 5.0**2)  # cup (a dimple)
    hu = np.where(tissue, 40.0, -1000.0)
    hu = gaussian_filter(hu, np.array([0.6, 0.6, 0.6]) / np.array(spacing))
    return Volume(hu.astype(np.float32), spacing)


def test_shape_index_tells_a_cap_from_a_fold_and_a_cup():
    vol = _wall_phantom()

    def lps(z, y, x):  # physical (z, y, x) mm to LPS through the volume's own geometry
        return vol.index_to_lps(np.array([[z, y, x]]) / np.array(vol.spacing_mm))[0]

    points = np.array([lps(25.0, 35.0, 25.0), lps(23.0, 35.0, 60.0), lps(15.0, 35.0, 85.0), lps(20.0, 5.0, 10.0)])
    si, cv = shape_index_curvedness(vol, points, sigma_mm=1.0)
    reference = wall_shape(vol, points, sigma_mm=1.0, backend="reference")  # float64 derivatives
    np.testing.assert_allclose(si, reference.shape_index, atol=1e-5)
    np.testing.assert_allclose(cv, reference.curvedness_per_mm, rtol=1e-5, atol=1e-6)
    assert si[0] > 0.9  # cap
    assert 0.65 < si[1] < 0.85  # ridge
    assert si[2] < 0.1  # cup
    assert np.isnan(si[3]) and cv[3] < 1e-3  # flat wall: no shape
    assert 0.05 < cv[0] < 0.4 and 0.05 < cv[1] < 0.4  # curved, on the scale of the shapes
    # Curvedness in 1/mm on an isolated ball of tissue (r 8 mm), sampled at its surface.
    spacing = np.array([1.0, 0.7, 0.8])
    z, y, x = (np.indices((40, 50, 45))[k] * spacing[k] for k in range(3))
    ball = np.where((z - 20) ** 2 + (y - 17) ** 2 + (x - 18) ** 2 < 64, 40.0, -1000.0).astype(np.float32)
    bvol = Volume(ball, tuple(spacing))
    on_ball = bvol.index_to_lps(np.array([[20.0, 17.0, 26.0]]) / spacing)
    bsi, bcv = shape_index_curvedness(bvol, on_ball, sigma_mm=1.0)
    assert bsi[0] > 0.9 and bcv[0] == pytest.approx(1 / 8.0, rel=0.15)
    # NaN and outside points give NaN; a bad scale is refused.
    si2, _ = shape_index_curvedness(vol, np.array([[np.nan] * 3, [1e6, 0, 0]]))
    assert np.isnan(si2).all()
    with pytest.raises(ShapeError, match="sigma_mm"):
        shape_index_curvedness(vol, points, sigma_mm=0)


def test_candidates_map_patches_back_to_the_wall(phantom_flat):
    """A patch painted on the biopsy image over a polyp comes back as a candidate at that polyp."""
    import dataclasses

    from latticecad.detection import biopsy_image, find_candidates

    phantom, seg, surface, flat, _, _ = phantom_flat
    lumen = seg.labels == surface.label
    image = biopsy_image(flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=0.5)
    polyp = max(phantom.truth.polyps, key=lambda p: p.diameter_mm)
    pos = image.raster.position_lps_mm
    dist = np.linalg.norm(pos - polyp.tip_lps_mm, axis=-1)
    r0, c0 = np.unravel_index(np.argmin(dist), dist.shape)
    rows, cols = dist.shape
    rr, cc = np.indices(dist.shape)
    dr = np.minimum(np.abs(rr - r0), rows - np.abs(rr - r0))
    disk = dr**2 + (cc - c0) ** 2 <= 6**2  # 3 mm radius at 0.5 mm pixels
    rgba = image.rgba.copy()
    rgba[disk, :3] = (0.1, 0.2, 0.9)  # a colour nothing else has
    painted = dataclasses.replace(image, rgba=rgba)
    model = fit_cluster_model(pixel_features(rgba[..., :3]).reshape(-1, 39), disk.ravel(), threshold_scale=1.0)
    found = find_candidates(painted, model, seg.cleansing.volume)
    assert len(found) == 1
    (cand,) = found
    assert cand.id == "C1" and 0 < cand.score <= 1
    w = image.wall_mm2_per_pixel[disk]
    expected = np.average(pos[disk], axis=0, weights=w)
    # The patch is the disk less its rim (rim pixels' neighbourhoods mix in the wall's colour).
    assert np.linalg.norm(np.array(cand.position_lps_mm) - expected) < 1.0
    assert np.linalg.norm(np.array(cand.position_lps_mm) - polyp.tip_lps_mm) < polyp.diameter_mm / 2 + 5
    assert 0.6 * 2 * np.sqrt(w.sum() / np.pi) < cand.diameter_mm <= 2 * np.sqrt(w.sum() / np.pi)
    assert np.isfinite([cand.features.cap_fraction, cand.features.mean_curvedness_per_mm, cand.features.ct_peak_hu,
                        cand.features.ct_gas_fraction]).all()
    assert cand.features.mean_shape_index > 0.5  # on a polyp: convex, not the wall's rut
    again = find_candidates(painted, model, seg.cleansing.volume)
    assert again == found  # seeded subsample: the same features


def test_detector_learns_to_drop_patches_that_are_not_caps(phantom_flat, tmp_path):
    """Painted patches over the polyps and over plain wall: the classifier keeps only the polyps."""
    import dataclasses

    from latticecad.detection import (
        TrainingStudy,
        biopsy_image,
        detect_polyps,
        load_detector,
        match_candidates,
        save_detector,
        train_detector,
    )

    phantom, seg, surface, flat, _, _ = phantom_flat
    lumen = seg.labels == surface.label
    image = biopsy_image(flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=0.5)
    pos = image.raster.position_lps_mm
    rows, cols = pos.shape[:2]
    rr, cc = np.indices((rows, cols))

    def disk_at(r0, c0, radius=8):  # 4 mm at 0.5 mm pixels: past the 5 mm filter without its rim
        dr = np.minimum(np.abs(rr - r0), rows - np.abs(rr - r0))
        return dr**2 + (cc - c0) ** 2 <= radius**2

    # Polyps whose tip the flat image shows (a pedunculated head can shrink out of sight in
    # a conformal map: its stalk is a narrow neck).
    polyps = [p for p in phantom.truth.polyps if np.min(np.linalg.norm(pos - p.tip_lps_mm, axis=-1)) < 1.0]
    assert polyps
    on_polyps = np.zeros((rows, cols), bool)
    for p in polyps:
        r0, c0 = np.unravel_index(np.argmin(np.linalg.norm(pos - p.tip_lps_mm, axis=-1)), (rows, cols))
        on_polyps |= disk_at(r0, c0)
    # Plain wall: the pixel farthest from every polyp, away from the ends.
    far = np.min([np.linalg.norm(pos - p.centre_lps_mm, axis=-1) for p in phantom.truth.polyps], axis=0)
    far[:, : cols // 10] = far[:, -cols // 10 :] = 0
    r0, c0 = np.unravel_index(np.argmax(far), far.shape)
    on_wall = disk_at(r0, c0)
    rgba = image.rgba.copy()
    rgba[on_polyps | on_wall, :3] = (0.1, 0.2, 0.9)
    painted = dataclasses.replace(image, rgba=rgba)
    study = TrainingStudy(painted, on_polyps, seg.cleansing.volume, tuple(phantom.truth.polyps))
    # A handful of candidates: too few for trees' leaves of 5, so the linear classifier.
    detector = train_detector([study], threshold_scale=1.0, training={"note": "painted test"}, fp_budget=0.0,
                              classifier="logistic")  # fmt: skip
    with pytest.raises(ClusterModelError, match="classifier must be 'trees' or 'logistic'"):
        train_detector([study], classifier="svm")
    t = detector.training
    assert t["note"] == "painted test" and t["candidates_on_polyps"] >= len(polyps)
    assert t["threshold_from"] == "in-sample scores"  # one study: nothing to hold out
    assert t["candidates"] > t["candidates_on_polyps"] and t["operating_point"]["fp_per_study"] == 0
    found = detect_polyps(painted, detector, seg.cleansing.volume)
    assert sorted(m for m in match_candidates(found, phantom.truth.polyps)) == sorted(p.id for p in polyps)
    # Below the operating point the wall patch is still there, scored lowest.
    every = detect_polyps(painted, detector, seg.cleansing.volume, threshold=0.0)
    assert len(every) > len(found) and match_candidates(every[-1:], phantom.truth.polyps) == [None]
    assert [c.id for c in found] == [f"C{i}" for i in range(1, len(polyps) + 1)]
    assert all(a.score >= b.score for a, b in zip(found, found[1:]))
    path = save_detector(detector, tmp_path / "detector.json")
    again = load_detector(path)
    assert again.threshold == detector.threshold
    np.testing.assert_array_equal(again.classifier.weights, detector.classifier.weights)
    assert [c.position_lps_mm for c in detect_polyps(painted, again, seg.cleansing.volume)] == [
        c.position_lps_mm for c in found
    ]
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ClusterModelError, match="other.json: not a latticecad-detector"):
        load_detector(tmp_path / "other.json")
    import json

    old = json.loads(path.read_text())
    old["version"] = 1
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(ClusterModelError, match="old.json: detector version 1, this latticecad reads 2"):
        load_detector(tmp_path / "old.json")
    bad = json.loads(path.read_text())
    bad["classifier"]["features"] = bad["classifier"]["features"][:-1]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ClusterModelError, match="bad.json .classifier.: classifier reads features"):
        load_detector(tmp_path / "bad.json")


def test_evaluation_counts_per_polyp_by_size_and_traces_the_froc():
    from types import SimpleNamespace

    from latticecad.detection import Candidate, evaluate_detections, froc_image

    def polyp(i, d, x):
        return SimpleNamespace(id=i, diameter_mm=d, centre_lps_mm=(x, 0.0, 0.0))

    def cand(x, score):
        return Candidate("C", (x, 0.0, 0.0), 8.0, score, (0, 0, 1, 1), {})

    polyps_a = (polyp(1, 12.0, 0.0), polyp(2, 7.0, 100.0), polyp(3, 4.0, 200.0))
    polyps_b = (polyp(1, 8.0, 0.0),)
    results = [
        ("a", [cand(3.0, 0.9), cand(100.0 + 8.0, 0.5), cand(500.0, 0.7), cand(2.0, 0.2)], polyps_a),
        ("b", [cand(300.0, 0.4)], polyps_b),
    ]
    at = evaluate_detections(results, threshold=0.45)  # an operating point: a2 (0.5) stays, a1's 0.9 too
    assert at.sensitivity["6-9 mm"]["found"] == 1 and at.fp_per_study == pytest.approx(1 / 2)  # a: x=500 (0.7)
    assert at.froc == evaluate_detections(results).froc and at.threshold == 0.45
    ev = evaluate_detections(results)
    # Polyp a1 found (3 mm < 6 + 5), a2 at 8 mm < 3.5 + 5 found, a3 missed; b1 missed.
    assert ev.sensitivity == {"<6 mm": {"found": 0, "polyps": 1}, "6-9 mm": {"found": 1, "polyps": 2},
                              ">=10 mm": {"found": 1, "polyps": 1}}  # fmt: skip
    assert ev.fp_per_study == pytest.approx(2 / 2)  # a: x=500; b: x=300
    # FROC: thresholds increase, sensitivity and FP per study never increase with them.
    sens = [p["sensitivity_6mm_plus"] for p in ev.froc]
    fps = [p["fp_per_study"] for p in ev.froc]
    assert sens == sorted(sens, reverse=True) and fps == sorted(fps, reverse=True)
    assert ev.froc[0]["sensitivity_6mm_plus"] == pytest.approx(2 / 3) and ev.froc[0]["fp_per_study"] == 1.0
    high = [p for p in ev.froc if p["threshold"] == 0.9][0]
    assert high["sensitivity_6mm_plus"] == pytest.approx(1 / 3) and high["fp_per_study"] == 0.0
    img = froc_image(ev)
    assert img.shape == (360, 480, 3) and img.dtype == np.uint8 and (img == (200, 30, 30)).all(axis=-1).any()
    empty = evaluate_detections([])
    assert empty.fp_per_study == 0 and froc_image(empty).shape == (360, 480, 3)


def test_a_pedunculated_head_hidden_from_the_flat_image_is_found_by_its_area_scale(phantom_flat):
    from latticecad.detection import match_candidates
    from latticecad.detection._candidates import protrusion_candidates

    phantom, seg, _, flat, _, _ = phantom_flat
    (head,) = [p for p in phantom.truth.polyps if p.type == "pedunculated"]
    # The conformal map shrinks the head: no image pixel at 0.5 mm comes near its tip.
    # Its area shrinks by orders of magnitude: above 8 times the median, it is the only group.
    found = protrusion_candidates(flat, seg.cleansing.volume, factor=8.0)
    assert set(match_candidates(found, phantom.truth.polyps)) == {head.id}  # one candidate per cap of it
    cand = found[0]
    assert cand.features.log_area_scale > np.log(100) and cand.features.cap_fraction > 0.5
    assert cand.features.source == "area scale" and cand.features.closeness == 0
    assert cand.bbox == (-1, -1, -1, -1) and cand.id == "P1"
    # At the default (2x, which also catches sessile polyps) the wall adds groups, but the
    # head has the largest cap share, and the wall's are small.
    wide = protrusion_candidates(flat, seg.cleansing.volume)
    assert match_candidates(wide[:1], phantom.truth.polyps) == [head.id]
    assert all(c.features.cap_fraction < 0.3 for c, m in zip(wide, match_candidates(wide, phantom.truth.polyps)) if m is None)
    # With a factor no vertex reaches, there is nothing.
    assert protrusion_candidates(flat, seg.cleansing.volume, factor=1e12) == []


def test_the_shipped_detector_loads_and_records_how_it_was_made():
    from latticecad.detection import load_default_detector

    from latticecad.synthetic_phantoms import VARIATION_AXES, variation_range

    detector = load_default_detector()
    seeds = list(range(40))
    command = ("latticecad train --seeds " + " ".join(map(str, seeds)) + " --variation range "
               "--out detection/models/default_detector.json")  # fmt: skip
    assert detector.training["command"] == command
    assert detector.training["seeds"] == seeds and detector.training["preset"] == "standard"
    # Trained over the whole variation range (every point of every axis but the expensive ones), not one preset.
    assert detector.training["variation"] == variation_range(40)
    assert {axis for point in detector.training["variation"] for axis in point} == set(VARIATION_AXES)
    # Its threshold comes from scores of studies the scoring classifier was not fitted on.
    assert detector.training["threshold_from"] == "out-of-fold scores, 4 folds"
    assert detector.cluster.components.shape[1] == 39 and 0 < detector.threshold < 1
    op = detector.training["operating_point"]
    # Out-of-fold figures (each study scored by a classifier that did not see it): stricter than in-sample.
    assert op["fp_per_study"] <= 1.0 and op["polyps_found_6mm_plus"] >= 0.85 * op["polyps_6mm_plus"]


# --------------------------------------------------------------------------
# candidates split at their caps; the false-positive classifier
# --------------------------------------------------------------------------
def _bumpy_wall(bumps, n=64):
    """Tissue below the plane z = 0 (0 HU air above, 40 HU below) with spherical bumps on it."""
    from latticecad.rendering import Volume

    h = 0.5
    z, y, x = (np.indices((n, n, n)) - n // 2) * h
    tissue = z < 0
    for cx, cy, r in bumps:
        tissue |= (x - cx) ** 2 + (y - cy) ** 2 + z**2 < r**2
    data = np.where(tissue, 40.0, -1000.0).astype(np.float32)
    from scipy.ndimage import gaussian_filter

    data = gaussian_filter(data, 1.0)  # a scanner's blur
    return Volume(data, (h, h, h), origin_lps_mm=(-n // 2 * h,) * 3)


def _wall_points(bumps, spacing=0.25, half=12.0):
    """Points on the plane and the bumps' caps, with the wall area each stands for."""
    g = np.arange(-half, half + 1e-9, spacing)
    x, y = np.meshgrid(g, g)
    z = np.zeros_like(x)
    for cx, cy, r in bumps:
        d2 = (x - cx) ** 2 + (y - cy) ** 2
        z = np.where(d2 < r**2, np.sqrt(np.maximum(r**2 - d2, 0)), z)
    pts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    return pts, np.full(len(pts), spacing**2)


def test_a_region_holding_two_bumps_gives_a_candidate_on_each():
    from latticecad.detection._candidates import _describe_region, _Region

    bumps = [(-6.0, 0.0, 3.5), (6.0, 2.0, 3.0)]
    vol = _bumpy_wall(bumps)
    pts, area = _wall_points(bumps)
    region = _Region(pts, area, np.full(len(pts), 0.5), np.zeros(len(pts)), (0, 0, 1, 1), "biopsy image", len(pts))
    found = _describe_region(region, vol, np.random.default_rng(0), sigma_mm=1.0)
    assert len(found) == 2
    for (cx, cy, r) in bumps:
        near = [c for c in found if np.hypot(c["position_lps_mm"][0] - cx, c["position_lps_mm"][1] - cy) < 1.5]
        assert len(near) == 1
        f = near[0]["features"]
        assert f.cap_area_mm2 > 5 and f.cap_fraction > 0.3
        assert 1.0 * r < near[0]["diameter_mm"] < 2.6 * r
        assert f.ct_peak_hu > 20  # tissue beneath the cap
    # The same region without bumps: one candidate at its area centroid, no cap.
    flat_vol = _bumpy_wall([])
    pts, area = _wall_points([])
    plain = _Region(pts, area, None, np.zeros(len(pts)), (0, 0, 1, 1), "area scale", 0)
    (only,) = _describe_region(plain, flat_vol, np.random.default_rng(0), sigma_mm=1.0)
    assert only["features"].cap_area_mm2 == 0 and only["features"].closeness == 0
    np.testing.assert_allclose(only["position_lps_mm"], (0, 0, 0), atol=1e-9)
    # Nothing usable (NaN points) gives nothing.
    nan = _Region(np.full((5, 3), np.nan), np.ones(5), None, np.zeros(5), (0, 0, 1, 1), "area scale", 0)
    assert _describe_region(nan, flat_vol, np.random.default_rng(0), 1.0) == []


def test_a_wide_capless_patch_of_the_image_is_described_in_pieces_that_cover_it():
    from latticecad.detection._candidates import PIECE_MM, SPLIT_REGION_MM, _describe_region, _Region

    vol = _bumpy_wall([], n=128)  # 64 mm of plain wall
    pts, area = _wall_points([], spacing=0.5, half=24.0)  # a 48 mm square: wider than SPLIT_REGION_MM
    assert 2 * np.sqrt(area.sum() / np.pi) > SPLIT_REGION_MM
    wide = _Region(pts, area, np.full(len(pts), 0.5), np.zeros(len(pts)), (0, 0, 1, 1), "biopsy image", len(pts))
    found = _describe_region(wide, vol, np.random.default_rng(0), sigma_mm=1.0)
    # As many pieces as PIECE_MM-wide disks cover its area, each a candidate on the wall, near every point.
    assert len(found) == int(np.ceil(area.sum() / (np.pi * (PIECE_MM / 2) ** 2)))
    centres = np.array([c["position_lps_mm"] for c in found])
    assert np.all(np.abs(centres[:, 2]) < 1e-9) and np.all(np.abs(centres[:, :2]) < 24.0)
    assert np.max(cKDTree(centres).query(pts)[0]) < PIECE_MM
    assert all(c["features"].cap_area_mm2 == 0 and c["diameter_mm"] < 1.5 * PIECE_MM for c in found)
    assert all(c["features"].region_diameter_mm > SPLIT_REGION_MM for c in found)  # the region's, kept
    # The same seed, the same pieces.
    again = _describe_region(wide, vol, np.random.default_rng(0), sigma_mm=1.0)
    np.testing.assert_array_equal(centres, np.array([c["position_lps_mm"] for c in again]))
    # An area-scale region that wide (folds) and a narrower image patch stay one candidate.
    folds = _Region(pts, area, None, np.zeros(len(pts)), (0, 0, 1, 1), "area scale", 0)
    assert len(_describe_region(folds, vol, np.random.default_rng(0), sigma_mm=1.0)) == 1
    pts, area = _wall_points([], spacing=0.5, half=15.0)  # 34 mm across: one polyp could be that wide
    narrow = _Region(pts, area, np.full(len(pts), 0.5), np.zeros(len(pts)), (0, 0, 1, 1), "biopsy image", len(pts))
    assert len(_describe_region(narrow, vol, np.random.default_rng(0), sigma_mm=1.0)) == 1


def _logistic_objective(beta, a, t, w, l2):
    f = a @ beta
    return float(np.sum(w * np.logaddexp(0.0, -t * f)) + 0.5 * l2 * np.sum(beta[1:] ** 2))


def test_logistic_fit_is_the_minimum_of_its_objective():
    """Against a general-purpose minimiser of the same objective (float64 reference)."""
    from scipy.optimize import minimize

    from latticecad.detection._classifier import fit_logistic

    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 4)) * [1.0, 10.0, 0.1, 3.0] + [0, 5, 0, -2]
    y = (x[:, 0] + 0.2 * x[:, 1] - 20 * x[:, 2] + rng.normal(size=300) > 1.5)
    model = fit_logistic(x, y, l2=0.5)
    z = (x - model.mean) / model.scale
    a = np.column_stack([np.ones(len(z)), z])
    t = np.where(y, 1.0, -1.0)
    w = np.where(y, len(y) / (2.0 * y.sum()), len(y) / (2.0 * (~y).sum()))
    ref = minimize(_logistic_objective, np.zeros(5), args=(a, t, w, 0.5), method="BFGS", options={"gtol": 1e-10})
    np.testing.assert_allclose(np.r_[model.bias, model.weights], ref.x, atol=1e-5)
    assert _logistic_objective(np.r_[model.bias, model.weights], a, t, w, 0.5) <= ref.fun + 1e-9
    p = model.probability(x)
    assert np.all((p >= 0) & (p <= 1)) and np.mean((p > 0.5) == y) > 0.8


def test_logistic_extremes_separable_nan_constant_and_huge_log_odds():
    from latticecad.detection.errors import ClusterModelError
    from latticecad.detection._classifier import LogisticModel, fit_logistic

    x = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])  # separable; a constant column
    y = np.array([False, False, True, True])
    model = fit_logistic(x, y, l2=1e-3)
    assert np.all(np.isfinite(model.weights)) and model.weights[1] == 0.0  # the constant says nothing
    assert model.probability(x[:2]).max() < 0.5 < model.probability(x[2:]).min()
    # A missing value is the training mean: no effect on the log-odds.
    assert model.decision(np.array([[np.nan, 1.0]]))[0] == pytest.approx(model.bias)
    # Huge log-odds give 0 and 1, never NaN or an overflow warning.
    with np.errstate(all="raise"):
        p = model.probability(np.array([[1e6, 1.0], [-1e6, 1.0]]))
    assert p[0] == 1.0 and 0.0 <= p[1] < 1e-300
    with pytest.raises(ClusterModelError, match="both polyp and other"):
        fit_logistic(x, np.ones(4, bool))
    with pytest.raises(ClusterModelError, match="l2 must be positive"):
        fit_logistic(x, y, l2=0.0)
    with pytest.raises(ClusterModelError, match="do not match"):
        fit_logistic(x, y[:3])
    doc = model.to_dict()
    with pytest.raises(ClusterModelError, match="here: classifier reads features"):
        LogisticModel.from_dict(doc, "here")  # two features named x0, x1: not what candidates give


def test_image_cluster_distance_equals_the_39_feature_path():
    from latticecad.detection._clustering import cluster_distance, image_cluster_distance

    rng = np.random.default_rng(4)
    rgb = rng.random((23, 31, 3)).astype(np.float32)
    polyp = np.zeros((23, 31), bool)
    polyp[5:12, 8:20] = True
    rgb[polyp] *= 0.3
    features = pixel_features(rgb).reshape(-1, 39)
    model = fit_cluster_model(features, polyp.ravel())
    reference = cluster_distance(pixel_features(rgb), model)  # float64, through the 39-vectors
    fast = image_cluster_distance(rgb, model)
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-5 * model.threshold)
    assert fast.shape == (23, 31) and fast.dtype == np.float32
    # Rows wrap around (the seam), columns repeat their edge: a one-row or one-column image works too.
    for shape in ((1, 9, 3), (9, 1, 3)):
        tiny = rng.random(shape).astype(np.float32)
        np.testing.assert_allclose(image_cluster_distance(tiny, model), cluster_distance(pixel_features(tiny), model),
                                   atol=1e-5 * model.threshold)  # fmt: skip
    with pytest.raises(ClusterModelError, match="RGB image"):
        image_cluster_distance(rgb[..., :2], model)


def test_gradient_directions_are_the_trilinear_interpolants_gradient():
    """Against central differences (h = 1e-4 voxel) of scipy's trilinear interpolation, in float64."""
    from scipy.ndimage import map_coordinates

    from latticecad.rendering import field_gradient_directions as wall_gradient_directions
    from latticecad.rendering import Volume

    rng = np.random.default_rng(7)
    data = rng.random((9, 11, 13)).astype(np.float32)
    c, s = np.cos(0.4), np.sin(0.4)
    vol = Volume(data, (1.5, 0.8, 0.6), (10.0, -5.0, 3.0), np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]))
    zyx = rng.uniform([0.2, 0.2, 0.2], [7.8, 9.8, 11.8], size=(200, 3))
    points = vol.index_to_lps(zyx)
    got = wall_gradient_directions(vol, points)
    h = 1e-4
    grad_idx = np.zeros((len(zyx), 3))  # d/d(z, y, x index)
    for a in range(3):
        step = np.zeros(3)
        step[a] = h
        grad_idx[:, a] = (map_coordinates(data.astype(np.float64), (zyx + step).T, order=1)
                          - map_coordinates(data.astype(np.float64), (zyx - step).T, order=1)) / (2 * h)  # fmt: skip
    # Index (z, y, x) derivatives to LPS: d/dp = M^-T d/di with M the index-to-LPS matrix.
    m = vol.index_to_lps_matrix()[:3, :3]
    grad = np.linalg.solve(m.T, grad_idx.T).T
    expected = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    # Outside the grid and NaN points give NaN; a flat field too.
    out = wall_gradient_directions(vol, np.array([[1e4, 0, 0], [np.nan, 0, 0]]))
    assert np.isnan(out).all()
    flat = Volume(np.ones((4, 4, 4), np.float32), (1.0, 1.0, 1.0))
    assert np.isnan(wall_gradient_directions(flat, flat.index_to_lps(np.array([[1.5, 1.5, 1.5]])))).all()


def test_boosted_trees_learn_an_interaction_a_line_cannot_and_round_trip():
    from latticecad.detection._classifier import BoostedTrees, classifier_from_dict, fit_boosted_trees, fit_logistic

    rng = np.random.default_rng(5)
    x = rng.normal(size=(600, 3))
    y = (x[:, 0] > 0.3) & (x[:, 1] < -0.2)  # "raised and dark": an AND of two features
    trees = fit_boosted_trees(x, y)
    line = fit_logistic(x, y)
    test = rng.normal(size=(2000, 3))
    truth = (test[:, 0] > 0.3) & (test[:, 1] < -0.2)
    assert np.mean((trees.probability(test) > 0.5) == truth) > 0.95
    assert np.mean((trees.probability(test) > 0.5) == truth) > np.mean((line.probability(test) > 0.5) == truth)
    # Deterministic: the same data, the same model.
    again = fit_boosted_trees(x, y)
    assert all(np.array_equal(a[k], b[k]) for a, b in zip(trees.trees, again.trees, strict=True) for k in a)
    # A missing value takes the training median; huge inputs give finite probabilities.
    probe = np.array([[np.nan, -1.0, 0.0], [np.median(x[:, 0]), -1.0, 0.0], [1e300, -1e300, 0.0]])
    p = trees.probability(probe)
    assert p[0] == p[1] and np.all(np.isfinite(p)) and np.all((p >= 0) & (p <= 1))
    # Round trip through the detector file's form; the wrong features are refused.
    doc = trees.to_dict()
    assert doc["kind"] == "boosted trees"
    with pytest.raises(ClusterModelError, match="here: classifier reads features"):
        classifier_from_dict(doc, "here")  # named x0, x1, x2: not what candidates give
    from latticecad.detection._classifier import CANDIDATE_FEATURES

    wide = np.column_stack([x, np.zeros((len(x), len(CANDIDATE_FEATURES) - 3))])
    model = fit_boosted_trees(wide, y, n_trees=5)
    back = classifier_from_dict(model.to_dict(), "file")
    assert isinstance(back, BoostedTrees)
    np.testing.assert_array_equal(back.decision(wide), model.decision(wide))
    broken = model.to_dict()
    broken["trees"][0]["left"][0] = 999
    with pytest.raises(ClusterModelError, match="malformed tree"):
        classifier_from_dict(broken, "file")
    with pytest.raises(ClusterModelError, match="unknown classifier kind"):
        classifier_from_dict({"kind": "forest"}, "file")
    with pytest.raises(ClusterModelError, match="bad boosting parameters"):
        fit_boosted_trees(x, y, learning_rate=0.0)


def test_a_boosted_tree_stump_takes_the_best_split_a_brute_force_search_finds():
    """One tree of depth 1: its split has the largest Newton gain over every (feature, quantile threshold)."""
    from latticecad.detection._classifier import fit_boosted_trees
    from latticecad.detection._classifier import _split_candidates

    rng = np.random.default_rng(9)
    x = rng.normal(size=(300, 4))
    y = x[:, 2] + 0.5 * rng.normal(size=300) > 0.4
    model = fit_boosted_trees(x, y, n_trees=1, depth=1, learning_rate=1.0, min_leaf=5)
    (tree,) = model.trees
    w = np.where(y, len(y) / (2.0 * y.sum()), len(y) / (2.0 * (~y).sum()))
    g, h = w * (0.5 - y), w * 0.25  # at log-odds 0
    best = (-np.inf, None, None)
    for j, thresholds in enumerate(_split_candidates(x, 32)):
        for t in thresholds:
            left = x[:, j] <= t
            if left.sum() < 5 or (~left).sum() < 5:
                continue
            gain = g[left].sum() ** 2 / (h[left].sum() + 1) + g[~left].sum() ** 2 / (h[~left].sum() + 1)
            if gain > best[0]:
                best = (gain, j, t)
    assert tree["feature"][0] == best[1] == 2 and tree["threshold"][0] == pytest.approx(best[2])
    left = x[:, 2] <= tree["threshold"][0]
    np.testing.assert_allclose(tree["value"][tree["left"][0]], -g[left].sum() / (h[left].sum() + 1))


def test_wall_candidates_equal_the_two_separate_searches(phantom_flat):
    from latticecad.detection import biopsy_image, find_candidates, load_default_detector
    from latticecad.detection._candidates import protrusion_candidates, wall_candidates

    phantom, seg, surface, flat, _, _ = phantom_flat
    image = biopsy_image(flat, seg.cleansing.volume, lumen=seg.labels == surface.label, tissue_fraction=seg.cleansing.tissue_fraction,
                         pixel_mm=0.5)  # fmt: skip
    cluster = load_default_detector().cluster
    apart = find_candidates(image, cluster, seg.cleansing.volume) + protrusion_candidates(flat, seg.cleansing.volume)
    together = wall_candidates(image, cluster, seg.cleansing.volume, flat)
    import dataclasses
    import json

    def text(found):  # NaN-proof comparison, bit for bit in the printed floats
        return json.dumps([dataclasses.asdict(c) for c in found])

    assert [c.id for c in together] == [c.id for c in apart] and text(together) == text(apart)
    assert text(wall_candidates(image, cluster, seg.cleansing.volume)) == text(find_candidates(image, cluster,
                                                                                             seg.cleansing.volume))


def test_the_detector_refuses_an_image_rendered_with_another_transfer_function(phantom_flat):
    import dataclasses

    from latticecad.detection import DetectionError, biopsy_image, colon_transfer_function, detect_polyps, load_default_detector
    from latticecad.detection._colours import transfer_function_record

    phantom, seg, surface, flat, line, cams = phantom_flat
    detector = load_default_detector()
    # The shipped detector records the colour code its training images were rendered with.
    assert detector.transfer_function == transfer_function_record(colon_transfer_function("colon-biopsy"))
    image = biopsy_image(flat, seg.cleansing.volume, lumen=seg.labels == surface.label, tissue_fraction=seg.cleansing.tissue_fraction,
                         pixel_mm=0.5)  # fmt: skip
    assert image.transfer_function == detector.transfer_function
    endoscopic = dataclasses.replace(image, transfer_function=transfer_function_record(colon_transfer_function("colon-endoscopic")))
    with pytest.raises(DetectionError, match="rendered with the transfer function 'colon-endoscopic'.*'colon-biopsy'"):
        detect_polyps(endoscopic, detector, seg.cleansing.volume, flat=flat)


def _pedunculated_wall(h=0.5, n=80):
    """Tissue (40 HU) below z = 0 and a pedunculated polyp on it: an 8 mm head on a 10 mm stalk; gas above."""
    from latticecad.rendering import Volume

    z, y, x = (np.indices((n, n, n)) - n // 2) * h
    tissue = z < 0
    tissue |= (x**2 + y**2 < 1.5**2) & (z >= 0) & (z <= 10)  # the stalk
    tissue |= x**2 + y**2 + (z - 11) ** 2 < 4.0**2  # the head, its top at z = 15
    data = np.where(tissue, 40.0, -1000.0).astype(np.float32)
    origin = (-(n // 2) * h,) * 3
    return Volume(data, (h, h, h), origin)  # x, y, z in LPS equal the grid's (identity direction)


def test_candidates_on_one_polyp_share_its_apex_and_one_survives():
    """A stalk's base and its head gave two candidates 10-15 mm apart, both kept (10 duplicates in 12 held-out
    studies); they share the protrusion's apex, and the detector keeps the better one."""
    from latticecad.detection import Candidate
    from latticecad.detection._detector import _one_per_polyp
    from latticecad.detection._size import protrusion_apex

    vol = _pedunculated_wall()
    top = np.array([0.0, 0.0, 15.0])
    for point in ([0.0, 0.0, 15.0], [4.0, 0.0, 11.0], [1.5, 0.0, 2.0]):  # the head's top, its side, the stalk's base
        assert np.linalg.norm(protrusion_apex(vol, np.array(point)) - top) < 1.5, point
    flat_wall = np.array([15.0, 15.0, -0.25])
    np.testing.assert_array_equal(protrusion_apex(vol, flat_wall), flat_wall)  # no protrusion: the point itself
    assert np.isnan(protrusion_apex(vol, np.full(3, np.nan))).all()
    constant = vol.with_data(np.zeros_like(vol.data))
    np.testing.assert_array_equal(protrusion_apex(constant, top), top)

    def cand(i, position, diameter):
        return Candidate(f"C{i}", tuple(position), diameter, 1.0 - 0.1 * i, (-1, -1, -1, -1), None)

    head, stalk, elsewhere = cand(1, [0.0, 0.0, 15.0], 6.0), cand(2, [1.5, 0.0, 2.0], 4.0), cand(3, [15.0, 15.0, -0.25], 6.0)
    assert [c.id for c in _one_per_polyp([head, stalk, elsewhere], vol)] == ["C1", "C3"]

    # Pieces of one wide capless patch of the image stand for one lesion at most: the best is kept; a
    # piece of another patch, or a capped candidate in the same patch, is judged on its own.
    from dataclasses import replace

    from latticecad.detection import CandidateFeatures
    from latticecad.detection._candidates import SPLIT_REGION_MM

    nan = float("nan")
    wide = CandidateFeatures("biopsy image", 2000.0, SPLIT_REGION_MM + 10, 900, 50, 0.0, 0.0, 0.0, nan, nan, nan, nan,
                             nan, nan, (nan, nan, nan), nan, 0.0, 0.5, 10.0)  # fmt: skip

    def piece(i, x, y=-15.0, bbox=(0, 0, 50, 60), features=wide):
        return Candidate(f"C{i}", (x, y, -0.25), 8.0, 1.0 - 0.1 * i, bbox, features)

    pieces = [piece(1, -15.0), piece(2, -3.0), piece(3, 9.0, bbox=(0, 70, 40, 120)),
              piece(4, 9.0, y=15.0, features=replace(wide, cap_area_mm2=12.0))]  # fmt: skip
    assert [c.id for c in _one_per_polyp(pieces, vol)] == ["C1", "C3", "C4"]


def test_the_ct_noise_is_the_voxels_sd_white_or_correlated_and_edges_do_not_count():
    from scipy import ndimage

    from latticecad.detection._candidates import ct_noise_sd_hu
    from latticecad.rendering import Volume

    rng = np.random.default_rng(11)
    truth = np.full((24, 64, 128), -100.0)  # fat ...
    truth[:, :, 40:88] = 40.0  # ... beside soft tissue (two edges in every row: 3 % of the pairs straddle one)
    truth[:, 28:36, 60:68] = -1000.0  # and a gas tube: outside the window, never measured
    for sd in (10.0, 30.0, 60.0):
        white = rng.normal(0.0, sd, truth.shape)
        assert ct_noise_sd_hu(Volume(np.rint(truth + white).astype(np.int16), (1.0, 1.0, 1.0))) == pytest.approx(sd, rel=0.05)
        # Noise a reconstruction kernel correlated (0.7 voxel Gaussian), scaled to the same sd per voxel:
        # pairs two voxels apart still see most of it (adjacent ones would see 63 %).
        smooth = ndimage.gaussian_filter(rng.normal(0.0, 1.0, truth.shape), 0.7)
        smooth *= sd / smooth.std()
        estimate = ct_noise_sd_hu(Volume(np.rint(truth + smooth).astype(np.int16), (1.0, 1.0, 1.0)))
        assert 0.88 * sd < estimate < 1.06 * sd
    # Same seed, same figure; a noiseless CT has none; nothing to measure gives NaN, not an error.
    noisy = Volume(np.rint(truth + rng.normal(0.0, 20.0, truth.shape)).astype(np.int16), (1.0, 1.0, 1.0))
    assert ct_noise_sd_hu(noisy) == ct_noise_sd_hu(noisy)
    assert ct_noise_sd_hu(Volume(truth.astype(np.int16), (1.0, 1.0, 1.0))) == 0.0
    assert np.isnan(ct_noise_sd_hu(Volume(np.full((8, 8, 8), -1000, np.int16), (1.0, 1.0, 1.0))))  # all gas
    assert np.isnan(ct_noise_sd_hu(Volume(np.zeros((8, 8, 2), np.int16), (1.0, 1.0, 1.0))))  # rows too short
    assert np.isnan(ct_noise_sd_hu(Volume(np.zeros((1, 1, 1), np.int16), (1.0, 1.0, 1.0))))  # a single voxel


def test_the_classifier_reads_the_spread_beneath_less_the_studys_noise():
    from dataclasses import replace

    from latticecad.detection import Candidate
    from latticecad.detection._candidates import CandidateFeatures
    from latticecad.detection._classifier import CANDIDATE_FEATURES, candidate_feature_matrix

    base = CandidateFeatures(
        source="biopsy image", region_area_mm2=50.0, region_diameter_mm=8.0, region_size=10, samples=100,
        cap_area_mm2=20.0, cap_fraction=0.8, ridge_fraction=0.1, mean_shape_index=0.9, mean_curvedness_per_mm=0.2,
        ct_mean_hu=20.0, ct_median_hu=25.0, ct_gas_fraction=0.0, ct_peak_hu=40.0,
        ct_median_by_depth_hu=(20.0, 25.0, 30.0), ct_std_hu=50.0, log_area_scale=0.1, closeness=0.5,
    )  # fmt: skip
    column = CANDIDATE_FEATURES.index("ct_excess_std_hu")

    def row(**changes):
        c = Candidate("C1", (0.0, 0.0, 0.0), 7.0, 0.5, (0, 0, 1, 1), replace(base, **changes))
        return candidate_feature_matrix([c])[0]

    assert row(ct_noise_sd_hu=30.0)[column] == pytest.approx(0.40)  # sqrt(50^2 - 30^2) = 40 HU
    assert row(ct_noise_sd_hu=60.0)[column] == 0.0  # all of it noise: never a negative variance
    assert row()[column] == pytest.approx(0.50)  # no noise figure: as measured
    assert np.isnan(row(ct_std_hu=float("nan"), ct_noise_sd_hu=30.0)[column])  # nothing beneath stays missing
