"""Specular photon tracing (§4.5): the O-buffer's encodings, the continuous phase sampling, the kernel
against the reference, closed forms, the exact directions, and extremes."""

from __future__ import annotations

import numpy as np
import pytest
from latticecad.rendering import Camera, LatticeCADError
from latticecad.rendering._lattice import fcc_site_position
from latticecad.rendering._lighting import DirectionalLight
from latticecad.rendering.renderers import _specular_photons as sp
from latticecad.rendering.renderers._photons import PhotonMedium, render_diffuse_photons, schlick_phase, trace_diffuse_photons


def _opencl_or_skip():
    from latticecad.rendering import opencl_backend
    from latticecad.rendering.errors import OpenCLUnavailableError

    try:
        opencl_backend()
    except OpenCLUnavailableError as exc:
        pytest.skip(f"no OpenCL device: {exc}")


def _cloud(shape=(24, 24, 24), sigma_a=0.05, sigma_s=0.4):
    """A Gaussian puff of medium (6 links across) in a small FCC lattice, links 1 mm."""
    k, j, i = np.indices(shape)
    pos = fcc_site_position(np.stack([i, j, k], axis=-1))
    rho = np.exp(-np.sum((pos - pos.reshape(-1, 3).mean(axis=0)) ** 2, axis=-1) / (2 * 6.0**2))
    return PhotonMedium(sigma_a * rho, sigma_s * rho, 1.0)


LIGHT = DirectionalLight((0.3, 0.4, -0.85))


def test_an_o_buffer_photon_is_six_bytes_and_its_codes_round_trip():
    assert sp.O_BUFFER_DTYPE.itemsize == 6
    rng = np.random.default_rng(1)
    reach = np.sqrt(2) / 2
    offsets = rng.uniform(-reach, reach, (20000, 3))
    codes = sp.encode_offsets(offsets)
    assert codes.dtype == np.uint8
    assert np.abs(sp.decode_offsets(codes) - offsets).max() <= reach / 255 + 1e-12  # half a level of 2 reach / 255
    assert np.array_equal(sp.encode_offsets(np.array([[-reach, 0.0, reach]])), [[0, 128, 255]])
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.vstack([d, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [1, -1e-9, 0]]])  # the poles, and the azimuth's wrap
    back = sp.decode_directions(sp.encode_directions(d))
    angle = np.degrees(np.arccos(np.clip(np.sum(back * d, axis=1), -1, 1)))
    assert angle.max() < 0.8  # half a step of 8 bits of polar angle (0.71 degrees) and of azimuth (1.41 degrees)
    assert np.allclose(np.linalg.norm(back, axis=1), 1.0)
    # The estimate's kernel is normalised over its ball: exp(-2 r^2) integrated numerically.
    r = np.linspace(0, sp.GATHER_RADIUS_LINKS, 200001)
    assert sp.gather_normalisation() == pytest.approx(np.trapezoid(4 * np.pi * r**2 * np.exp(-2 * r**2), r), rel=1e-8)


@pytest.mark.parametrize("k", [-0.6, 0.0, 0.8])
def test_the_phase_is_sampled_continuously_by_its_inverse_cdf(k):
    xi = (np.arange(400000) + 0.5) / 400000
    c = sp.schlick_cosine(xi, k)
    hist, edges = np.histogram(c, bins=40, range=(-1, 1), density=True)
    mid = 0.5 * (edges[1:] + edges[:-1])
    expected = 2 * np.pi * schlick_phase(mid, k)  # the density of cos over [-1, 1]
    np.testing.assert_allclose(hist, expected, rtol=0.03)
    assert c.min() >= -1 and c.max() <= 1


def test_the_kernel_stores_the_references_photons_and_the_same_seed_the_same_bytes():
    _opencl_or_skip()
    med = _cloud()
    ref = sp.trace_specular_photons_reference(med, LIGHT, 20000, eccentricity=0.4, seed=3)
    ker = sp.trace_specular_photons(med, LIGHT, 20000, eccentricity=0.4, seed=3, backend="opencl")
    for name in ("entered", "absorbed", "escaped", "stopped", "scattered", "steps"):
        assert getattr(ker, name) == pytest.approx(getattr(ref, name), rel=2e-3, abs=2), name
    per_site_ref, per_site_ker = np.diff(ref.starts.astype(int)), np.diff(ker.starts.astype(int))
    assert np.count_nonzero(per_site_ref != per_site_ker) <= 0.005 * per_site_ref.size
    if len(ref.records) == len(ker.records):  # the same photons: their codes within float32's rounding
        differ = (ref.records["offset"] != ker.records["offset"]).any(axis=1)
        assert np.count_nonzero(differ) <= 0.005 * len(ref.records)
        assert np.abs(ref.records["offset"].astype(int) - ker.records["offset"]).max() <= 1
    again = sp.trace_specular_photons(med, LIGHT, 20000, eccentricity=0.4, seed=3, backend="opencl")
    assert np.array_equal(again.starts, ker.starts) and again.records.tobytes() == ker.records.tobytes()
    other = sp.trace_specular_photons(med, LIGHT, 20000, eccentricity=0.4, seed=4, backend="opencl")
    assert other.records.tobytes() != ker.records.tobytes()
    assert ker.nbytes == 6 * len(ker.records) + 4 * (np.prod(med.shape) + 1)  # measured: the O-buffer's bytes


def _slab(sigma_a, sigma_s, shape=(12, 12, 40)):
    return PhotonMedium(np.full(shape, sigma_a), np.full(shape, sigma_s), 1.0)


def _depth_rate(photons) -> float:
    """The decay rate (1/link) of the stored photons' density with depth along x, from the interior
    rows and layers (away from the jagged faces of the sites' cells): a weighted fit of log counts."""
    x = photons.positions_links()
    interior = (x[:, 1] > 2) & (x[:, 1] < 9) & (x[:, 2] > 1.5) & (x[:, 2] < 6)
    counts, edges = np.histogram(x[interior, 0], bins=18, range=(2.0, 38.0))
    mid = 0.5 * (edges[1:] + edges[:-1])
    slope, _ = np.polyfit(mid, np.log(counts), 1, w=np.sqrt(counts))
    return -slope


def test_light_decays_into_a_slab_at_its_extinction_at_any_step():
    """Light along x into sigma_a 0.02, sigma_s 0.002 (1/link): the stored photons' density falls as
    exp(-sigma_t x) (single scattering dominates). The events' distances are exact within a step, so the
    step (0.05 to 16 links) does not change the rate inside; at the medium's faces a step reads the medium
    at its start for its whole length (16-link steps overshoot the far face by 8 links on average)."""
    _opencl_or_skip()
    med = _slab(0.02, 0.002)
    light = DirectionalLight((1.0, 0.0, 0.0))
    rates = {}
    for step in (0.05, 1.0, 16.0):
        photons = sp.trace_specular_photons(med, light, 600000, step_links=step, seed=1)
        rates[step] = _depth_rate(photons)
        assert rates[step] == pytest.approx(0.022, rel=0.1), step
        assert photons.absorbed + photons.escaped == photons.entered
    assert max(rates.values()) - min(rates.values()) < 0.003
    small = sp.trace_specular_photons_reference(med, light, 20000, seed=1)
    assert small.absorbed == sp.trace_specular_photons(med, light, 20000, seed=1, backend="opencl").absorbed


def test_a_pure_absorber_stores_nothing():
    photons = sp.trace_specular_photons_reference(_slab(0.02, 0.0), DirectionalLight((1.0, 0.0, 0.0)), 5000, seed=1)
    assert len(photons.records) == 0 and photons.scattered == 0 and photons.absorbed > 0.4 * photons.entered


def test_a_thin_scatterer_stores_its_single_scattering_along_the_exact_direction():
    """sigma_s 0.001 over 40 links: 1 - exp(-0.04) of the photons scatter once (twice: 0.08 %); each is
    stored with the light's own direction, which 12 links could not hold."""
    _opencl_or_skip()
    photons = sp.trace_specular_photons(_slab(0.0, 0.001), DirectionalLight((1.0, 0.0, 0.0)), 200000, seed=2)
    expected = 1 - np.exp(-0.001 * 40)
    assert photons.scattered / photons.entered == pytest.approx(expected, rel=0.04)
    angle = np.degrees(np.arccos(np.clip(photons.directions() @ np.array([1.0, 0.0, 0.0]), -1, 1)))
    assert np.mean(angle < 1.0) > 0.95  # the first scattering's incoming direction: the light's, to its code
    # Every photon lies in its own site's Voronoi cell (within a level of the offsets' code).
    positions = photons.positions_links()
    sites = photons.sites()
    nk, nj, ni = photons.medium.shape
    k, rest = np.divmod(sites, nj * ni)
    j, i = np.divmod(rest, ni)
    home = fcc_site_position(np.stack([i, j, k], axis=1))
    assert np.linalg.norm(positions - home, axis=1).max() <= np.sqrt(2) / 2 * (1 + 2 / 255) + 1e-9


def test_a_thin_slab_seen_from_above_shows_the_single_scattering_closed_form():
    """As the diffuse test of the same name: a pixel over x sees sigma_s / (4 pi) E exp(-sigma_t x)
    (1 - exp(-sigma_t Z)) / sigma_t. The specular estimate is noisier (stored events, not every
    site passed): the ratio is checked along the row's middle, on average and pixel by pixel."""
    _opencl_or_skip()
    sa, ss, shape = 0.02, 0.002, (12, 12, 40)
    photons = sp.trace_specular_photons(_slab(sa, ss, shape), DirectionalLight((1.0, 0.0, 0.0)), 1_000_000, seed=0)
    cam = Camera((20, 5.5, 50), (20, 5.5, 0), up_lps=(0, 1, 0), width=40, height=10, projection="orthographic",
                 ortho_height_mm=10)  # fmt: skip
    image = sp.render_specular_photons(photons, cam, step_links=0.25).radiance
    st = sa + ss
    x = np.arange(40) + 0.5
    thickness = shape[0] * np.sqrt(0.5)
    expected = ss / (4 * np.pi) * np.exp(-st * x) * (1 - np.exp(-st * thickness)) / st
    ratio = image[4:6, 3:-3].mean(axis=0) / expected[3:-3]  # the ends see the kernel's one-sided edge
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.05)
    assert np.all(np.abs(ratio - 1) < 0.2)


def test_specular_and_diffuse_photons_estimate_the_same_isotropic_light():
    """Two estimators of one transport: their images' means agree within 5 % (their difference is the
    diffuse tracer's ray effect and the two estimates' blur)."""
    _opencl_or_skip()
    med = _cloud()
    cam = Camera((10, 60, 9), (10, 10, 9), up_lps=(0, 0, 1), width=48, height=48)
    specular = sp.render_specular_photons(sp.trace_specular_photons(med, LIGHT, 400000, seed=4), cam).radiance
    diffuse = render_diffuse_photons(trace_diffuse_photons(med, LIGHT, 400000, seed=4), cam).radiance
    assert specular.mean() == pytest.approx(diffuse.mean(), rel=0.05)


def test_the_image_kernels_match_the_reference():
    _opencl_or_skip()
    med = _cloud()
    photons = sp.trace_specular_photons(med, LIGHT, 20000, eccentricity=0.6, seed=3)
    for cam in (Camera((10, 60, 9), (10, 10, 9), up_lps=(0, 0, 1), width=40, height=32),
                Camera((10, 60, 9), (10, 10, 9), up_lps=(0, 0, 1), width=40, height=32, projection="orthographic",
                       ortho_height_mm=24)):  # fmt: skip
        fast = sp.render_specular_photons(photons, cam, backend="opencl").radiance
        slow = sp.render_specular_photons_reference(photons, cam)
        assert slow.max() > 0
        np.testing.assert_allclose(fast, slow, atol=1e-5 * slow.max(), rtol=1e-4)
    # Forward scattering seen against the light is brighter than seen with it (the phase reaches the eye).
    towards = Camera((10, 10, -40), (10, 10, 9), up_lps=(0, 1, 0), width=24, height=24)  # the light comes down -z
    away = Camera((10, 10, 60), (10, 10, 9), up_lps=(0, 1, 0), width=24, height=24)
    forward = sp.trace_specular_photons(med, DirectionalLight((0.0, 0.0, -1.0)), 100000, eccentricity=0.8, seed=1)
    assert sp.render_specular_photons(forward, towards).radiance.mean() > 2 * sp.render_specular_photons(
        forward, away).radiance.mean()  # fmt: skip


def test_specular_photons_at_the_extremes():
    _opencl_or_skip()
    light = DirectionalLight((1.0, 0.0, 0.0))
    empty = sp.trace_specular_photons(_slab(0.0, 0.0), light, 1000)
    assert empty.entered == 0 and len(empty.records) == 0 and empty.nbytes == 4 * (12 * 12 * 40 + 1)
    none = sp.trace_specular_photons(_slab(0.01, 0.01), light, 0)
    assert none.emitted == 0 and len(none.records) == 0
    # Opacity 1: every entering photon meets its event within the first link, where the light meets the medium.
    opaque = sp.trace_specular_photons(_slab(45.0, 5.0), light, 20000, seed=1)
    assert opaque.absorbed > 0.85 * opaque.entered and len(opaque.records) > 0
    assert np.quantile(opaque.positions_links()[:, 0], 0.9) < 0.6
    # One site of medium still takes photons; a stopped photon is counted.
    single = PhotonMedium(np.zeros((3, 3, 3)), np.zeros((3, 3, 3)), 1.0)
    single.sigma_s_per_mm[1, 1, 1] = 5.0
    one = sp.trace_specular_photons(PhotonMedium(single.sigma_a_per_mm, single.sigma_s_per_mm, 1.0), light, 20000)
    assert one.entered > 0 and len(one.records) > 0 and one.escaped == one.entered  # nothing absorbs
    # A step takes the medium of the site it starts at: its events lie within that step (a link) of the cell.
    centre = fcc_site_position(np.array([1, 1, 1]))
    distance = np.linalg.norm(one.positions_links() - centre, axis=1)
    assert distance.max() <= 1.0 + np.sqrt(2) / 2 + 0.01 and np.mean(one.sites() == (1 * 3 + 1) * 3 + 1) > 0.4
    stopped = sp.trace_specular_photons(_slab(0.0, 0.5), light, 2000, max_steps=2, seed=1)
    assert stopped.stopped > 0 and stopped.absorbed + stopped.escaped + stopped.stopped == stopped.entered
    cam = Camera((20, 5.5, 50), (20, 5.5, 0), up_lps=(0, 1, 0), width=8, height=8)
    blank = sp.render_specular_photons(empty, cam, background=0.25).radiance
    assert np.all(blank == np.float32(0.25))  # no medium: the background, unattenuated
    for kwargs, match in (({"step_links": 0.0}, "step_links"), ({"step_links": np.nan}, "step_links"),
                          ({"eccentricity": 1.0}, "eccentricity"), ({"max_steps": 0}, "max_steps")):  # fmt: skip
        with pytest.raises(LatticeCADError, match=match):
            sp.trace_specular_photons(_slab(0.01, 0.01), light, 10, **kwargs)
    with pytest.raises(LatticeCADError, match="trace_specular_photons"):
        sp.render_specular_photons(trace_diffuse_photons(_slab(0.01, 0.01), light, 10), cam)
    with pytest.raises(LatticeCADError, match="PhotonMedium"):
        sp.trace_specular_photons(np.zeros((4, 4, 4)), light, 10)
