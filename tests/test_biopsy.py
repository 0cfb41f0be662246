"""The electronic biopsy renderer: OpenCL kernel against the float64 reference, and the extremes."""

from __future__ import annotations

import numpy as np
import pytest

from latticecad.detection import colon_transfer_function
from latticecad.rendering import BiopsyRenderer, BiopsySettings, ShadingModel, TransferFunction, Volume
from latticecad.rendering.errors import RenderError
from latticecad.rendering.renderers._constrained_rays import render_biopsy, render_biopsy_reference
from latticecad.synthetic_phantoms import make_phantom


def _uniform_tf(alpha_per_mm: float) -> TransferFunction:
    return TransferFunction(np.array([0.0, 1000.0]), np.array([[1.0, 0.5, 0.25, alpha_per_mm]] * 2))


@pytest.fixture(scope="module")
def phantom_rays():
    """Rays from lumen voxels next to the wall of a phantom, into the wall."""
    phantom = make_phantom(seed=1, preset="tiny")
    lumen = phantom.truth.masks.lumen
    from scipy import ndimage

    rim = lumen & ~ndimage.binary_erosion(lumen)
    idx = np.argwhere(rim)
    rng = np.random.default_rng(0)
    pick = idx[rng.choice(len(idx), 3000, replace=False)]
    vol = phantom.volume
    # Wall points are not voxel centres (and exact half-voxel ties would test rounding, not rendering).
    origins = vol.index_to_lps(pick + rng.uniform(-0.4, 0.4, pick.shape))
    depth = ndimage.distance_transform_edt(lumen)
    grad = np.stack(np.gradient(depth), axis=-1)[pick[:, 0], pick[:, 1], pick[:, 2]]  # (z, y, x), into the lumen
    into_wall = -(vol.index_to_lps(pick + grad) - origins)
    return vol, lumen, origins, into_wall


def _opencl(vol, origins, directions, tf, settings=BiopsySettings(), lumen=None, lanes=None, **kw):
    """The OpenCL render with a chosen kernel: 1 ray per work-item, or 16 in vector lanes."""
    return BiopsyRenderer(vol, lumen, simd_lanes=lanes).render(origins, directions, tf, settings, **kw)


@pytest.mark.parametrize("lanes", [1, 16])
@pytest.mark.parametrize(
    "with_lumen, shaded", [(False, False), (True, False), (True, True)], ids=["plain", "lumen", "shaded-endoscopic"]
)
def test_kernel_matches_the_reference_on_a_phantom_wall(phantom_rays, with_lumen, shaded, lanes):
    vol, lumen, origins, directions = phantom_rays
    tf = colon_transfer_function("colon-endoscopic" if shaded else "colon-biopsy")
    settings = BiopsySettings(shading=ShadingModel() if shaded else None)
    mask = lumen if with_lumen else None
    if shaded:  # the endoscopic view: from 3 mm inside the lumen, obliquely onto the wall
        rng = np.random.default_rng(1)
        directions = directions + rng.normal(0, 0.5, directions.shape) * np.linalg.norm(directions, axis=1, keepdims=True)
        origins = origins - 3.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    ref = render_biopsy_reference(vol, origins, directions, tf, settings, lumen=mask)
    got = _opencl(vol, origins, directions, tf, settings, lumen=mask, lanes=lanes)
    assert got.stats["rays_per_work_item"] == (1 if shaded else lanes)  # the lanes kernel does not shade
    if lanes == 16 and not shaded:  # the two kernels give the same bits
        one = _opencl(vol, origins, directions, tf, settings, lumen=mask, lanes=1)
        assert got.image.tobytes() == one.image.tobytes() and got.stats["samples"] == one.stats["samples"]
    assert got.image.shape == (len(origins), 4) and got.image.dtype == np.float32
    diff = np.abs(got.image - ref.image)
    assert np.percentile(diff, 99.9) < 2e-3 and diff.max() < 2e-2
    assert ref.image[:, 3].max() > 0.3  # the rays do see the wall
    if shaded:  # shading varies with the angle of incidence: the image is not one flat colour
        assert np.std(ref.image[ref.image[:, 3] > 0.9, 0]) > 0.03
    # Sample counts agree except where a sample sits on a voxel boundary of the mask.
    assert abs(got.stats["samples"] - ref.stats["samples"]) <= 0.002 * ref.stats["samples"]


def test_a_uniform_layer_gives_the_analytic_opacity():
    vol = Volume(np.full((30, 30, 30), 500.0, np.float32), (1.0, 1.0, 1.0))
    origin = vol.index_to_lps(np.array([[2.0, 15.0, 15.0]]))
    direction = np.array([[0.0, 0.0, 1.0]])  # +z in LPS is +k for the identity direction
    for alpha in (0.0, 0.02, 1.0):
        settings = BiopsySettings(step_mm=0.5, max_steps=40, ert_threshold=1.0)
        expected = 1.0 - (1.0 - alpha) ** 20  # 20 mm of the layer
        for backend in ("reference", 1, 16):
            if backend == "reference":
                out = render_biopsy(vol, origin, direction, _uniform_tf(alpha), settings, backend=backend)
            else:
                out = _opencl(vol, origin, direction, _uniform_tf(alpha), settings, lanes=backend)
            assert out.image[0, 3] == pytest.approx(expected, abs=2e-6)
            assert out.image[0, 0] == pytest.approx(expected, abs=2e-6)  # premultiplied red (1.0)
            # Opacity 1 ends the ray at its first sample, even with ERT at 1.
            assert out.stats["samples"] == (1 if alpha == 1.0 else 40)


def test_rays_stop_where_they_reenter_the_lumen():
    data = np.full((40, 8, 8), 500.0, np.float32)
    lumen = np.zeros(data.shape, bool)
    lumen[:5] = True  # the ray starts here, in the lumen
    lumen[15:20] = True  # a fold's far side: the lumen again
    vol = Volume(data, (1.0, 1.0, 1.0))
    origin = vol.index_to_lps(np.array([[1.0, 4.0, 4.0]]))
    direction = np.array([[0.0, 0.0, 1.0]])
    settings = BiopsySettings(step_mm=1.0, max_steps=40, ert_threshold=1.0)
    for backend in ("reference", 1, 16):
        if backend == "reference":
            out = render_biopsy(vol, origin, direction, _uniform_tf(0.01), settings, lumen=lumen, backend=backend)
        else:
            out = _opencl(vol, origin, direction, _uniform_tf(0.01), settings, lumen=lumen, lanes=backend)
        # Samples at z = 1.5, 2.5, ...: skipped while in the lumen (z < 4.5), taken in the wall
        # (z = 5.5 .. 14.5), stopped at z = 15.5.
        assert out.stats["samples"] == 10
        assert out.image[0, 3] == pytest.approx(1 - 0.99**10, abs=1e-6)


def test_extremes_empty_rays_steps_and_errors(phantom_rays):
    vol, lumen, origins, directions = phantom_rays
    tf = colon_transfer_function("colon-biopsy")
    o = origins[:4].copy()
    d = directions[:4].copy()
    o[0] = np.nan  # an uncovered pixel
    d[1] = 0.0  # no direction
    for backend in ("reference", 1, 16):
        def run(settings=BiopsySettings(), backend=backend):
            if backend == "reference":
                return render_biopsy(vol, o, d, tf, settings, backend="reference")
            return _opencl(vol, o, d, tf, settings, lanes=backend)

        out = run()
        np.testing.assert_array_equal(out.image[:2], 0.0)
        assert out.stats["invalid_rays"] == 2
        # No steps: nothing; a huge step leaves the volume at once.
        assert np.all(run(BiopsySettings(max_steps=0)).image == 0)
        huge = run(BiopsySettings(step_mm=1e6))
        assert huge.stats["samples"] == 0
        tiny = run(BiopsySettings(step_mm=1e-4, max_steps=40))
        assert np.all(np.isfinite(tiny.image)) and tiny.image[:, 3].max() < 0.05
    # The image keeps the points' shape (a 2-D grid of pixels).
    grid = render_biopsy(vol, origins[:12].reshape(3, 4, 3), directions[:12].reshape(3, 4, 3), tf)
    assert grid.image.shape == (3, 4, 4)
    assert render_biopsy(vol, origins[:0], directions[:0], tf).image.shape == (0, 4)
    with pytest.raises(RenderError, match="step_mm"):
        BiopsySettings(step_mm=0)
    with pytest.raises(RenderError, match="max_steps"):
        BiopsySettings(max_steps=-1)
    with pytest.raises(RenderError, match="lumen mask"):
        render_biopsy(vol, origins, directions, tf, lumen=lumen[:-1])
    with pytest.raises(RenderError, match="must both be"):
        render_biopsy(vol, origins, directions[:, :2], tf)
    with pytest.raises(RenderError, match="simd_lanes"):
        BiopsyRenderer(vol, simd_lanes=8)
    # A ray count that is not a multiple of the lanes: the last work-item's spare lanes write nothing.
    for n in (1, 15, 17, 33):
        np.testing.assert_array_equal(_opencl(vol, origins[:n], directions[:n], tf, lanes=16).image,
                                      _opencl(vol, origins[:n], directions[:n], tf, lanes=1).image)  # fmt: skip


def test_renderer_reuses_the_device_volume(phantom_rays):
    vol, lumen, origins, directions = phantom_rays
    renderer = BiopsyRenderer(vol, lumen)
    tf = colon_transfer_function("colon-biopsy")
    a = renderer.render(origins, directions, tf)
    b = renderer.render(origins, directions, tf)
    assert a.image.tobytes() == b.image.tobytes()  # deterministic
    endoscopic = renderer.render(origins, directions, colon_transfer_function("colon-endoscopic"))
    assert endoscopic.image[:, 3].mean() > a.image[:, 3].mean()  # opaque wall


def test_rays_along_a_gradient_field_match_the_reference(phantom_rays):
    """Rays without directions: the kernel takes each from the field's trilinear gradient at its origin."""
    from scipy import ndimage

    vol, lumen, origins, _ = phantom_rays
    # A smooth field rising into the wall (the tissue fraction's role): the blurred non-lumen.
    field = ndimage.gaussian_filter((~lumen).astype(np.float32), 1.0)
    o = origins.copy()
    o[0] = np.nan  # an uncovered pixel
    o[1] = vol.index_to_lps(np.array([[-3.0, 5.0, 5.0]]))[0]  # outside the grid: no gradient
    tf = colon_transfer_function("colon-biopsy")
    settings = BiopsySettings()
    for offset, lanes in ((0.0, 1), (0.0, 16), (2.0, 16)):  # and started 2 mm back along each ray
        ref = render_biopsy_reference(vol, o, None, tf, settings, lumen, gradient_field=field, start_offset_mm=offset)
        renderer = BiopsyRenderer(vol, lumen, gradient_field=field, simd_lanes=lanes)
        got = renderer.render(o, None, tf, settings, start_offset_mm=offset)
        assert got.directions_lps.shape == o.shape and got.directions_lps.dtype == np.float32
        assert np.isnan(got.directions_lps[:2]).all() and np.isnan(ref.directions_lps[:2]).all()
        np.testing.assert_allclose(got.directions_lps[2:], ref.directions_lps[2:], atol=2e-5)
        np.testing.assert_allclose(np.linalg.norm(got.directions_lps[2:], axis=1), 1.0, atol=1e-6)
        assert got.stats["invalid_rays"] == ref.stats["invalid_rays"] == 2
        diff = np.abs(got.image - ref.image)
        assert np.percentile(diff, 99.9) < 2e-3 and diff.max() < 2e-2
        assert ref.image[2:, 3].mean() > 0.3  # the rays go into the wall, not back into the lumen
    # Given directions are the same rays: the result carries no directions then.
    again = render_biopsy(vol, o[2:], got.directions_lps[2:], tf, settings, lumen, start_offset_mm=2.0)
    assert again.directions_lps is None
    np.testing.assert_allclose(again.image, got.image[2:], atol=2e-3)
    # A flat field has no gradient: every ray is empty. Without a field there are no directions.
    flat = BiopsyRenderer(vol, lumen, gradient_field=np.ones(vol.shape, np.float32)).render(o, None, tf)
    assert np.isnan(flat.directions_lps).all() and np.all(flat.image == 0)
    with pytest.raises(RenderError, match="no ray directions"):
        BiopsyRenderer(vol, lumen).render(o, None, tf)
    with pytest.raises(RenderError, match="no ray directions"):
        render_biopsy_reference(vol, o, None, tf)
    with pytest.raises(RenderError, match="gradient field"):
        BiopsyRenderer(vol, lumen, gradient_field=field[:-1])
