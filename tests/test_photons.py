"""Diffuse photon tracing on FCC links (§4.4): tables, the entry link, the kernel against the reference,
closed forms and extremes."""

from __future__ import annotations

import numpy as np
import pytest
from latticecad.rendering import LatticeCADError
from latticecad.rendering._lattice import FCC_LINK_VECTORS
from latticecad.rendering._lighting import DirectionalLight
from latticecad.rendering.renderers._photons import (
    PhotonMedium,
    cuboctahedron_faces,
    fcc_link_weights,
    fcc_phase_table,
    photon_medium,
    schlick_phase,
    trace_diffuse_photons,
    trace_diffuse_photons_reference,
    uniform_draws,
)

LINKS = FCC_LINK_VECTORS / np.linalg.norm(FCC_LINK_VECTORS, axis=1, keepdims=True)


def _opencl_or_skip():
    from latticecad.rendering import opencl_backend
    from latticecad.rendering.errors import OpenCLUnavailableError

    try:
        opencl_backend()
    except OpenCLUnavailableError as exc:
        pytest.skip(f"no OpenCL device: {exc}")


def test_schlick_integrates_to_one_and_leans_the_way_its_eccentricity_says():
    mu = np.linspace(-1, 1, 200001)
    for k in (-0.9, -0.3, 0.0, 0.5, 0.95):
        p = schlick_phase(mu, k)
        assert 2 * np.pi * np.trapezoid(p, mu) == pytest.approx(1.0, rel=1e-4)
    assert schlick_phase(1.0, 0.5) > schlick_phase(-1.0, 0.5)
    assert schlick_phase(1.0, -0.5) < schlick_phase(-1.0, -0.5)
    for bad in (1.0, -1.0, float("nan")):
        with pytest.raises(LatticeCADError, match="eccentricity"):
            schlick_phase(0.0, bad)


def test_the_phase_table_of_the_links_by_cone_integral_and_by_point_samples():
    iso = fcc_phase_table(0.0)
    np.testing.assert_allclose(iso, 1 / 12, atol=1e-3)  # 12 congruent cones
    for k in (-0.7, 0.0, 0.4, 0.9):
        for method in ("integral", "sampled"):
            t = fcc_phase_table(k, method=method)
            assert t.shape == (12, 12) and np.all(t >= 0)
            np.testing.assert_allclose(t.sum(axis=1), 1.0, atol=1e-12)
            # Symmetric under the lattice's symmetry: reversing both links keeps the probability.
            np.testing.assert_allclose(t, t[::-1, ::-1], atol=2e-3)
    forward, backward = fcc_phase_table(0.8), fcc_phase_table(-0.8)
    assert np.all(np.argmax(forward, axis=1) == np.arange(12))  # on along the same link
    assert np.all(np.argmax(backward, axis=1) == 11 - np.arange(12))  # back along the inverse link (11 - j)
    # The integral converges with its quadrature; sampling the cones' axes is a different, cruder table.
    fine, coarse = fcc_phase_table(0.8, samples=1 << 18), fcc_phase_table(0.8, samples=1 << 14)
    assert np.abs(fine - coarse).max() < 2e-3
    assert np.abs(fine - fcc_phase_table(0.8, method="sampled")).max() > 0.02
    with pytest.raises(LatticeCADError, match="method"):
        fcc_phase_table(0.0, method="nearest")


def test_entry_link_weights_are_barycentric_on_the_cuboctahedron():
    normals, offsets, verts = cuboctahedron_faces()
    assert sorted((verts >= 0).sum(axis=1)) == [3] * 8 + [4] * 6
    # Along a link: that link with certainty.
    np.testing.assert_allclose(fcc_link_weights(FCC_LINK_VECTORS), np.eye(12), atol=1e-12)
    # Through a face's centre: its vertices alike.
    for f in range(14):
        on = verts[f][verts[f] >= 0]
        w = fcc_link_weights(FCC_LINK_VECTORS[on].mean(axis=0)[None])[0]
        np.testing.assert_allclose(w[on], 1 / len(on), atol=1e-12)
        assert w.sum() == pytest.approx(1.0) and np.count_nonzero(w) == len(on)
    # Anywhere: a distribution over at most four links whose mean link points into the face hit,
    # and continuous across the edges between faces.
    rng = np.random.default_rng(5)
    d = rng.normal(size=(5000, 3))
    w = fcc_link_weights(d)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(w >= -1e-15) and np.all((w > 0).sum(axis=1) <= 4)
    mean = w @ FCC_LINK_VECTORS
    assert np.all(np.einsum("ij,ij->i", mean, d / np.linalg.norm(d, axis=1, keepdims=True)) > 0.7)
    edge = 0.5 * (FCC_LINK_VECTORS[0] + FCC_LINK_VECTORS[2])  # the midpoint of an edge of the hull
    side = np.cross(edge, FCC_LINK_VECTORS[2] - FCC_LINK_VECTORS[0])
    both = fcc_link_weights(np.array([edge + 1e-7 * side, edge - 1e-7 * side]))
    np.testing.assert_allclose(both[0], both[1], atol=1e-5)
    np.testing.assert_allclose(both[0][[0, 2]], 0.5, atol=1e-5)
    with pytest.raises(LatticeCADError, match="non-zero"):
        fcc_link_weights(np.zeros((1, 3)))


def test_draws_are_uniform_and_fixed_by_their_counter():
    u = uniform_draws(7, np.arange(200000), 3)
    assert 0 <= u.min() and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.003 and abs(u.var() - 1 / 12) < 0.002
    np.testing.assert_array_equal(u, uniform_draws(7, np.arange(200000), 3))
    assert np.mean(u == uniform_draws(8, np.arange(200000), 3)) < 1e-3
    assert np.mean(u == uniform_draws(7, np.arange(200000), 4)) < 1e-3
    assert abs(np.corrcoef(u, uniform_draws(7, np.arange(200000), 4))[0, 1]) < 0.01


def _random_medium(seed=0, shape=(16, 18, 20), unit=0.8):
    rng = np.random.default_rng(seed)
    return PhotonMedium(rng.uniform(0, 0.1, shape), rng.uniform(0, 0.4, shape), unit)


@pytest.mark.parametrize("direction", [(0.3, -0.2, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)])
def test_the_kernel_takes_the_references_paths(direction):
    _opencl_or_skip()
    med = _random_medium()
    light = DirectionalLight(direction)
    ref = trace_diffuse_photons_reference(med, light, 60000, eccentricity=0.5, seed=3)
    fast = trace_diffuse_photons(med, light, 60000, eccentricity=0.5, seed=3, backend="opencl")
    assert fast.backend == "opencl" and ref.backend == "reference"
    # The same draws: only a comparison within float32 rounding of its threshold may differ.
    differ = np.count_nonzero(ref.counts != fast.counts)
    assert differ <= 1e-3 * ref.counts.size
    assert abs(int(ref.counts.sum()) - int(fast.counts.sum())) <= 1e-4 * ref.counts.sum()
    for name in ("entered", "absorbed", "escaped", "scattered"):
        assert abs(getattr(ref, name) - getattr(fast, name)) <= max(2, 1e-4 * getattr(ref, name)), name
    for r in (ref, fast):
        assert r.entered == r.absorbed + r.escaped + r.stopped
        assert r.steps == int(r.counts.sum())
    assert fast.power_per_photon == pytest.approx(ref.power_per_photon)


def test_the_same_seed_gives_the_same_bytes_and_launches_do_not_matter(monkeypatch):
    _opencl_or_skip()
    from latticecad.rendering.renderers import _photons

    med = _random_medium(1)
    light = DirectionalLight((0.2, 0.4, -1.0))
    a = trace_diffuse_photons(med, light, 30000, seed=11, backend="opencl")
    b = trace_diffuse_photons(med, light, 30000, seed=11, backend="opencl")
    assert a.counts.tobytes() == b.counts.tobytes()
    monkeypatch.setattr(_photons, "PHOTONS_PER_LAUNCH", 7000)  # five launches of one photon range
    c = trace_diffuse_photons(med, light, 30000, seed=11, backend="opencl")
    assert a.counts.tobytes() == c.counts.tobytes() and a.scattered == c.scattered
    assert trace_diffuse_photons(med, light, 30000, seed=12, backend="opencl").counts.tobytes() != a.counts.tobytes()


@pytest.mark.parametrize("backend", ["reference", "opencl"])
def test_an_absorbing_medium_passes_photons_on_with_the_exact_survival_per_link(backend):
    if backend == "opencl":
        _opencl_or_skip()
    sigma_a, unit, n = 0.05, 0.5, 40000
    med = PhotonMedium(np.full((6, 5, 60), sigma_a), np.zeros((6, 5, 60)), unit)
    r = trace_diffuse_photons(med, DirectionalLight((1.0, 0.0, 0.0)), n, seed=2, backend=backend)  # along link 0
    assert r.scattered == 0 and r.stopped == 0
    along = r.counts[..., 0].sum(axis=(0, 1)).astype(np.float64)  # photons reaching each column of sites
    assert r.counts.sum() == along.sum()  # no photon leaves link 0
    survive = np.exp(-sigma_a * unit)
    expected = along[0] * survive ** np.arange(60)
    sd = np.sqrt(along[0] * survive ** np.arange(60) * (1 - survive ** np.arange(60))) + 1
    assert np.all(np.abs(along - expected) < 5 * sd)
    assert r.absorbed + r.escaped == r.entered


def test_light_between_links_enters_on_the_face_it_points_through():
    med = PhotonMedium(np.full((8, 8, 8), 0.002), np.zeros((8, 8, 8)), 1.0)  # a faint absorber: nothing turns
    r = trace_diffuse_photons_reference(med, DirectionalLight((0.0, 0.0, 1.0)), 40000, seed=4)
    # Straight up: the square face of links 2-5 (vz with both signs of x and y), a quarter each. Their
    # first flight runs straight up the exact ray, counted with the entry link at every site it passes,
    # and every one passes the whole height.
    share = r.counts.sum(axis=(0, 1, 2)) / r.counts.sum()
    np.testing.assert_allclose(share[[2, 3, 4, 5]], 0.25, atol=0.01)
    assert share[[0, 1, 6, 7, 8, 9, 10, 11]].sum() == 0
    assert r.scattered == 0 and r.absorbed + r.escaped == r.entered and r.absorbed < 0.05 * r.entered


@pytest.mark.parametrize("backend", ["reference", "opencl"])
def test_extremes_no_medium_opaque_medium_endless_scattering_one_site_no_photons(backend):
    if backend == "opencl":
        _opencl_or_skip()
    light = DirectionalLight((0.3, 0.5, 0.8))
    empty = PhotonMedium(np.zeros((5, 6, 7)), np.zeros((5, 6, 7)), 1.0)
    r = trace_diffuse_photons(empty, light, 5000, seed=1, backend=backend)
    assert r.entered == 0 and r.counts.sum() == 0  # no medium to enter: every photon passes through
    opaque = PhotonMedium(np.full((5, 6, 7), 1e6), np.zeros((5, 6, 7)), 1.0)
    r = trace_diffuse_photons(opaque, light, 5000, seed=1, backend=backend)
    assert r.absorbed == r.entered and r.counts.sum() == r.entered  # each counted once, where it entered
    milk = PhotonMedium(np.zeros((30, 30, 30)), np.full((30, 30, 30), 1e6), 1.0)  # scatters at every site, never absorbs
    r = trace_diffuse_photons(milk, light, 2000, seed=1, max_steps=10, backend=backend)
    assert r.absorbed == 0 and r.entered == r.escaped + r.stopped and r.stopped > 0
    assert r.scattered == r.steps  # every visit scattered
    one = PhotonMedium(np.full((1, 1, 1), 0.1), np.full((1, 1, 1), 0.1), 2.0)
    r = trace_diffuse_photons(one, light, 3000, seed=1, backend=backend)
    assert r.entered > 0 and r.counts.sum() == r.entered and r.escaped + r.absorbed == r.entered
    none = trace_diffuse_photons(empty, light, 0, backend=backend)
    assert none.counts.sum() == 0 and none.entered == 0


def test_bad_media_and_options_are_refused_by_name():
    with pytest.raises(LatticeCADError, match="sigma_a_per_mm must be finite"):
        PhotonMedium(np.full((2, 2, 2), np.nan), np.zeros((2, 2, 2)), 1.0)
    with pytest.raises(LatticeCADError, match="sigma_s_per_mm must be finite and >= 0"):
        PhotonMedium(np.zeros((2, 2, 2)), np.full((2, 2, 2), -1.0), 1.0)
    with pytest.raises(LatticeCADError, match="one 3-D"):
        PhotonMedium(np.zeros((2, 2, 2)), np.zeros((2, 2, 3)), 1.0)
    with pytest.raises(LatticeCADError, match="unit_mm"):
        PhotonMedium(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), 0.0)
    med = PhotonMedium(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), 1.0)
    with pytest.raises(LatticeCADError, match="n_photons"):
        trace_diffuse_photons_reference(med, DirectionalLight((0, 0, 1)), -1)
    with pytest.raises(LatticeCADError, match="max_steps"):
        trace_diffuse_photons_reference(med, DirectionalLight((0, 0, 1)), 10, max_steps=0)
    with pytest.raises(LatticeCADError, match="eccentricity"):
        trace_diffuse_photons_reference(med, DirectionalLight((0, 0, 1)), 10, eccentricity=1.0)
    with pytest.raises(LatticeCADError, match="method"):
        trace_diffuse_photons_reference(med, DirectionalLight((0, 0, 1)), 10, phase="exact")


def test_a_ct_resampled_to_fcc_becomes_a_medium_and_a_cc_lattice_is_refused():
    from latticecad.rendering import Volume, resample_volume

    data = np.zeros((12, 12, 12), dtype=np.float32)
    data[3:9, 3:9, 3:9] = 1.0
    vol = Volume(data, (1.0, 1.0, 1.0))
    lv = resample_volume(vol, "fcc")
    assert lv.data.min() < 0  # the windowed sinc rings below zero beside the cube's faces
    med = photon_medium(lv, absorption_per_mm=0.1, scattering_per_mm=0.5)
    assert med.shape == lv.data.shape and med.unit_mm == lv.unit_mm
    np.testing.assert_allclose(med.sigma_s_per_mm, 0.5 * np.clip(lv.data, 0, None), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(med.sigma_a_per_mm, 0.1 * np.clip(lv.data, 0, None), rtol=1e-6, atol=1e-7)
    nan = type(lv)("fcc", np.where(lv.data > 0.5, np.nan, lv.data), lv.unit_mm)
    with pytest.raises(LatticeCADError, match="NaN"):
        photon_medium(nan, absorption_per_mm=0.1, scattering_per_mm=0.5)
    with pytest.raises(LatticeCADError, match="FCC"):
        photon_medium(resample_volume(vol, "bcc"), absorption_per_mm=0.1, scattering_per_mm=0.5)


# --------------------------------------------------------------------------
# pass 2: the radiance estimate (eq. 4.14) and the image
# --------------------------------------------------------------------------
def test_the_fluence_stencil_is_the_gaussian_over_the_sites_within_two_links():
    from latticecad.rendering._lattice import fcc_site_position
    from latticecad.rendering.renderers._photons import gaussian_stencil

    for parity in (0, 1):
        offsets, weights = gaussian_stencil(parity)
        assert len(offsets) == 55  # 1 + 12 + 6 + 24 + 12: the shells at 1, sqrt 2, sqrt 3 and 2 links
        centre = np.array([4, 4, 4 + parity])
        r = np.linalg.norm(fcc_site_position(centre + offsets) - fcc_site_position(centre), axis=1)
        np.testing.assert_allclose(weights, np.exp(-2 * r**2), rtol=1e-12)
        assert r.max() <= 2 + 1e-9 and sorted(np.round(r**2, 6))[:13] == [0] + [1] * 12


def _slab_photons(n=300000, sigma_a=0.02, sigma_s=0.0005, shape=(12, 12, 40), unit=1.0, backend="auto"):
    med = PhotonMedium(np.full(shape, sigma_a), np.full(shape, sigma_s), unit)
    return trace_diffuse_photons(med, DirectionalLight((1.0, 0.0, 0.0)), n, seed=0, backend=backend)


def test_a_thin_slab_lit_along_a_link_scatters_what_the_closed_form_says():
    """Light along link 0 through a thin, homogeneous, isotropic medium, seen from above: a pixel over
    x sees sigma_s / (4 pi) E exp(-sigma_t x) (1 - exp(-sigma_t Z)) / sigma_t (single scattering; the
    multiple scattering is under 1 % at this albedo)."""
    from latticecad.rendering import Camera
    from latticecad.rendering.renderers._photons import render_diffuse_photons

    sa, ss, shape = 0.02, 0.0005, (12, 12, 40)
    photons = _slab_photons(sigma_a=sa, sigma_s=ss, shape=shape)
    cam = Camera((20, 5.5, 50), (20, 5.5, 0), up_lps=(0, 1, 0), width=40, height=10, projection="orthographic",
                 ortho_height_mm=10)
    image = render_diffuse_photons(photons, cam, step_links=0.25).radiance
    st = sa + ss
    x = np.arange(40) + 0.5  # pixel centres along x (mm): the view spans the box's 40 mm
    thickness = shape[0] * np.sqrt(0.5)  # the medium's box: the layers and half a layer each side
    expected = ss / (4 * np.pi) * np.exp(-st * x) * (1 - np.exp(-st * thickness)) / st
    ratio = image[5, 2:-2] / expected[2:-2]  # the two columns at each end see the Gaussian's one-sided edge
    assert np.all(np.abs(ratio - 1) < 0.03), ratio


def test_the_image_kernel_takes_the_references_samples():
    _opencl_or_skip()
    from latticecad.rendering import Camera
    from latticecad.rendering.renderers._photons import (fluence_estimate_reference, render_diffuse_photons,
                                                         render_diffuse_photons_reference)

    rng = np.random.default_rng(0)
    rotated = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
    med = PhotonMedium(rng.uniform(0, 0.1, (16, 18, 20)), rng.uniform(0, 0.4, (16, 18, 20)), 0.8,
                       origin_lps_mm=(3, -2, 5), direction=rotated)
    photons = trace_diffuse_photons(med, DirectionalLight((0.3, -0.2, 1)), 50000, eccentricity=0.6, seed=1)
    phi = fluence_estimate_reference(photons)
    assert phi.shape == (16, 18, 20, 12) and np.all(phi >= 0) and phi.sum() > 0
    for cam in (Camera((30, -40, 30), (0, 5, 10), width=40, height=30),
                Camera((30, -40, 30), (0, 5, 10), width=33, height=20, projection="orthographic", ortho_height_mm=25)):
        ref = render_diffuse_photons_reference(photons, cam, step_links=0.7, background=0.01)
        fast = render_diffuse_photons(photons, cam, step_links=0.7, background=0.01, backend="opencl")
        assert fast.radiance.shape == (cam.height, cam.width) and fast.backend == "opencl"
        np.testing.assert_allclose(fast.radiance, ref, rtol=1e-4, atol=1e-5 * ref.max())
        assert (ref > 0.0101).mean() > 0.2 and ref.min() == pytest.approx(0.01)  # the medium, and background beside it


@pytest.mark.parametrize("backend", ["reference", "opencl"])
def test_image_extremes_empty_opaque_tiny_and_huge_steps(backend):
    if backend == "opencl":
        _opencl_or_skip()
    from latticecad.rendering import Camera
    from latticecad.rendering.renderers._photons import render_diffuse_photons

    cam = Camera((10, -30, 4), (10, 5, 4), width=24, height=16)
    light = DirectionalLight((0.0, 1.0, -0.3))
    empty = trace_diffuse_photons(PhotonMedium(np.zeros((6, 8, 20)), np.zeros((6, 8, 20)), 1.0), light, 2000,
                                  backend=backend)  # fmt: skip
    img = render_diffuse_photons(empty, cam, background=0.25, backend=backend).radiance
    np.testing.assert_allclose(img, 0.25, rtol=1e-6)  # nothing scatters, nothing absorbs
    black = trace_diffuse_photons(PhotonMedium(np.full((6, 8, 20), 50.0), np.zeros((6, 8, 20)), 1.0), light, 2000,
                                  backend=backend)  # fmt: skip
    img = render_diffuse_photons(black, cam, background=0.25, backend=backend).radiance
    inside = img < 0.2
    assert inside.mean() > 0.15 and np.all(img[inside] < 1e-3 * 0.25 + 1e-9)  # no scattering: a black wall
    med = PhotonMedium(np.full((6, 8, 20), 0.05), np.full((6, 8, 20), 0.3), 1.0)
    photons = trace_diffuse_photons(med, light, 20000, seed=2, backend=backend)
    fine = render_diffuse_photons(photons, cam, step_links=0.05, min_transmittance=0.0, backend=backend).radiance
    base = render_diffuse_photons(photons, cam, step_links=0.5, min_transmittance=0.0, backend=backend).radiance
    coarse = render_diffuse_photons(photons, cam, step_links=16, min_transmittance=0.0, backend=backend).radiance
    assert np.all(np.isfinite(coarse)) and np.all(coarse >= 0)
    assert np.abs(base - fine).max() < 0.05 * fine.max()  # converging with the step
    assert np.abs(coarse - fine).max() < 0.5 * fine.max()
    with pytest.raises(LatticeCADError, match="step_links"):
        render_diffuse_photons(photons, cam, step_links=0.0, backend=backend)
    with pytest.raises(LatticeCADError, match="min_transmittance"):
        render_diffuse_photons(photons, cam, min_transmittance=1.0, backend=backend)
    flat = trace_diffuse_photons(PhotonMedium(np.zeros((1, 4, 4)), np.zeros((1, 4, 4)), 1.0), light, 10)
    with pytest.raises(LatticeCADError, match="two of them"):
        render_diffuse_photons(flat, cam, backend=backend)


def test_the_command_line_renders_a_volume_by_photons(tmp_path, capsys):
    _opencl_or_skip()
    import nibabel as nib
    from latticecad.pipeline.cli import main

    data = np.zeros((20, 24, 28), dtype=np.int16)
    data[5:15, 6:18, 7:21] = 1200  # a block of "bone" for the ct-bone preset
    path = tmp_path / "block.nii.gz"
    nib.save(nib.Nifti1Image(data.transpose(2, 1, 0), np.diag([1.0, 1.0, 1.0, 1.0])), path)
    out = tmp_path / "block.png"
    argv = ["render", str(path), "--renderer", "photons", "--photons", "20000", "--size", "40", "32",
            "--albedo", "0.8", "--eccentricity", "0.3", "--light-azimuth", "40", "--light-elevation", "30"]  # fmt: skip
    assert main(argv + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "photons (diffuse): FCC" in text and "traced 20000 photons" in text and "render: " in text
    import imageio.v3 as iio

    image = iio.imread(out)
    assert image.shape == (32, 40, 3) and image.max() > 100 and image.min() == 0
    again = tmp_path / "again.png"
    assert main(argv + ["--out", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()  # the same seed, the same image
    assert main(argv + ["--seed", "5", "--out", str(tmp_path / "other.png")]) == 0
    assert (tmp_path / "other.png").read_bytes() != out.read_bytes()
    lamp = ["render", str(path), "--renderer", "photons", "--photons", "20000", "--size", "40", "32",
            "--light-position", "60", "-40", "50", "--out", str(tmp_path / "lamp.png")]  # fmt: skip
    assert main(lamp) == 0 and iio.imread(tmp_path / "lamp.png").max() > 100
    capsys.readouterr()
    specular = tmp_path / "specular.png"
    assert main(argv + ["--specular", "--out", str(specular)]) == 0
    text = capsys.readouterr().out
    assert "photons (specular): FCC" in text and "O-buffer" in text and "6 bytes each" in text
    assert "radiance estimate" in text and iio.imread(specular).max() > 100
    assert main(argv + ["--specular", "--out", str(tmp_path / "specular2.png")]) == 0
    assert (tmp_path / "specular2.png").read_bytes() == specular.read_bytes()
    capsys.readouterr()
    coloured = tmp_path / "rgb.png"
    assert main(argv + ["--rgb", "--out", str(coloured)]) == 0
    text = capsys.readouterr().out
    assert "red, green and blue" in text
    rgb_image = iio.imread(coloured)
    assert rgb_image.shape == (32, 40, 3) and rgb_image.max() > 100
    capsys.readouterr()
    assert main(["render", str(path), "--specular", "--out", str(tmp_path / "y.png")]) == 1
    assert "--specular is for --renderer photons" in capsys.readouterr().err
    assert main(["render", str(path), "--renderer", "photons", "--shade", "--out", str(tmp_path / "x.png")]) == 1
    assert "not for --renderer photons" in capsys.readouterr().err
    assert main(["render", str(path), "--albedo", "0.5", "--out", str(tmp_path / "y.png")]) == 1
    assert "is for --renderer photons" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()


def test_a_point_light_far_away_lights_as_a_directional_one_of_irradiance_one_over_d_squared():
    from latticecad.rendering._lighting import PointLight

    med = _random_medium(4, shape=(10, 12, 14))
    lo, hi = med.box_mm()
    centre = (lo + hi) / 2
    direction = np.array([0.3, -0.4, 0.8]) / np.linalg.norm([0.3, -0.4, 0.8])
    distance = 4000.0
    far = trace_diffuse_photons_reference(med, PointLight(tuple(centre - distance * direction)), 40000, seed=6)
    sun = trace_diffuse_photons_reference(med, DirectionalLight(tuple(direction)), 40000, seed=6)
    # Power into the medium: the point light's intensity 1 at this distance is an irradiance of 1 / d^2.
    point_power = far.counts.sum() * far.power_per_photon * distance**2
    sun_power = sun.counts.sum() * sun.power_per_photon
    assert point_power == pytest.approx(sun_power, rel=0.03)
    # A light inside the box's sphere sends photons every way: all of them meet a medium that fills the box.
    inside = trace_diffuse_photons_reference(med, PointLight(tuple(centre)), 5000, seed=6)
    assert inside.entered == inside.emitted and inside.power_per_photon == pytest.approx(4 * np.pi / 5000)
    # Every photon enters within a link of the light (its first sample, a quarter link out, and the site
    # nearest to that), along each link alike (12 cones of one solid angle).
    from latticecad.rendering._lattice import fcc_site_position

    k, j, i = np.indices(med.shape).reshape(3, -1)
    near = np.linalg.norm(fcc_site_position(np.stack([i, j, k], 1)) * med.unit_mm - centre, axis=1) <= med.unit_mm
    assert inside.counts.reshape(-1, 12)[near].sum() >= inside.entered
    share = inside.counts.reshape(-1, 12)[near].sum(axis=0).astype(np.float64)
    assert np.all(np.abs(share / share.mean() - 1) < 0.25)


@pytest.mark.parametrize("where", ["outside", "inside"])
def test_the_kernel_takes_the_references_paths_from_a_point_light(where):
    _opencl_or_skip()
    from latticecad.rendering._lighting import PointLight

    med = _random_medium(5)
    lo, hi = med.box_mm()
    position = (lo + hi) / 2 + (np.array([30.0, -25.0, 40.0]) if where == "outside" else np.array([1.0, -0.5, 0.7]))
    light = PointLight(tuple(position))
    ref = trace_diffuse_photons_reference(med, light, 40000, eccentricity=-0.4, seed=8)
    fast = trace_diffuse_photons(med, light, 40000, eccentricity=-0.4, seed=8, backend="opencl")
    assert np.count_nonzero(ref.counts != fast.counts) <= 2e-3 * ref.counts.size
    assert abs(int(ref.counts.sum()) - int(fast.counts.sum())) <= 1e-3 * ref.counts.sum()
    assert abs(ref.entered - fast.entered) <= 2 and fast.power_per_photon == pytest.approx(ref.power_per_photon)


def test_a_small_area_light_far_away_lights_as_a_point_light_of_its_area():
    from latticecad.rendering._lighting import AreaLight, PointLight

    med = _random_medium(7, shape=(10, 12, 14))
    lo, hi = med.box_mm()
    centre = (lo + hi) / 2
    above = centre + np.array([0.0, 0.0, 60.0])
    side = 2.0  # mm: a 4 mm^2 lamp facing down at the medium, 60 mm away
    lamp = AreaLight(tuple(above + [-side / 2, -side / 2, 0.0]), (0.0, side, 0.0), (side, 0.0, 0.0))  # normal -z
    assert lamp.area_mm2 == pytest.approx(4.0)
    area = trace_diffuse_photons_reference(med, lamp, 400000, seed=3)
    point = trace_diffuse_photons_reference(med, PointLight(tuple(above)), 40000, seed=3)
    # A Lambertian lamp of radiance 1 seen along its normal has the intensity of its area.
    area_power = area.counts.sum() * area.power_per_photon
    point_power = point.counts.sum() * point.power_per_photon * lamp.area_mm2
    assert area_power == pytest.approx(point_power, rel=0.04)  # the medium spans +-7 degrees: cos > 0.99
    assert area.power_per_photon == pytest.approx(np.pi * 4.0 / 400000)
    # Facing away, it lights nothing.
    away = AreaLight(tuple(above + [-side / 2, -side / 2, 0.0]), (side, 0.0, 0.0), (0.0, side, 0.0))  # normal +z
    assert trace_diffuse_photons_reference(med, away, 2000, seed=3).entered == 0
    with pytest.raises(LatticeCADError, match="span a rectangle"):
        AreaLight((0, 0, 0), (1, 0, 0), (2, 0, 0))
    _opencl_or_skip()
    fast = trace_diffuse_photons(med, lamp, 400000, seed=3, backend="opencl")
    assert abs(int(area.counts.sum()) - int(fast.counts.sum())) <= 1e-3 * area.counts.sum() + 5
    assert np.count_nonzero(area.counts != fast.counts) <= 2e-3 * area.counts.size


@pytest.mark.parametrize("kind, unit", [("fcc", 0.7), ("cc", 0.6)])
def test_a_mesh_voxelised_by_the_box_filter_holds_the_solid_and_its_filter_moment(kind, unit):
    """Eq. 4.16 on a sphere of radius R: density 1 inside, 0 outside, the ramp across 2 W; its mass is
    the solid's volume plus the ramp's first moment on the curved surface, 4 pi R W^2 / 3 (exactly)."""
    import trimesh
    from latticecad.rendering._lattice_volume import VOXELIZE_WIDTH, voxelize_mesh

    sphere = trimesh.creation.icosphere(4, 10.0)
    lv = voxelize_mesh(sphere.vertices + 5.0, sphere.faces, kind, unit)
    site_volume = unit**3 / np.sqrt(2) if kind == "fcc" else unit**3
    w_mm = VOXELIZE_WIDTH[kind] * unit
    radius = np.cbrt(3 * sphere.volume / (4 * np.pi))
    assert lv.data.sum() * site_volume == pytest.approx(sphere.volume + 4 * np.pi * radius * w_mm**2 / 3, rel=5e-3)
    assert lv.data.max() == 1.0 and lv.data.min() == 0.0
    np.testing.assert_allclose(lv.origin_lps_mm, sphere.vertices.min(axis=0) + 5.0 - (VOXELIZE_WIDTH[kind] + 1) * unit)
    # Degenerate triangles carry no surface; they change nothing.
    faces = np.vstack([sphere.faces, [[0, 0, 1], [2, 2, 2]]])
    np.testing.assert_allclose(voxelize_mesh(sphere.vertices + 5.0, faces, kind, unit).data, lv.data, atol=1e-9)
    if kind == "fcc":  # a medium photons can be traced in
        med = photon_medium(lv, absorption_per_mm=0.1, scattering_per_mm=0.5)
        r = trace_diffuse_photons_reference(med, DirectionalLight((0, 0, -1)), 2000, seed=0)
        assert r.entered > 0.5 * r.emitted


def test_bad_meshes_are_refused_by_name():
    from latticecad.rendering._lattice_volume import voxelize_mesh

    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    for vertices, faces, kind, match in ((tri, np.zeros((0, 3), int), "fcc", "m >= 1"),
                                         (tri, [[0, 1, 5]], "fcc", "has 3"),
                                         (np.full((3, 3), np.nan), [[0, 1, 2]], "fcc", "finite"),
                                         (tri, [[0, 0, 1]], "fcc", "degenerate"),
                                         (tri, [[0, 1, 2]], "bcc", "CC or FCC")):  # fmt: skip
        with pytest.raises(LatticeCADError, match=match):
            voxelize_mesh(vertices, faces, kind, 1.0)
