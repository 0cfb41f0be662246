"""Chromatic media (§4.6): coefficients per channel, a third of the photons in each, one image per channel."""

from __future__ import annotations

import numpy as np
import pytest
from latticecad.rendering import Camera, LatticeCADError, transfer_function_preset
from latticecad.rendering._lighting import DirectionalLight
from latticecad.rendering.renderers import _rgb_photons as rgb
from latticecad.rendering.renderers._photons import PhotonMedium, render_diffuse_photons, trace_diffuse_photons
from latticecad.rendering.renderers._specular_photons import render_specular_photons, trace_specular_photons


def _opencl_or_skip():
    from latticecad.rendering import opencl_backend
    from latticecad.rendering.errors import OpenCLUnavailableError

    try:
        opencl_backend()
    except OpenCLUnavailableError as exc:
        pytest.skip(f"no OpenCL device: {exc}")


SHAPE = (12, 12, 40)
LIGHT = DirectionalLight((1.0, 0.0, 0.0))
CAMERA = Camera((20, 5.5, 50), (20, 5.5, 0), up_lps=(0, 1, 0), width=40, height=10, projection="orthographic",
                ortho_height_mm=10)  # fmt: skip


def _slabs(sigma_a=(0.02, 0.02, 0.02), sigma_s=(0.0005, 0.001, 0.002)) -> rgb.RGBMedium:
    return rgb.RGBMedium(tuple(PhotonMedium(np.full(SHAPE, a), np.full(SHAPE, s), 1.0)
                               for a, s in zip(sigma_a, sigma_s, strict=True)))  # fmt: skip


@pytest.mark.parametrize("specular", [False, True])
def test_each_channel_is_its_own_grey_medium_traced_with_its_own_seed(specular):
    _opencl_or_skip()
    medium = _slabs()
    photons = rgb.trace_rgb_photons(medium, LIGHT, 30001, specular=specular, seed=7)
    assert [c.emitted for c in photons.channels] == [10001, 10000, 10000] and photons.emitted == 30001
    assert photons.kind == ("specular" if specular else "diffuse")
    image = rgb.render_rgb_photons(photons, CAMERA)
    assert image.radiance.shape == (10, 40, 3)
    trace, render = ((trace_specular_photons, render_specular_photons) if specular
                     else (trace_diffuse_photons, render_diffuse_photons))  # fmt: skip
    for c in range(3):
        grey = trace(medium.channels[c], LIGHT, photons.channels[c].emitted, seed=rgb.channel_seed(7, c))
        np.testing.assert_array_equal(render(grey, CAMERA).radiance, image.radiance[..., c])
        if specular:  # the O-buffer's channel byte says which light a stored photon is
            assert np.all(photons.channels[c].records["channel"] == c)
            assert photons.channels[c].records["offset"].tobytes() == grey.records["offset"].tobytes()
    again = rgb.render_rgb_photons(rgb.trace_rgb_photons(medium, LIGHT, 30001, specular=specular, seed=7), CAMERA)
    assert again.radiance.tobytes() == image.radiance.tobytes()  # the same seed, the same bytes
    assert rgb.channel_seed(7, 0) != rgb.channel_seed(7, 1) != rgb.channel_seed(7, 2)


def test_a_chromatic_slab_scatters_each_channel_by_its_closed_form():
    """The thin slab of the grey tests, scattering 1 : 2 : 4 in red, green and blue: each channel's
    pixels follow sigma_s,c / (4 pi) exp(-sigma_t,c x) (1 - exp(-sigma_t,c Z)) / sigma_t,c."""
    _opencl_or_skip()
    sa, ss = (0.02, 0.02, 0.02), (0.0005, 0.001, 0.002)
    photons = rgb.trace_rgb_photons(_slabs(sa, ss), LIGHT, 900000, seed=0)
    image = rgb.render_rgb_photons(photons, CAMERA, step_links=0.25).radiance
    x = np.arange(40) + 0.5
    thickness = SHAPE[0] * np.sqrt(0.5)
    for c in range(3):
        st = sa[c] + ss[c]
        expected = ss[c] / (4 * np.pi) * np.exp(-st * x) * (1 - np.exp(-st * thickness)) / st
        ratio = image[5, 2:-2, c] / expected[2:-2]
        assert np.median(ratio) == pytest.approx(1.0, abs=0.05), c
    # Blue scatters four times red's light: the image is blue.
    assert image[..., 2].mean() > 3 * image[..., 0].mean()


def test_a_grey_medium_is_traced_once_for_every_channel():
    """Three equal channels need no colour: all the photons through the one medium, a grey image, the
    memory of one trace."""
    _opencl_or_skip()
    grey = _slabs(sigma_s=(0.001, 0.001, 0.001))
    assert grey.is_grey and not _slabs().is_grey
    photons = rgb.trace_rgb_photons(grey, LIGHT, 30000, seed=7)
    assert photons.grey and photons.emitted == 30000
    one = trace_diffuse_photons(grey.channels[0], LIGHT, 30000, seed=rgb.channel_seed(7, 0))
    assert photons.nbytes == one.nbytes and np.array_equal(photons.channels[0].counts, one.counts)
    image = rgb.render_rgb_photons(photons, CAMERA, background=(0.0, 0.0, 0.5)).radiance
    np.testing.assert_array_equal(image[..., 0], image[..., 1])
    np.testing.assert_array_equal(image[..., 0], render_diffuse_photons(one, CAMERA).radiance)
    assert image[..., 2].min() > image[..., 0].min()  # each channel still takes its own background


def test_the_kernels_match_the_reference_per_channel():
    _opencl_or_skip()
    medium = _slabs(sigma_a=(0.01, 0.05, 0.0), sigma_s=(0.3, 0.05, 0.0))  # blue: no medium at all
    photons = rgb.trace_rgb_photons(medium, LIGHT, 3000, seed=2)
    reference = rgb.trace_rgb_photons_reference(medium, LIGHT, 3000, seed=2)
    for fast, slow in zip(photons.channels, reference.channels, strict=True):
        assert fast.entered == slow.entered and abs(fast.steps - slow.steps) <= 0.002 * max(slow.steps, 1)
    fast = rgb.render_rgb_photons(photons, CAMERA, background=(0.0, 0.1, 0.2)).radiance
    slow = rgb.render_rgb_photons_reference(photons, CAMERA, background=(0.0, 0.1, 0.2))
    np.testing.assert_allclose(fast, slow, atol=1e-5 * slow.max(), rtol=1e-4)
    assert np.all(fast[..., 2] == np.float32(0.2))  # an empty channel shows its background, unattenuated
    assert photons.channels[2].entered == 0


def test_a_transfer_functions_colour_scatters_its_channel():
    from latticecad.rendering import resample_volume
    from latticecad.rendering._volume import Volume

    data = np.zeros((10, 12, 14), dtype=np.int16)
    data[3:7, 3:9, 3:11] = 1200
    lattice = resample_volume(Volume(data, (1.0, 1.0, 1.0)), "fcc")
    tf = transfer_function_preset("ct-bone")
    medium = rgb.photon_medium_from_transfer_rgb(lattice, tf, albedo=0.9)
    colour = np.clip(np.asarray(tf(np.array([1200.0])))[0, :3], 0, 1)
    bone = medium.channels[0].sigma_t_per_mm.argmax()
    for c in range(3):
        ch = medium.channels[c]
        # Every channel's extinction is the transfer function's; its colour sets what scatters.
        np.testing.assert_allclose(ch.sigma_t_per_mm, medium.channels[0].sigma_t_per_mm, rtol=1e-6)
        assert ch.sigma_s_per_mm.ravel()[bone] == pytest.approx(0.9 * colour[c] * ch.sigma_t_per_mm.ravel()[bone],
                                                                 rel=0.05)  # fmt: skip


def test_chromatic_media_at_the_extremes_and_bad_input():
    from latticecad.rendering import resample_volume
    from latticecad.rendering._volume import Volume

    lattice = resample_volume(Volume(np.ones((6, 6, 6), dtype=np.float32), (1.0, 1.0, 1.0)), "fcc")
    medium = rgb.photon_medium_rgb(lattice, absorption_per_mm=0.1, scattering_per_mm=(0.0, 0.1, 0.2))
    assert [float(c.sigma_s_per_mm.max()) for c in medium.channels] == pytest.approx([0.0, 0.1, 0.2], rel=1e-6)
    none = rgb.trace_rgb_photons_reference(medium, LIGHT, 0)
    assert none.emitted == 0 and none.scattered == 0
    for bad, match in ((dict(absorption_per_mm=(0.1, 0.2)), "three"), (dict(absorption_per_mm=-1.0), ">= 0"),
                       (dict(scattering_per_mm=np.nan), "finite")):  # fmt: skip
        kwargs = {"absorption_per_mm": 0.1, "scattering_per_mm": 0.1, **bad}
        with pytest.raises(LatticeCADError, match=match):
            rgb.photon_medium_rgb(lattice, **kwargs)
    small = PhotonMedium(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), 1.0)
    with pytest.raises(LatticeCADError, match="share one lattice"):
        rgb.RGBMedium((medium.channels[0], medium.channels[1], small))
    with pytest.raises(LatticeCADError, match="RGBMedium"):
        rgb.trace_rgb_photons(medium.channels[0], LIGHT, 10)
    with pytest.raises(LatticeCADError, match="trace_rgb_photons"):
        rgb.render_rgb_photons(trace_diffuse_photons(medium.channels[0], LIGHT, 10, backend="reference"), CAMERA)
    with pytest.raises(LatticeCADError, match="albedo"):
        rgb.photon_medium_from_transfer_rgb(lattice, transfer_function_preset("ct-bone"), albedo=1.5)
