"""Lattices (ch. 1.1, 4.2) and lattice volumes (ch. 4.3, 4.6), against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from latticecad.rendering import BCC, CC, FCC, Volume, reconstruct, resample_volume
from latticecad.rendering._lattice import FCC_LINK_VECTORS, fcc_closest_link, fcc_inverse_link, fcc_nearest_site, fcc_neighbour, fcc_site_position
from latticecad.rendering.errors import VolumeError
from latticecad.rendering._lattice_volume import LatticeVolume, marschner_lobb, sample_function

coord = st.floats(-20, 20, allow_nan=False)
point = st.tuples(coord, coord, coord)


def _brute_force_fcc_sites(centre: np.ndarray, r: int = 3) -> tuple[np.ndarray, np.ndarray]:
    base = np.floor(centre).astype(int)
    kc = int(np.floor(centre[2] / FCC_VZ_Z))
    i, j, k = np.meshgrid(
        np.arange(base[0] - r, base[0] + r + 1),
        np.arange(base[1] - r, base[1] + r + 1),
        np.arange(kc - r, kc + r + 1),
        indexing="ij",
    )
    ijk = np.stack([i, j, k], -1).reshape(-1, 3)
    return ijk, fcc_site_position(ijk)


FCC_VZ_Z = np.sqrt(2) / 2


@pytest.mark.parametrize(
    "lattice, counts, distances",
    [
        (CC, (6, 12, 8), (1, np.sqrt(2), np.sqrt(3))),
        (BCC, (8, 6, 12), (np.sqrt(3) / 2, 1, np.sqrt(2))),
        (FCC, (12, 6, 24), (np.sqrt(0.5), 1, np.sqrt(1.5))),
    ],
)
def test_neighbour_shells(lattice, counts, distances):
    for shell, (count, dist) in enumerate(zip(counts, distances), start=1):
        offsets = lattice.neighbour_offsets(shell)
        assert offsets.shape == (count, 3)
        np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), dist)
        assert lattice.shell_distance(shell) == pytest.approx(dist)
    assert lattice.sites_per_unit_volume == pytest.approx({"cc": 1, "bcc": 2, "fcc": 4}[lattice.name])


def test_generator_matrices_are_the_dissertations():
    # Columns of M_BCC and M_FCC (ch. 1.1).
    np.testing.assert_array_equal(BCC.generator, [[1, 0, 0.5], [0, 1, 0.5], [0, 0, 0.5]])
    np.testing.assert_array_equal(FCC.generator, [[0.5, 0, 0.5], [0, 0.5, 0.5], [0.5, 0.5, 0]])
    # Each FCC site is the centre of a cube face or a corner: coordinates sum to an integer.
    sites = FCC.site(np.array([[1, 2, 3], [-4, 0, 7]]))
    assert np.allclose(np.mod(sites.sum(1), 1), 0)


@settings(max_examples=200, deadline=None)
@given(point, st.sampled_from([CC, BCC, FCC]))
def test_generic_nearest_site_is_brute_force_nearest(p, lattice):
    p = np.array(p)
    found = lattice.site(lattice.nearest_site(p))
    n = np.stack(np.meshgrid(*[np.arange(-4, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    guess = np.rint(lattice.lattice_coordinates(p)).astype(int)
    brute = lattice.site(guess + n)
    assert np.linalg.norm(found - p) <= np.linalg.norm(brute - p, axis=1).min() + 1e-12


def test_fcc_layered_storage_eq_4_1():
    np.testing.assert_allclose(fcc_site_position([0, 0, 0]), [0, 0, 0])
    np.testing.assert_allclose(fcc_site_position([2, 3, 1]), [2.5, 3.5, np.sqrt(2) / 2])
    np.testing.assert_allclose(fcc_site_position([2, 3, 2]), [2, 3, np.sqrt(2)])
    # The layered lattice is the ch. 1.1 FCC rotated by pi/4 about z and scaled to unit
    # neighbour distance: both have 12 neighbours at distance 1 after scaling.
    ijk = np.array([[0, 0, 0]])
    neighbours = fcc_site_position(fcc_neighbour(np.repeat(ijk, 12, 0), np.arange(12)))
    np.testing.assert_allclose(np.linalg.norm(neighbours, axis=1), 1.0)


@settings(max_examples=300, deadline=None)
@given(point)
def test_fcc_two_layer_nearest_site_equals_brute_force(p):
    p = np.array(p)
    found = fcc_site_position(fcc_nearest_site(p))
    _, sites = _brute_force_fcc_sites(p)
    assert np.linalg.norm(found - p) <= np.linalg.norm(sites - p, axis=1).min() + 1e-12


def test_fcc_nearest_site_vectorised_matches_scalar():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (500, 3))
    vec = fcc_nearest_site(pts)
    for q, s in zip(pts[:50], vec[:50]):
        np.testing.assert_array_equal(fcc_nearest_site(q), s)


@settings(max_examples=200, deadline=None)
@given(st.integers(-50, 50), st.integers(-50, 50), st.integers(-50, 50), st.integers(0, 11))
def test_fcc_link_there_and_back(i, j, k, link):
    site = np.array([i, j, k])
    there = fcc_neighbour(site, link)
    # The neighbour lies along the link vector of Table 4.1, at distance 1.
    np.testing.assert_allclose(fcc_site_position(there) - fcc_site_position(site), FCC_LINK_VECTORS[link], atol=1e-12)
    back = fcc_neighbour(there, fcc_inverse_link(link))
    np.testing.assert_array_equal(back, site)


def test_fcc_link_vectors_inverse_is_11_minus_i():
    np.testing.assert_allclose(FCC_LINK_VECTORS[::-1], -FCC_LINK_VECTORS)
    np.testing.assert_allclose(np.linalg.norm(FCC_LINK_VECTORS, axis=1), 1.0)
    with pytest.raises(ValueError, match="0..11"):
        fcc_neighbour([0, 0, 0], 12)


direction = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=400, deadline=None)
@given(direction, st.sampled_from(["projection", "sign"]))
def test_fcc_closest_link_is_argmax_of_dot_product(d, method):
    d = np.array(d)
    link = fcc_closest_link(d, method=method)
    dots = FCC_LINK_VECTORS @ d
    assert dots[link] >= dots.max() - 1e-12


def test_fcc_closest_link_of_each_link_is_itself():
    for method in ("projection", "sign"):
        np.testing.assert_array_equal(fcc_closest_link(FCC_LINK_VECTORS, method=method), np.arange(12))
    with pytest.raises(ValueError, match="method"):
        fcc_closest_link([1, 0, 0], method="nearest")


# -- lattice volumes ---------------------------------------------------------


def _ml_volume(n: int) -> tuple[Volume, float]:
    spacing = 2.0 / (n - 1)
    g = np.linspace(-1, 1, n)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    data = marschner_lobb(np.stack([x, y, z], -1))
    return Volume(data, (spacing,) * 3, (-1.0, -1.0, -1.0)), spacing


@pytest.mark.parametrize("kind", ["cc", "bcc", "fcc"])
def test_resampling_keeps_sample_count_and_constants(kind):
    vol = Volume(np.full((20, 24, 22), 7.5), (1.0, 1.2, 0.9))
    lv = resample_volume(vol, kind)
    assert abs(lv.n_sites / vol.data.size - 1) < 0.25
    np.testing.assert_allclose(lv.data, 7.5)
    pts = lv.site_positions_mm()
    extent = (np.array(vol.shape[::-1]) - 1) * np.array(vol.spacing_mm[::-1])
    assert pts.min() >= -1e-9 and np.all(pts.max(0) <= extent + 1e-9)
    rng = np.random.default_rng(1)
    q = rng.uniform(2, 15, (200, 3))
    np.testing.assert_allclose(reconstruct(lv, q), 7.5)


@pytest.mark.parametrize("kind", ["bcc", "fcc"])
def test_resampled_sites_hold_the_source_signal(kind):
    """Sites resampled from a smooth field carry it; the windowed sinc beats trilinear."""
    n = 24
    g = np.arange(n) * 1.0
    z, y, x = np.meshgrid(g, g, g, indexing="ij")

    def field(p):
        return np.sin(p[..., 0] / 4) * np.cos(p[..., 1] / 5) + 0.1 * p[..., 2]

    vol = Volume(field(np.stack([x, y, z], -1)), (1.0, 1.0, 1.0))
    err = {}
    for filter in ("sinc", "trilinear"):
        lv = resample_volume(vol, kind, filter=filter)
        pts = lv.site_positions_mm()
        inner = np.all((pts > 4) & (pts < n - 5), axis=1)
        err[filter] = np.abs(lv.sample_values()[inner] - field(pts[inner])).max()
    # Trilinear loses about (pi/12.5)^2/8 of a 25-voxel sine; Lanczos-3 about half of that.
    assert err["trilinear"] < 2e-2
    assert err["sinc"] < 0.6 * err["trilinear"]


def test_trilinear_reconstruction_is_exact_for_linear_fields():
    vol = Volume(np.fromfunction(lambda z, y, x: 2 * x - y + 0.5 * z, (6, 7, 8)), (1.0, 1.0, 1.0))
    lv = resample_volume(vol, "cc", unit_mm=1.0, filter="trilinear")
    pts = np.random.default_rng(2).uniform(0, 5, (100, 3))
    np.testing.assert_allclose(reconstruct(lv, pts, filter="trilinear"), 2 * pts[:, 0] - pts[:, 1] + 0.5 * pts[:, 2])
    with pytest.raises(VolumeError, match="CC lattice"):
        reconstruct(resample_volume(vol, "fcc"), pts, filter="trilinear")


def test_marschner_lobb_reconstruction_improves_with_resolution():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.8, 0.8, (3000, 3))
    truth = marschner_lobb(pts)
    errors = {}
    for n in (24, 48):
        vol, _ = _ml_volume(n)
        lv = resample_volume(vol, "fcc")
        errors[n] = np.sqrt(np.mean((reconstruct(lv, pts - vol.origin_lps_mm) - truth) ** 2))
    assert errors[48] < 0.7 * errors[24]


def test_resampling_refuses_nan():
    data = np.zeros((4, 4, 4))
    data[1, 2, 3] = np.nan
    with pytest.raises(VolumeError, match="NaN"):
        resample_volume(Volume(data, (1, 1, 1)), "fcc")


@pytest.mark.parametrize("kind", ["cc", "bcc", "fcc"])
def test_sampled_function_matches_resampled_volume_sites(kind):
    """Sites from sample_function sit where resample_volume puts them, with the function's values."""
    vol, spacing = _ml_volume(20)
    lv = resample_volume(vol, kind)
    exact = sample_function(kind, (2.0, 2.0, 2.0), lv.unit_mm, lambda p: marschner_lobb(p - 1.0))
    assert exact.data.shape == lv.data.shape
    np.testing.assert_allclose(exact.site_positions_mm(), lv.site_positions_mm(), atol=1e-12)
    np.testing.assert_allclose(exact.sample_values(), marschner_lobb(exact.site_positions_mm() - 1.0))


def test_non_finite_points_and_zero_directions_are_refused():
    with pytest.raises(ValueError, match="finite"):
        fcc_nearest_site([0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="finite"):
        FCC.nearest_site([[np.inf, 0.0, 0.0]])
    with pytest.raises(ValueError, match="zero direction"):
        fcc_closest_link([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    # Huge but finite coordinates still work (int64 indices).
    site = fcc_nearest_site([1e12, -1e12, 1e12])
    assert np.linalg.norm(fcc_site_position(site) - [1e12, -1e12, 1e12]) < 1.0


# -- ray casting lattice volumes -------------------------------------------------


def _lattice_scene(kind: str):
    from latticecad.rendering import TransferFunction, orbit_camera

    z, y, x = np.indices((20, 22, 24), dtype=np.float64)
    r = np.sqrt((x - 11.5) ** 2 + (y - 10.5) ** 2 + ((z - 9.5) * 1.2) ** 2)
    vol = Volume((100 * np.exp(-((r / 7) ** 2))).astype(np.float32), (1.0, 0.9, 0.9))
    tf = TransferFunction([0, 30, 40, 60, 100], [[0, 0, 0, 0], [1, 0.5, 0.2, 0], [1, 0.8, 0.4, 0.5],
                                                 [0.3, 0.5, 1, 0.1], [1, 1, 1, 0.3]])  # fmt: skip
    return resample_volume(vol, kind), tf, orbit_camera(vol, azimuth_deg=30, elevation_deg=20, size=(20, 20))


@pytest.mark.parametrize("kind, reconstruction", [(k, r) for k in ("cc", "bcc", "fcc") for r in ("linear", "gaussian")]
                         + [("cc", "box"), ("bcc", "box"), ("fcc", "delaunay")])  # fmt: skip
def test_the_caster_renders_lattices_as_the_float64_reference(kind, reconstruction):
    from latticecad.rendering import OpenCLRayCaster, RenderSettings, ShadingModel, render_reference

    lv, tf, cam = _lattice_scene(kind)
    caster = OpenCLRayCaster(lv)
    for settings in (RenderSettings(0.5, 1.0, reconstruction=reconstruction, skip_empty="always"),
                     RenderSettings(0.7, 0.99, shading=ShadingModel(), classification="pre", reconstruction=reconstruction,
                                    skip_empty="always")):  # fmt: skip
        fast = caster.render(tf, cam, settings)
        reference = render_reference(lv, tf, cam, settings=settings).image
        assert reference[..., 3].max() > 0.5  # the blob is in view
        np.testing.assert_allclose(fast.image, reference, atol=3e-4)
        assert fast.stats["lattice"] == kind and fast.stats["reconstruction"] == reconstruction
        # Empty-space skipping passes only bricks whose sites cannot show.
        unskipped = caster.render(tf, cam, RenderSettings(**{**settings.__dict__, "ess_block": 0})).image
        np.testing.assert_allclose(fast.image, unskipped, atol=1e-6)


def test_lattice_bricks_skip_empty_space_and_keep_the_image():
    from latticecad.rendering import OpenCLRayCaster, RenderSettings, TransferFunction, orbit_camera

    data = np.zeros((48, 48, 48), np.float32)
    data[20:27, 21:28, 22:29] = 100.0  # one block in an empty box
    vol = Volume(data, (1.0, 1.0, 1.0))
    tf = TransferFunction([0, 40, 100], [[1, 1, 1, 0], [1, 1, 1, 0], [1, 0.5, 0.2, 0.4]])
    cam = orbit_camera(vol, azimuth_deg=25, elevation_deg=15, size=(24, 24))
    for kind, reconstruction in (("bcc", "linear"), ("bcc", "gaussian"), ("bcc", "box"), ("fcc", "linear"),
                                 ("fcc", "gaussian"), ("fcc", "delaunay")):  # fmt: skip
        caster = OpenCLRayCaster(resample_volume(vol, kind, filter="trilinear"))
        settings = RenderSettings(0.5, 1.0, reconstruction=reconstruction, skip_empty="always")
        skipping = caster.render(tf, cam, settings)
        plain = caster.render(tf, cam, RenderSettings(0.5, 1.0, ess_block=0, reconstruction=reconstruction))
        assert skipping.stats["bricks"]["empty"] > 0 and skipping.stats["samples"] < 0.5 * plain.stats["samples"]
        np.testing.assert_allclose(skipping.image, plain.image, atol=1e-6)
        assert plain.image[..., 3].max() > 0.3


def test_lattice_rendering_at_the_extremes():
    from latticecad.rendering import (Camera, OpenCLRayCaster, RenderSettings, ShadingModel, TransferFunction,
                                      render_reference)
    from latticecad.rendering.errors import RenderError

    # A constant lattice: the field is the constant (both reconstructions are weighted means), so an
    # orthographic ray through the box composites 1 - (1 - a)^(L / unit length) at any step.
    for kind in ("bcc", "fcc"):
        lv = resample_volume(Volume(np.full((10, 10, 10), 50.0, np.float32), (1.0, 1.0, 1.0)), kind)
        extent = lv.extent_mm()
        centre = 0.5 * extent
        cam = Camera((centre[0], centre[1], -20.0), tuple(centre), (0, 1, 0), 4, 4, "orthographic", ortho_height_mm=2.0)
        tf = TransferFunction([0, 100], [[1, 0.5, 0.25, 0.2], [1, 0.5, 0.25, 0.2]])
        for reconstruction in ("linear", "gaussian", "box") if kind == "bcc" else ("linear", "gaussian", "delaunay"):
            for step in (0.01, 0.37, 4.0):
                settings = RenderSettings(step, 1.0, reconstruction=reconstruction)
                fast = OpenCLRayCaster(lv).render(tf, cam, settings).image
                expected = 1 - 0.8 ** extent[2]
                np.testing.assert_allclose(fast[..., 3], expected, rtol=2e-3)
                if step >= 0.37:
                    np.testing.assert_allclose(render_reference(lv, tf, cam, settings=settings).image[..., 3], expected,
                                               rtol=1e-9)  # fmt: skip
    # Opacity 1: the first sample is the picture; opacity 0: nothing.
    lv, _, cam = _lattice_scene("fcc")
    caster = OpenCLRayCaster(lv)
    for alpha in (0.0, 1.0):
        tf = TransferFunction([0, 100], [[1, 0.5, 0.25, alpha], [1, 0.5, 0.25, alpha]])
        image = caster.render(tf, cam, RenderSettings(0.5, 1.0)).image
        assert np.all(image[..., 3] == 0) if alpha == 0 else np.all((image[..., 3] == 0) | (image[..., 3] == 1))
    # What a lattice cannot do, said where it is asked.
    with pytest.raises(RenderError, match="computed on the fly"):
        caster.render(tf, cam, RenderSettings(shading=ShadingModel(), gradients="volume"))
    from latticecad.rendering import OpenCLRayCaster as Caster

    with pytest.raises(RenderError, match="resample it to a lattice"):
        Caster(Volume(np.zeros((4, 4, 4), np.float32), (1, 1, 1))).render(tf, cam, RenderSettings(reconstruction="gaussian"))
    with pytest.raises(RenderError, match="resample it to a lattice"):
        render_reference(Volume(np.zeros((4, 4, 4), np.float32), (1, 1, 1)), tf, cam, settings=RenderSettings(reconstruction="gaussian"))
    with pytest.raises(RenderError, match="reconstruction must be one of"):
        RenderSettings(reconstruction="cubic")
    with pytest.raises(RenderError, match="box-spline reconstruction is built for CC and BCC"):
        caster.render(tf, cam, RenderSettings(reconstruction="box"))  # the FCC lattice
    with pytest.raises(VolumeError, match="box-spline reconstruction is built for the CC and BCC"):
        reconstruct(lv, np.zeros((1, 3)), filter="box")


def test_the_bcc_box_spline_is_linear_interpolation_on_the_delaunay_tetrahedra():
    from scipy.interpolate import LinearNDInterpolator

    rng = np.random.default_rng(3)
    n, unit = 6, 1.7
    lv = LatticeVolume("bcc", rng.normal(size=(2, n, n, n)), unit)
    sites = lv.site_positions_mm()
    inside = rng.uniform(unit, (n - 2) * unit, (3000, 3))
    # The lattice's Delaunay tessellation is unique (no five sites on a sphere), so scipy's is the same.
    np.testing.assert_allclose(reconstruct(lv, inside, filter="box"), LinearNDInterpolator(sites, lv.sample_values())(inside),
                               atol=1e-12)  # fmt: skip
    # It interpolates (every site's own value) and reproduces linear fields; 4 sites, weights >= 0 summing to 1.
    np.testing.assert_allclose(reconstruct(lv, sites, filter="box"), lv.sample_values(), atol=1e-12)
    values = sites @ np.array([0.3, -1.2, 0.7]) + 2.0
    linear = LatticeVolume("bcc", values.reshape(2, n, n, n), unit)
    np.testing.assert_allclose(reconstruct(linear, inside, filter="box"), inside @ np.array([0.3, -1.2, 0.7]) + 2.0,
                               atol=1e-12)  # fmt: skip
    from latticecad.rendering._lattice_volume import bcc_box_tetrahedron

    _, weights = bcc_box_tetrahedron(rng.uniform(-1, 1, (1000, 3)))
    assert weights.min() >= -1e-12 and np.allclose(weights.sum(1), 1.0)


def test_linear_reconstruction_is_exact_for_linear_fields_inside_every_sub_grid():
    z, y, x = np.indices((12, 14, 16)).astype(float)
    vol = Volume((2 * x - y + 0.5 * z).astype(np.float32), (1.0, 1.0, 1.0))
    rng = np.random.default_rng(0)
    for kind in ("cc", "bcc", "fcc"):
        lv = resample_volume(vol, kind, filter="trilinear")
        grids = lv.sub_grids()
        lo = np.max([o for o, _, _ in grids], axis=0)
        hi = np.min([o + (np.array(v.shape[::-1]) - 1) * s for o, s, v in grids], axis=0)
        pts = lo + rng.uniform(0, 1, (300, 3)) * (hi - lo)
        np.testing.assert_allclose(reconstruct(lv, pts, filter="linear"), 2 * pts[:, 0] - pts[:, 1] + 0.5 * pts[:, 2],
                                   atol=1e-9)  # fmt: skip


@pytest.mark.parametrize("kind, reconstruction", [("bcc", "box"), ("fcc", "delaunay")])
def test_the_box_spline_at_the_lattice_faces_clamps_every_site_as_the_reference(kind, reconstruction):
    # A ramp seen across a corner: the samples near the faces read sites beyond the sub-grids, which
    # the reference clamps one by one and the kernel reads from its padded copies.
    from latticecad.rendering import (OpenCLRayCaster, RenderSettings, ShadingModel, TransferFunction, orbit_camera,
                                      render_reference)

    z, y, x = np.indices((9, 10, 11), dtype=np.float64)
    vol = Volume((8 * x + 3 * y - 2 * z + 20).astype(np.float32), (1.0, 1.0, 1.0))
    lv = resample_volume(vol, kind, filter="trilinear")
    tf = TransferFunction([0, 60, 120], [[1, 0.2, 0.1, 0.05], [0.2, 1, 0.4, 0.2], [0.3, 0.4, 1, 0.6]])
    cam = orbit_camera(vol, azimuth_deg=40, elevation_deg=35, size=(24, 24))
    caster = OpenCLRayCaster(lv)
    for settings in (RenderSettings(0.3, 1.0, reconstruction=reconstruction),
                     RenderSettings(0.6, 0.99, reconstruction=reconstruction, shading=ShadingModel())):  # fmt: skip
        fast = caster.render(tf, cam, settings)
        reference = render_reference(lv, tf, cam, settings=settings).image
        assert reference[..., 3].max() > 0.5 and (reference[..., 3] == 0).any()  # the box's outline is in view
        np.testing.assert_allclose(fast.image, reference, atol=3e-4)


def test_the_fcc_delaunay_interpolation_is_linear_on_its_tetrahedra_and_octahedra():
    from scipy.interpolate import LinearNDInterpolator

    from latticecad.rendering._lattice_volume import fcc_delaunay_cell

    rng = np.random.default_rng(4)
    n, unit = 8, 1.3
    lv = LatticeVolume("fcc", rng.normal(size=(n, n, n)), unit)  # layered: (layers, y, x)
    sites = lv.site_positions_mm()
    values = lv.sample_values()
    inside = rng.uniform(2 * unit, (n - 3) * unit * np.array([1, 1, np.sqrt(0.5)]), (4000, 3))
    # Which cell each point is in: in the cubic frame (x + y, x - y, sqrt(2) z), a unit cube's non-site
    # corners are octahedra's centres; a point within L1 distance 1 of one is in that octahedron.
    x, y, z = (inside / unit).T
    abc = np.stack([x + y, x - y, np.sqrt(2) * z], 1)
    corner = np.floor(abc)
    offsets, weights = fcc_delaunay_cell(abc - corner, corner.sum(1).astype(int) % 2)
    in_tetrahedron = weights[:, 4:].max(axis=1) == 0  # (the octahedron's vertices beyond the cube weigh > 0)
    assert 0.2 < in_tetrahedron.mean() < 0.5  # a third of space is tetrahedra
    # On the tetrahedra, the Delaunay tessellation is unique: scipy's linear interpolation agrees there.
    # (Its octahedra are split along some diagonal; ours are not, so they differ there.)
    got = reconstruct(lv, inside, filter="delaunay")
    np.testing.assert_allclose(got[in_tetrahedron], LinearNDInterpolator(sites, values)(inside[in_tetrahedron]), atol=1e-12)
    # Weights >= 0 summing to 1, at most 6 sites, those weighed being lattice sites (even coordinate sums).
    assert weights.min() >= -1e-12 and np.allclose(weights.sum(1), 1.0)
    assert np.all(((corner[:, None, :] + offsets).sum(axis=2) % 2 == 0) | (weights == 0))
    # It interpolates, reproduces linear fields, and is continuous (a tiny move, a tiny change).
    np.testing.assert_allclose(reconstruct(lv, sites[(sites > 2 * unit).all(1)], filter="delaunay"),
                               values[(sites > 2 * unit).all(1)], atol=1e-12)  # fmt: skip
    g = np.array([0.3, -1.2, 0.7])
    layered = np.empty((n, n, n))
    grids = lv.sub_grids()
    layered[0::2] = (sites[: grids[0][2].size] @ g + 2).reshape(grids[0][2].shape)
    layered[1::2] = (sites[grids[0][2].size :] @ g + 2).reshape(grids[1][2].shape)
    np.testing.assert_allclose(reconstruct(LatticeVolume("fcc", layered, unit), inside, filter="delaunay"),
                               inside @ g + 2, atol=1e-12)  # fmt: skip
    moved = reconstruct(lv, inside + 1e-9 * rng.normal(size=inside.shape), filter="delaunay")
    assert np.abs(moved - got).max() < 1e-7
    with pytest.raises(VolumeError, match="built for the FCC lattice"):
        reconstruct(LatticeVolume("bcc", rng.normal(size=(2, 4, 4, 4)), unit), inside[:2], filter="delaunay")
    with pytest.raises(VolumeError, match="at least two FCC layers"):  # one layer: no odd sub-grid to read
        reconstruct(LatticeVolume("fcc", rng.normal(size=(1, 4, 4)), unit), inside[:2], filter="delaunay")
    from latticecad.rendering import OpenCLRayCaster, RenderSettings, TransferFunction, orbit_camera
    from latticecad.rendering.errors import RenderError

    one_layer = LatticeVolume("fcc", rng.normal(size=(1, 4, 4)).astype(np.float32), unit)
    tf = TransferFunction([0, 1], [[1, 1, 1, 0.1], [1, 1, 1, 0.5]])
    cam = orbit_camera(Volume(np.zeros((2, 4, 4), np.float32), (unit, unit, unit)), size=(4, 4))
    with pytest.raises(RenderError, match="at least two FCC layers"):
        OpenCLRayCaster(one_layer).render(tf, cam, RenderSettings(reconstruction="delaunay"))
