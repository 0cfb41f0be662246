"""Host ray determination (the hybrid caster's first part, rendering/renderers/_hybrid.py) against the pure caster."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_data
from latticecad.pipeline import load_volume
from latticecad.rendering import (Camera, OpenCLRayCaster, RenderSettings, ShadingModel, TransferFunction, Volume,
                                  orbit_camera, resample_volume, transfer_function_preset)
from latticecad.rendering._scene import index_frame
from latticecad.rendering.errors import RenderError
from latticecad.rendering.renderers._hybrid import TILE_PIXELS, _coarse_non_empty, tile_depth_spans


def _engine_crop() -> Volume:
    vol = load_volume(shared_data("engine.nii.gz"))
    return Volume(np.ascontiguousarray(vol.data[32:96, 64:192, 64:192]), vol.spacing_mm, vol.origin_lps_mm, vol.direction)


def flat_tf(alpha: float) -> TransferFunction:
    return TransferFunction([-10.0, 10.0], [[0.2, 0.6, 1.0, alpha], [0.2, 0.6, 1.0, alpha]])


def _same_image(vol, tf, cam, settings, *, octree_factor=4):
    pure = OpenCLRayCaster(vol).render(tf, cam, settings)
    hybrid = OpenCLRayCaster(vol).render(tf, cam, settings, ray_determination="host", octree_factor=octree_factor)
    assert hybrid.stats["ray_determination"] == "host"
    # The same image to float rounding (the lanes kernel compiles apart from the one-ray one; see test_rendering).
    np.testing.assert_allclose(hybrid.image, pure.image, rtol=0, atol=5e-6)
    return pure, hybrid


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("kind", ["post", "pre", "shaded"])
def test_the_hybrid_gives_the_pure_casters_image(projection, kind):
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, size=(70, 45), projection=projection)
    settings = RenderSettings(0.5, 0.99, ShadingModel() if kind == "shaded" else None,
                              classification="pre" if kind == "pre" else "post")  # fmt: skip
    pure, hybrid = _same_image(vol, tf, cam, settings)
    assert pure.image[..., 3].max() > 0.9  # the engine is in view
    balance = hybrid.stats["hybrid"]
    assert balance["tiles"] == 3 * 5 and balance["host_seconds"] > 0
    # Rays start where the host found something: never more samples than casting from the box.
    plain = OpenCLRayCaster(vol).render(tf, cam, RenderSettings(0.5, 0.99, settings.shading, ess_block=0,
                                                                classification=settings.classification))  # fmt: skip
    assert hybrid.stats["samples"] <= plain.stats["samples"]


def _ball(n=64, radius=12.0) -> Volume:
    z, y, x = np.mgrid[:n, :n, :n] - (n - 1) / 2
    return Volume((100.0 * (np.sqrt(x**2 + y**2 + z**2) < radius)).astype(np.float32), (1.0, 1.0, 1.0))


def test_rays_start_at_the_ball_and_tiles_beside_it_cast_nothing():
    vol = _ball()
    tf = TransferFunction([0.0, 40.0, 100.0], [[0, 0, 0, 0], [0, 0, 0, 0], [1.0, 0.8, 0.6, 0.3]])
    cam = orbit_camera(vol, azimuth_deg=30, elevation_deg=20, size=(96, 80))
    pure, hybrid = _same_image(vol, tf, cam, RenderSettings(0.5, 0.99), octree_factor=1)  # cells of 4 voxels
    plain = OpenCLRayCaster(vol).render(tf, cam, RenderSettings(0.5, 0.99, ess_block=0))
    assert hybrid.stats["samples"] < 0.5 * plain.stats["samples"]
    assert hybrid.stats["simd_lanes"] == 16 and pure.stats["simd_lanes"] == 1  # the brick walk is one ray an item
    assert 0 < hybrid.stats["hybrid"]["tiles_with_nothing"] < hybrid.stats["hybrid"]["tiles"]


@pytest.mark.parametrize("octree_factor", [1, 3, 16])
@pytest.mark.parametrize("step", [0.05, 4.0])
def test_any_octree_level_and_step_gives_the_same_image(octree_factor, step):
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=-60, elevation_deg=10, zoom=1.6, size=(33, 31))
    _same_image(vol, tf, cam, RenderSettings(step, 0.99), octree_factor=octree_factor)


def test_an_eye_inside_the_volume_and_an_empty_view():
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    centre = np.asarray(vol.origin_lps_mm) + index_frame(vol)[0] @ (np.array(vol.shape[::-1]) / 2)
    inside = Camera(tuple(centre), tuple(centre + [0, 0, 30.0]), (0, -1, 0), 40, 24, "perspective", fov_y_deg=100)
    _same_image(vol, tf, inside, RenderSettings(0.5, 0.99))
    away = Camera(tuple(centre + [0, 0, -400.0]), tuple(centre + [0, 0, -800.0]), (0, -1, 0), 20, 20, "perspective")
    result = OpenCLRayCaster(vol).render(tf, away, RenderSettings(0.5, 0.99), ray_determination="host")
    assert result.image.max() == 0 and result.stats["samples"] == 0


@pytest.mark.parametrize("alpha", [0.0, 1.0])
@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 7, 9), (9, 9, 9)])
def test_opacity_0_and_1_on_constant_and_single_voxel_volumes(alpha, shape):
    vol = Volume(np.full(shape, 3.0, np.float32), (1.0, 1.0, 1.0))
    cam = orbit_camera(vol, azimuth_deg=20, elevation_deg=30, size=(19, 17))
    _, hybrid = _same_image(vol, flat_tf(alpha), cam, RenderSettings(0.5, 0.99))
    if alpha == 0.0:
        assert hybrid.image.max() == 0 and hybrid.stats["samples"] == 0  # nothing shows: no ray is cast
    else:
        assert hybrid.image[..., 3].max() > 0.99


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_no_ray_meets_a_non_empty_cell_outside_its_tiles_depths(projection):
    """The bound the image rests on, checked by marching rays through the cells in float64."""
    rng = np.random.default_rng(5)
    vol = Volume(np.zeros((30, 40, 50), np.float32), (1.2, 0.8, 0.7), (10.0, -5.0, 3.0))
    cells = rng.random((4, 5, 7)) < 0.15
    cam = orbit_camera(vol, azimuth_deg=50, elevation_deg=-35, zoom=1.3, size=(64, 48), projection=projection)
    spans = tile_depth_spans(vol, cam, cells, 8)
    assert spans.shape == (3, 4, 2) and np.isfinite(spans).any()
    origins, directions = cam.rays()
    _, a_inv, origin = index_frame(vol)
    t = np.linspace(0.0, 400.0, 8001)
    for (r, c) in [(r, c) for r in range(0, 48, 3) for c in range(0, 64, 3)]:
        points = origins[r, c] + t[:, None] * directions[r, c]
        idx = (points - origin) @ a_inv.T  # (x, y, z) voxel coordinates
        inside = np.all((idx >= 0) & (idx <= np.array(vol.shape[::-1]) - 1), axis=1)
        cell = np.clip(np.floor(idx / 8).astype(int), 0, np.array(cells.shape[::-1]) - 1)
        hit = inside & cells[cell[:, 2], cell[:, 1], cell[:, 0]]
        start, end = spans[r // TILE_PIXELS, c // TILE_PIXELS]
        if hit.any():
            assert start - 1e-9 <= t[np.argmax(hit)] and t[len(t) - 1 - np.argmax(hit[::-1])] <= end + 1e-9


def test_coarse_cells_hold_any_non_empty_brick():
    classes = np.zeros((5, 3, 4), np.uint8)
    classes[4, 2, 3] = 1
    cells = _coarse_non_empty(classes, 2)
    assert cells.shape == (3, 2, 2) and cells.sum() == 1 and cells[2, 1, 1]


def test_what_host_ray_determination_refuses():
    vol = _engine_crop()
    tf, cam = transfer_function_preset("engine"), orbit_camera(vol, size=(8, 8))
    lattice = OpenCLRayCaster(resample_volume(Volume(np.zeros((6, 6, 6), np.float32), (1, 1, 1)), "bcc"))
    with pytest.raises(RenderError, match="Cartesian"):
        lattice.render(tf, cam, RenderSettings(0.5), ray_determination="host")
    caster = OpenCLRayCaster(vol)
    for factor in (0, 2.5, True):
        with pytest.raises(RenderError, match="octree_factor"):
            caster.render(tf, cam, RenderSettings(0.5), ray_determination="host", octree_factor=factor)
    with pytest.raises(RenderError, match="ess_block"):
        caster.render(tf, cam, RenderSettings(0.5, ess_block=0), ray_determination="host")
    with pytest.raises(RenderError, match="ray_determination"):
        caster.render(tf, cam, RenderSettings(0.5), ray_determination="gpu")
