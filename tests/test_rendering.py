"""Ray casting: analytic scenes, the OpenCL caster against the float64 reference, and the extremes."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_data
from latticecad.detection import colon_transfer_function
from latticecad.pipeline import load_volume
from latticecad.rendering import Camera, OpenCLRayCaster, RenderSettings, ShadingModel, TransferFunction, Volume, opencl_backend, orbit_camera, render, transfer_function_preset
from latticecad.rendering.renderers._raycaster import BRICK_EMPTY, BRICK_OPAQUE, BRICK_TRANSLUCENT, build_minmax_bricks
from latticecad.rendering.errors import CameraError, OpenCLUnavailableError, RenderError, TransferFunctionError, VolumeError

BACKENDS = ["reference", "opencl"]
NO_ERT = RenderSettings(step_voxels=0.5, ert_threshold=1.0)


def flat_tf(alpha: float, colour=(0.2, 0.6, 1.0), lo=-10.0, hi=10.0) -> TransferFunction:
    return TransferFunction([lo, hi], [[*colour, alpha], [*colour, alpha]])


def looking_down_z(volume: Volume, size=(16, 16), height_mm=None) -> Camera:
    """Orthographic camera above the box, looking along +z (index axis z is LPS z here)."""
    nz, ny, nx = volume.shape
    sz, sy, sx = volume.spacing_mm
    centre = (0.5 * (nx - 1) * sx, 0.5 * (ny - 1) * sy, 0.5 * (nz - 1) * sz)
    return Camera(
        (centre[0], centre[1], -50.0), centre, (0, -1, 0), size[0], size[1], "orthographic",
        ortho_height_mm=height_mm or 0.5 * min((nx - 1) * sx, (ny - 1) * sy),
    )


# -- analytic scenes ----------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("step_voxels", [0.01, 0.3, 0.5, 4.0])
def test_homogeneous_slab_transmittance(backend, step_voxels):
    """Opacity exp(-sigma L) for any step: the last short segment gets its own length."""
    vol = Volume(np.zeros((11, 12, 13), np.float32), (0.7, 1.0, 1.0))
    alpha = 0.3
    image = render(vol, flat_tf(alpha), looking_down_z(vol, (4, 4)), settings=RenderSettings(step_voxels, 1.0), backend=backend).image
    thickness = 10 * 0.7
    expect = 1 - (1 - alpha) ** thickness
    np.testing.assert_allclose(image[..., 3], expect, rtol=2e-4 if backend == "opencl" else 1e-10)
    np.testing.assert_allclose(image[..., :3], np.multiply.outer(image[..., 3], (0.2, 0.6, 1.0)), rtol=1e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_media_composite_front_to_back(backend):
    """Slab of medium 1 in front of medium 2: C = c1 a1 + (1 - a1) c2 a2."""
    data = np.zeros((21, 6, 6), np.float32)
    data[11:] = 1.0  # front half (small z, the camera side) is 0, back half 1
    vol = Volume(data, (1.0, 1.0, 1.0))
    tf = TransferFunction([0, 1], [[1, 0, 0, 0.1], [0, 0, 1, 0.5]])
    # Step 0.5 puts no sample midpoint on the interface cell [10, 11]: every sample is pure.
    image = render(vol, tf, looking_down_z(vol, (2, 2), 2.0), settings=RenderSettings(0.5, 1.0), backend=backend).image
    # The cell z in [10, 11] mixes linearly; integrate it with the same midpoint rule by hand.
    t = np.arange(0.25, 20, 0.5)
    v = np.clip(t - 10, 0, 1)
    a = 1 - (1 - (0.1 + 0.4 * v)) ** 0.5
    c = np.stack([1 - v, 0 * v, v], -1)
    acc_c, acc_a = np.zeros(3), 0.0
    for ai, ci in zip(a, c):
        acc_c += (1 - acc_a) * ai * ci
        acc_a += (1 - acc_a) * ai
    np.testing.assert_allclose(image[0, 0, 3], acc_a, rtol=1e-4)
    np.testing.assert_allclose(image[0, 0, :3], acc_c, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_silhouette(backend):
    n = 41
    g = np.arange(n) - 20.0
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    radius = 12.0
    vol = Volume((np.sqrt(x**2 + y**2 + z**2) <= radius).astype(np.float32), (1.0, 1.0, 1.0))
    tf = TransferFunction([0, 0.5, 1], [[1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1]])
    cam = looking_down_z(vol, (64, 64), height_mm=40.0)
    alpha = render(vol, tf, cam, settings=RenderSettings(0.25), backend=backend).image[..., 3]
    pixel_mm = 40.0 / 64
    area_mm2 = (alpha > 0.5).sum() * pixel_mm**2
    # The trilinear 0.5 isosurface of a voxelised ball sits within half a voxel of its radius.
    assert np.pi * (radius - 0.6) ** 2 < area_mm2 < np.pi * (radius + 0.6) ** 2
    # Rays far outside the ball see nothing.
    assert alpha[0, 0] == 0.0 and alpha[-1, -1] == 0.0


def test_halving_the_step_changes_the_image_only_by_discretisation_error():
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=30, elevation_deg=20, zoom=1.2, size=(48, 48))
    images = {s: render(vol, tf, cam, settings=RenderSettings(s, 1.0), backend="reference").image for s in (1.0, 0.5, 0.25)}
    coarse = np.abs(images[1.0] - images[0.25]).max()
    fine = np.abs(images[0.5] - images[0.25]).max()
    assert fine < 0.1  # same picture
    assert fine < 0.7 * coarse  # and converging as the step shrinks


# -- the OpenCL caster against the reference ----------------------------------


def _engine_crop() -> Volume:
    vol = load_volume(shared_data("engine.nii.gz"))
    return Volume(np.ascontiguousarray(vol.data[32:96, 64:192, 64:192]), vol.spacing_mm, vol.origin_lps_mm, vol.direction)


@pytest.mark.parametrize("shading", [None, ShadingModel()])
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_opencl_matches_reference_on_engine(shading, projection):
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, zoom=1.1, size=(64, 48), projection=projection)
    settings = RenderSettings(0.5, 0.99, shading)
    ref = render(vol, tf, cam, settings=settings, backend="reference").image
    fast = render(vol, tf, cam, settings=settings, backend="opencl").image
    assert ref[..., 3].max() > 0.9  # the engine is in view
    # float32 against float64: a few 1e-4; a ray that crosses ERT a sample earlier or later
    # on float32 rounding changes by at most 1 - 0.99.
    diff = np.abs(fast - ref)
    assert np.quantile(diff, 0.999) < 2e-3
    assert diff.max() < 2e-2


def _lanes_scenes():
    """Scenes for the lanes kernel: the engine (perspective and orthographic, image widths that are
    and are not a multiple of 16), extreme steps, opacity 0 and 1, constant and single-voxel volumes,
    an eye inside the volume, rays that miss."""
    engine = _engine_crop()
    tf = transfer_function_preset("engine")
    yield "engine perspective", engine, tf, orbit_camera(engine, azimuth_deg=35, elevation_deg=25, size=(37, 21)), 0.5
    yield "engine ortho", engine, tf, orbit_camera(engine, azimuth_deg=10, elevation_deg=60, size=(48, 16),
                                                   projection="orthographic"), 0.3  # fmt: skip
    yield "engine step 4", engine, tf, orbit_camera(engine, size=(17, 17)), 4.0
    yield "engine step 0.01", engine, tf, orbit_camera(engine, size=(5, 3)), 0.01
    cube = Volume(np.zeros((21, 21, 21), np.float32), (1, 1, 1))
    inside = Camera((10.0, 10.0, 10.0), (10.0, 10.0, 20.0), (0, -1, 0), 19, 9, "perspective", fov_y_deg=90)
    yield "eye inside", cube, flat_tf(0.05), inside, 0.25
    yield "opacity 1", cube, flat_tf(1.0), looking_down_z(cube, (20, 4)), 0.5
    yield "opacity 0", cube, flat_tf(0.0), looking_down_z(cube, (20, 4)), 0.5
    yield "single voxel", Volume(np.full((1, 1, 1), 3.0, np.float32), (1, 1, 1)), flat_tf(0.3), \
        looking_down_z(Volume(np.zeros((1, 1, 1)), (1, 1, 1)), (18, 2), height_mm=3.0), 0.5
    away = Camera((10.0, 10.0, -50.0), (10.0, 10.0, -100.0), (0, -1, 0), 16, 2, "perspective")
    yield "looking away", cube, flat_tf(0.5), away, 0.5


@pytest.mark.parametrize("scene", list(_lanes_scenes()), ids=lambda s: s[0])
def test_the_lanes_kernel_gives_the_one_ray_kernels_image(scene):
    """16 rays a work-item (raycast_lanes, the CPU default on the plain path) and one ray a work-item
    give the same sample counts and the same image to float rounding (they compile to different
    instruction sequences; measured within 1.3e-6)."""
    _, vol, tf, cam, step = scene
    settings = RenderSettings(step, 0.99, ess_block=0)  # the plain path: no skipping
    one = OpenCLRayCaster(vol, simd_lanes=1).render(tf, cam, settings)
    lanes = OpenCLRayCaster(vol, simd_lanes=16).render(tf, cam, settings)
    assert (one.stats["simd_lanes"], lanes.stats["simd_lanes"]) == (1, 16)
    np.testing.assert_allclose(lanes.image, one.image, rtol=0, atol=5e-6)
    assert lanes.stats["samples"] == one.stats["samples"]


def test_the_lanes_kernel_serves_only_the_plain_path():
    vol = _engine_crop()
    tf, cam = transfer_function_preset("engine"), orbit_camera(vol, size=(8, 8))
    caster = OpenCLRayCaster(vol, simd_lanes=16)
    assert caster.render(tf, cam, RenderSettings(0.5, ess_block=0)).stats["simd_lanes"] == 16
    for settings in (RenderSettings(0.5, ess_block=0, shading=ShadingModel()),
                     RenderSettings(0.5, ess_block=0, classification="pre"),
                     RenderSettings(0.5, skip_empty="always")):  # fmt: skip
        assert caster.render(tf, cam, settings).stats["simd_lanes"] == 1
    with pytest.raises(RenderError, match="simd_lanes"):
        OpenCLRayCaster(vol, simd_lanes=8)


def test_opencl_matches_reference_on_headsq():
    vol = load_volume(shared_data("headsq/headsq.mhd"))
    tf = TransferFunction([0, 500, 1100, 4000], [[0, 0, 0, 0], [0.9, 0.6, 0.5, 0.02], [1, 1, 0.9, 0.6], [1, 1, 1, 0.9]])
    cam = orbit_camera(vol, azimuth_deg=90, elevation_deg=10, zoom=1.0, size=(48, 48))
    # (settings, tolerance): packed gradients turn normals by up to a degree, a little more error.
    for settings, tolerance in ((RenderSettings(0.5, 1.0), 2e-3),
                                (RenderSettings(0.5, 0.99, ShadingModel(), gradients="on_the_fly"), 2e-3),
                                (RenderSettings(0.5, 0.99, ShadingModel(), gradients="volume"), 4e-3)):  # fmt: skip
        ref = render(vol, tf, cam, settings=settings, backend="reference").image
        fast = render(vol, tf, cam, settings=settings, backend="opencl").image
        assert ref[..., 3].max() > 0.5
        assert np.quantile(np.abs(fast - ref), 0.999) < tolerance, settings.gradients


def test_empty_space_skipping_does_not_change_the_image():
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=-20, elevation_deg=40, zoom=1.0, size=(64, 64))
    caster = OpenCLRayCaster(vol)
    images, samples = {}, {}
    for block in (0, 4, 8, 16):
        result = caster.render(tf, cam, RenderSettings(0.5, 0.99, ess_block=block, skip_empty="always"))
        images[block], samples[block] = result.image, result.stats["samples"]
    for block in (4, 8, 16):
        np.testing.assert_array_equal(images[block], images[0])
        assert samples[block] < samples[0]


def test_brick_classification_is_rebuilt_only_when_the_transfer_function_changes():
    vol = _engine_crop()
    caster = OpenCLRayCaster(vol)
    cam = orbit_camera(vol, azimuth_deg=0, elevation_deg=0, zoom=1.0, size=(16, 16))
    engine = transfer_function_preset("engine")
    settings = RenderSettings(0.5, ess_block=8)
    caster.render(engine, cam, settings)
    first = next(iter(caster._classes.values()))[0]
    caster.render(engine, orbit_camera(vol, azimuth_deg=90, elevation_deg=0, zoom=1.0, size=(16, 16)), settings)  # new camera, same TF
    assert next(iter(caster._classes.values()))[0] is first
    stats = caster.render(transfer_function_preset("bonsai"), cam, settings).stats
    assert next(iter(caster._classes.values()))[0] is not first
    assert stats["bricks"]["empty"] + stats["bricks"]["translucent"] + stats["bricks"]["opaque"] == first.size


def test_minmax_bricks_match_brute_force():
    rng = np.random.default_rng(5)
    data = rng.integers(0, 1000, (13, 17, 10)).astype(np.int16)
    block = 4
    bricks = build_minmax_bricks(data, block)
    assert bricks.minimum.shape == (3, 4, 3)
    for bz, by, bx in np.ndindex(bricks.minimum.shape):
        cell = data[bz * block : bz * block + block + 1, by * block : by * block + block + 1, bx * block : bx * block + block + 1]
        assert bricks.minimum[bz, by, bx] == cell.min()
        assert bricks.maximum[bz, by, bx] == cell.max()


def test_brick_classes_empty_translucent_opaque():
    data = np.zeros((17, 9, 9), np.float32)
    data[9:] = 1.0  # upper bricks all 1, lower all 0; the middle brick straddles
    caster = OpenCLRayCaster(Volume(data, (1, 1, 1)))
    tf = TransferFunction([0, 0.2, 1], [[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 1]])
    stats = caster.render(tf, looking_down_z(caster.volume, (4, 4)), RenderSettings(0.5, ess_block=4)).stats
    classes = next(iter(caster._classes.values()))[0]
    assert classes[0].ravel().tolist() == [BRICK_EMPTY] * 4
    assert classes[2].ravel().tolist() == [BRICK_TRANSLUCENT] * 4  # z 8..12 holds 0 and 1
    assert classes[3].ravel().tolist() == [BRICK_OPAQUE] * 4
    # Half the bricks hold something: at the limit of where skipping pays, still skipped.
    assert stats["bricks"] == {"block": 4, "skipped": True, "empty": 8, "translucent": 4, "opaque": 4}


def test_empty_bricks_are_skipped_where_it_pays():
    # One small block in an empty box: nearly every brick is empty, and "auto" skips them.
    data = np.zeros((40, 40, 40), np.float32)
    data[18:22, 18:22, 18:22] = 1.0
    sparse = OpenCLRayCaster(Volume(data, (1, 1, 1)))
    tf = TransferFunction([0, 0.5, 1], [[1, 1, 1, 0], [1, 1, 1, 0], [1, 0.5, 0.2, 0.5]])
    cam = orbit_camera(sparse.volume, azimuth_deg=20, elevation_deg=10, size=(24, 24))
    auto = sparse.render(tf, cam, RenderSettings(0.5, 1.0))
    plain = sparse.render(tf, cam, RenderSettings(0.5, 1.0, ess_block=0))
    assert auto.stats["bricks"]["skipped"] and auto.stats["samples"] < 0.2 * plain.stats["samples"]
    np.testing.assert_allclose(auto.image, plain.image, atol=1e-6)
    # A volume full of translucent tissue: "auto" walks no bricks, "always" does; the same image.
    full = OpenCLRayCaster(Volume(np.full((24, 24, 24), 0.8, np.float32), (1, 1, 1)))
    auto = full.render(tf, cam, RenderSettings(0.5, 0.99))
    always = full.render(tf, cam, RenderSettings(0.5, 0.99, skip_empty="always"))
    assert not auto.stats["bricks"]["skipped"] and always.stats["bricks"]["skipped"]
    np.testing.assert_allclose(auto.image, always.image, atol=1e-6)
    with pytest.raises(RenderError, match="skip_empty must be one of"):
        RenderSettings(skip_empty="never")


# -- extremes --------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_opacity_zero_everywhere_gives_an_empty_image(backend):
    vol = Volume(np.random.default_rng(0).uniform(-5, 5, (9, 10, 11)).astype(np.float32), (1, 1, 1))
    image = render(vol, flat_tf(0.0), orbit_camera(vol, azimuth_deg=10, elevation_deg=10, zoom=1.0, size=(12, 12)), settings=NO_ERT, backend=backend).image
    assert np.all(image == 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_opacity_one_everywhere_is_opaque_at_the_first_sample(backend):
    vol = Volume(np.zeros((9, 10, 11), np.float32), (1, 1, 1))
    result = render(vol, flat_tf(1.0, (0.5, 0.25, 1.0)), looking_down_z(vol, (6, 6)), settings=NO_ERT, backend=backend)
    np.testing.assert_array_equal(result.image[..., 3], 1.0)
    np.testing.assert_allclose(result.image[..., :3], np.broadcast_to([0.5, 0.25, 1.0], (6, 6, 3)), rtol=1e-6)
    assert result.stats["samples"] == 36  # one sample a ray: nothing behind an opaque sample is computed


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 7, 9), (7, 1, 9), (6, 6, 6)])
def test_single_voxel_slices_and_constant_volumes(backend, shape):
    """A single-sample axis has one voxel's thickness; constant volumes render as slabs."""
    vol = Volume(np.full(shape, 3.0, np.float32), (2.0, 1.0, 1.0))
    cx, cy = (shape[2] - 1) / 2, (shape[1] - 1) / 2
    cam = Camera((cx, cy, -40.0), (cx, cy, 0.0), (0, -1, 0), 3, 3, "orthographic", ortho_height_mm=0.4)
    image = render(vol, flat_tf(0.2), cam, settings=NO_ERT, backend=backend).image
    thickness = 2.0 * (shape[0] - 1) if shape[0] > 1 else 2.0
    np.testing.assert_allclose(image[..., 3], 1 - 0.8**thickness, rtol=3e-4)
    for model in (ShadingModel(),):  # zero gradient: lit as facing the viewer, never NaN
        shaded = render(vol, flat_tf(0.2), cam, settings=RenderSettings(0.5, 1.0, model), backend=backend).image
        assert np.all(np.isfinite(shaded))


@pytest.mark.parametrize("backend", BACKENDS)
def test_axis_parallel_and_grazing_rays(backend):
    vol = Volume(np.ones((8, 8, 8), np.float32), (1, 1, 1))
    # Looking exactly along +x: the direction has two exact zeros. The 3x3 image's middle
    # column and row sit exactly on the box faces y = 0 and z = 0 (grazing).
    cam = Camera((-20.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0, 0, 1), 3, 3, "orthographic", ortho_height_mm=3.0)
    result = render(vol, flat_tf(0.1), cam, settings=NO_ERT, backend=backend)
    image = result.image
    assert np.all(np.isfinite(image))
    inside = 1 - 0.9**7
    # The view's right is -y and its up +z: columns sit at y = 1, 0, -1 and rows at z = 1, 0, -1.
    np.testing.assert_allclose(image[0, 0, 3], inside, rtol=3e-4)
    np.testing.assert_allclose(image[1, 1, 3], inside, rtol=3e-4)  # along the edge y = z = 0
    np.testing.assert_allclose(image[0, 1, 3], inside, rtol=3e-4)  # along the face y = 0
    np.testing.assert_allclose(image[1, 0, 3], inside, rtol=3e-4)  # along the face z = 0
    assert np.all(image[:, 2] == 0) and np.all(image[2, :] == 0)  # just outside


@pytest.mark.parametrize("backend", BACKENDS)
def test_camera_inside_the_volume(backend):
    """Fly-through: each ray integrates from the eye to the wall it exits through."""
    n = 21
    vol = Volume(np.zeros((n, n, n), np.float32), (1, 1, 1))
    eye = np.array([10.0, 10.0, 10.0])
    cam = Camera(tuple(eye), (10.0, 10.0, 20.0), (0, -1, 0), 9, 9, "perspective", fov_y_deg=90)
    image = render(vol, flat_tf(0.05), cam, settings=RenderSettings(0.25, 1.0), backend=backend).image
    _, d = cam.rays()
    # Distance from the centre of the cube to its boundary along d: 10 / max|d_i|.
    dist = 10.0 / np.abs(d).max(-1)
    np.testing.assert_allclose(image[..., 3], 1 - 0.95**dist, rtol=5e-4)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_in_the_volume_is_refused(backend, bad):
    data = np.zeros((5, 5, 5), np.float32)
    data[2, 3, 4] = bad
    with pytest.raises(VolumeError, match=r"NaN or Inf.*\(2, 3, 4\)"):
        render(Volume(data, (1, 1, 1)), flat_tf(0.5), orbit_camera(Volume(data, (1, 1, 1))), settings=NO_ERT, backend=backend)


def test_volume_larger_than_the_device_allows_is_refused_before_copying():
    backend = opencl_backend()
    voxels = backend.max_alloc_bytes // 4 + 1
    side = int(np.ceil(voxels ** (1 / 3)))
    huge = np.broadcast_to(np.float32(0), (side, side, side))  # no memory behind it
    assert huge.size > 2**31 or backend.max_alloc_bytes < 2**33
    with pytest.raises(RenderError, match="exceeds the largest buffer"):
        OpenCLRayCaster(Volume(huge, (1, 1, 1)))


@pytest.mark.slow
def test_more_than_2_31_voxels_are_addressed_with_64_bit_indices():
    """A uint8 volume of 1300^3 > 2^31 voxels: only its last slices, past index 2^31, are bright."""
    side = 1300
    data = np.zeros((side, side, side), np.uint8)
    data[-6:] = 255
    assert (side - 6) * side * side > 2**31
    vol = Volume(data, (1, 1, 1))
    tf = TransferFunction([0, 100, 255], [[1, 1, 1, 0], [1, 1, 1, 0], [1, 0, 0, 1]])
    cam = Camera((649.5, 649.5, -10.0), (649.5, 649.5, 0.0), (0, -1, 0), 8, 8, "orthographic", ortho_height_mm=1200.0)
    image = render(vol, tf, cam, settings=RenderSettings(1.0)).image
    assert image[..., 3].min() > 0.99  # every ray reached the far slices
    np.testing.assert_allclose(image[..., 0], image[..., 3], rtol=1e-6)


# -- building blocks -------------------------------------------------------------


def test_transfer_function_opacity_correction_and_validation():
    tf = TransferFunction([0, 10], [[1, 1, 1, 0.5], [1, 1, 1, 0.5]], unit_length_mm=2.0)
    # Two half steps equal one full step.
    half = tf.opacity_for_length(0.5, 1.0)
    assert 1 - (1 - half) ** 2 == pytest.approx(0.5)
    assert tf.opacity_for_length(1.0, 1e-9) == 1.0
    assert tf.opacity_for_length(1.0, 0.0) == 0.0
    assert tf.opacity_for_length(0.0, 1e9) == 0.0
    assert tf.opacity_for_length(1e-12, 1e-6) == pytest.approx(5e-19, rel=1e-6)  # no cancellation
    with pytest.raises(TransferFunctionError, match="increase strictly"):
        TransferFunction([0, 0], [[0, 0, 0, 0]] * 2)
    with pytest.raises(TransferFunctionError, match=r"\[0, 1\]"):
        TransferFunction([0, 1], [[0, 0, 0, 2]] * 2)
    with pytest.raises(TransferFunctionError, match="unknown transfer function preset 'nope'"):
        transfer_function_preset("nope")


def test_transfer_function_opacity_range_is_exact():
    tf = colon_transfer_function("colon-biopsy")
    rng = np.random.default_rng(4)
    lo = rng.uniform(-1100, 3100, 200)
    hi = lo + rng.uniform(0, 800, 200)
    amin, amax = tf.opacity_range(lo, hi)
    for a, b, mn, mx in zip(lo, hi, amin, amax):
        dense = tf(np.linspace(a, b, 20001))[:, 3]
        assert mn <= dense.min() + 1e-12 and mx >= dense.max() - 1e-12
        assert mn >= dense.min() - 1e-3 and mx <= dense.max() + 1e-3


def test_camera_rays_and_errors():
    cam = Camera((0.0, -100.0, 0.0), (0.0, 0.0, 0.0), (0, 0, 1), 5, 3, "perspective", fov_y_deg=60)
    o, d = cam.rays()
    assert o.shape == d.shape == (3, 5, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    assert d[0, 2, 2] > 0 and d[2, 2, 2] < 0  # top row looks up (superior)
    assert d[1, 4, 0] > 0  # right column looks to the viewer's right: patient left (+x) from the front
    ortho = Camera((0.0, -100.0, 0.0), (0.0, 0.0, 0.0), (0, 0, 1), 4, 4, "orthographic", ortho_height_mm=10)
    o, d = ortho.rays()
    np.testing.assert_allclose(d, np.broadcast_to([0, 1, 0], d.shape))
    assert np.ptp(o[..., 2]) == pytest.approx(7.5)
    with pytest.raises(CameraError, match="parallel"):
        Camera((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0, 0, 1))
    with pytest.raises(CameraError, match="differ"):
        Camera((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(CameraError, match="1x1"):
        Camera((0.0, -1.0, 0.0), (0.0, 0.0, 0.0), width=0)


def test_orbit_camera_centres_the_volume():
    vol = Volume(np.zeros((10, 20, 30), np.float32), (2.0, 1.0, 0.5), (100.0, -50.0, 20.0))
    for az, el in ((0, 0), (90, 0), (45, 89.9), (0, -90)):
        cam = orbit_camera(vol, azimuth_deg=az, elevation_deg=el, zoom=1.0, size=(32, 32))
        forward, right, up = cam.basis()
        np.testing.assert_allclose(cam.look_at_lps_mm, vol.index_to_lps(np.array([4.5, 9.5, 14.5])), atol=1e-9)
        assert abs(forward @ up) < 1e-9
    front = orbit_camera(vol, azimuth_deg=0, elevation_deg=0)
    assert front.position_lps_mm[1] < front.look_at_lps_mm[1]  # anterior (-y in LPS) of the volume


def test_unknown_backend_and_bad_settings():
    vol = Volume(np.zeros((3, 3, 3), np.float32), (1, 1, 1))
    with pytest.raises(RenderError, match="backend"):
        render(vol, flat_tf(0.1), orbit_camera(vol), backend="vulkan")
    with pytest.raises(RenderError, match="step_voxels"):
        RenderSettings(step_voxels=0)
    with pytest.raises(RenderError, match="ert_threshold"):
        RenderSettings(ert_threshold=1.5)


def test_opencl_device_choice_errors(monkeypatch):
    import pyopencl as cl

    with pytest.raises(OpenCLUnavailableError, match="matches no device"):
        opencl_backend.__wrapped__("no-such-device-name")
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(OpenCLUnavailableError, match="no OpenCL device found"):
        opencl_backend.__wrapped__(None)


def test_a_device_whose_compiler_fails_is_passed_over(monkeypatch):
    """A PoCL whose LLVM predates the CPU lists a device that cannot build: the next one is used."""
    import pyopencl as cl
    from latticecad.rendering import _backend as backend_module

    working = opencl_backend.__wrapped__(None).device

    class BrokenDevice:
        name, type, platform = "broken-pocl", cl.device_type.CPU, working.platform

    broken = BrokenDevice()

    class Platform:
        def get_devices(self):
            return [broken, working]

    real_context = cl.Context
    monkeypatch.setattr(cl, "get_platforms", lambda: [Platform()])
    monkeypatch.setattr(cl, "Context", lambda devices: "broken" if devices[0] is broken else real_context(devices))
    real_problem = backend_module._build_problem
    monkeypatch.setattr(backend_module, "_build_problem",
                        lambda cl_, ctx: "error: unknown target CPU 'generic'" if ctx == "broken" else real_problem(cl_, ctx))  # fmt: skip
    assert opencl_backend.__wrapped__("cpu" if working.type & cl.device_type.CPU else None).device is working
    # Only the broken one: the error names it, its compiler's complaint and the fix.
    monkeypatch.setattr(Platform, "get_devices", lambda self: [broken])
    with pytest.raises(OpenCLUnavailableError, match=r"broken-pocl.*unknown target CPU 'generic'.*pocl-opencl-icd"):
        opencl_backend.__wrapped__(None)


def test_reference_and_opencl_count_the_same_samples_without_ess():
    vol = _engine_crop()
    tf = TransferFunction([0, 100, 255], [[1, 1, 1, 0], [1, 1, 1, 0.05], [1, 1, 1, 0.3]])
    cam = orbit_camera(vol, azimuth_deg=10, elevation_deg=10, zoom=1.0, size=(24, 24))
    settings = RenderSettings(1.0, 1.0, ess_block=0)
    assert render(vol, tf, cam, settings=settings, backend="opencl").stats["samples"] == pytest.approx(
        render(vol, tf, cam, settings=settings, backend="reference").stats["samples"], rel=1e-3
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_camera_looking_away_gives_an_empty_image(backend):
    vol = Volume(np.ones((6, 6, 6), np.float32), (1, 1, 1))
    cam = Camera((2.5, 2.5, -10.0), (2.5, 2.5, -20.0), (0, 1, 0), 8, 8)  # volume behind the eye
    result = render(vol, flat_tf(1.0), cam, settings=NO_ERT, backend=backend)
    assert np.all(result.image == 0) and result.stats["samples"] == 0


def test_single_pixel_image_and_png_edge_cases(tmp_path):
    from latticecad.rendering import save_png

    vol = Volume(np.ones((6, 6, 6), np.float32), (1, 1, 1))
    cam = Camera((2.5, 2.5, -10.0), (2.5, 2.5, 2.5), (0, 1, 0), 1, 1, "orthographic", ortho_height_mm=1.0)
    image = render(vol, flat_tf(0.5), cam, settings=NO_ERT).image
    assert image.shape == (1, 1, 4) and image[0, 0, 3] == pytest.approx(1 - 0.5**5, rel=3e-4)
    assert save_png(image, tmp_path / "one.png").stat().st_size > 0
    with pytest.raises(ValueError, match="empty image"):
        save_png(np.zeros((0, 4, 4), np.float32), tmp_path / "empty.png")
    with pytest.raises(ValueError, match=r"\(H, W, 4\)"):
        save_png(np.zeros((4, 4), np.float32), tmp_path / "flat.png")
    assert not (tmp_path / "empty.png").exists()


def test_one_backend_switch_with_auto_falling_back_to_the_reference(monkeypatch, caplog):
    from latticecad.rendering import _backend as backend_module
    from latticecad.rendering._backend import OpenCLUnavailableError, resolve_backend

    assert resolve_backend("opencl") == "opencl" and resolve_backend("reference") == "reference"
    assert resolve_backend("auto") == "opencl"  # PoCL here and in CI
    with pytest.raises(RenderError, match="'auto', 'opencl', 'reference'.*got 'vulkan'"):
        resolve_backend("vulkan")
    # No device: "auto" renders with the float64 reference (said in the log), "opencl" says why it cannot.
    def no_device(preference=None):
        raise OpenCLUnavailableError("no OpenCL device found (a test)")

    monkeypatch.setattr(backend_module, "opencl_backend", no_device)
    backend_module._say_fallback_once.cache_clear()
    vol = Volume(np.linspace(-10, 10, 6**3, dtype=np.float32).reshape(6, 6, 6), (1, 1, 1))
    tf, cam = flat_tf(0.3), orbit_camera(vol, size=(8, 8))
    with caplog.at_level("WARNING", logger="latticecad.rendering"):
        auto = render(vol, tf, cam, backend="auto")
    assert "float64 reference" in caplog.text
    np.testing.assert_array_equal(auto.image, render(vol, tf, cam, backend="reference").image)
    backend_module._say_fallback_once.cache_clear()


def test_kernel_arguments_are_filled_by_name_from_the_kernel_signature():
    """The OpenCL C signature is the one declaration of an argument block: the host names each argument
    and a missing or misspelt name is an error that names it (positional lists drifted out of step)."""
    import pyopencl as cl

    from latticecad.rendering._backend import build_program, set_kernel_arguments
    from latticecad.rendering.renderers._raycaster import PARAMETER_DEFINES

    backend = opencl_backend()
    program = build_program(backend, "raycast.cl", {"VOXEL_T": "float", **PARAMETER_DEFINES})
    kernel = cl.Kernel(program, "raycast")
    buffer = cl.Buffer(backend.context, cl.mem_flags.READ_WRITE, size=64)
    values = dict(vol=buffer, nx=2, ny=2, nz=2, gradients=buffer, tf=buffer, tf_n=2, pre=buffer, pre_n=2,
                  brick_skip=buffer, bnx=1, bny=1, bnz=1, brick=8, P=buffer, tile_span=buffer, tiles_x=1, light=buffer, width=1,
                  height=1, image=buffer,
                  sample_count=buffer)  # fmt: skip
    set_kernel_arguments(kernel, **values)  # every name, in any order
    with pytest.raises(RenderError, match=r"missing \['width'\], not in its signature \['widht'\]"):
        set_kernel_arguments(kernel, **{("widht" if k == "width" else k): v for k, v in values.items()})


# -- the gradient volume (shading from gradients computed once per volume) ------


@pytest.mark.parametrize("dtype", [np.int16, np.uint8, np.float32])
@pytest.mark.parametrize("shape", [(7, 9, 11), (1, 1, 1), (1, 5, 6), (4, 1, 3)])
def test_the_gradient_volume_kernel_packs_exactly_as_the_reference(dtype, shape):
    import pyopencl as cl

    from latticecad.rendering._backend import upload_volume
    from latticecad.rendering.renderers._gradients import build_gradient_volume, encode_gradients_reference

    rng = np.random.default_rng(3)
    data = rng.normal(100, 300, shape).clip(0, 255 if dtype == np.uint8 else None).astype(dtype)
    backend = opencl_backend()
    packed = np.empty((*shape, 4), np.int8)
    cl.enqueue_copy(backend.queue, packed, build_gradient_volume(upload_volume(data, backend), backend))
    np.testing.assert_array_equal(packed, encode_gradients_reference(data))


def test_packed_gradients_keep_the_central_differences_to_1_4_percent_and_zero_exactly():
    from latticecad.rendering.renderers._gradients import decode_gradients, encode_gradients_reference, voxel_central_differences

    rng = np.random.default_rng(4)
    for scale in (1e-20, 1.0, 3e3, 1e30):  # tiny and huge values keep their relative precision
        data = rng.normal(0, scale, (6, 7, 8))
        exact = voxel_central_differences(data)
        decoded = decode_gradients(encode_gradients_reference(data))
        error = np.linalg.norm(decoded - exact, axis=-1) / np.linalg.norm(exact, axis=-1)
        assert error.max() < 0.014, scale
    constant = encode_gradients_reference(np.full((3, 4, 5), 7.0))
    assert (constant[..., :3] == 0).all() and (constant[..., 3] == -128).all()
    assert (decode_gradients(constant) == 0).all()


def test_interpolated_voxel_differences_are_the_on_the_fly_gradient():
    """Trilinear interpolation is linear in the voxels: interpolating f[i+1] - f[i-1] (clamped) gives the
    central difference of the trilinear field one voxel either side, everywhere inside the box rays sample
    (the border voxels included; float64)."""
    from latticecad.rendering._sampling import trilinear
    from latticecad.rendering.renderers._gradients import voxel_central_differences

    rng = np.random.default_rng(5)
    data = rng.normal(0, 1, (5, 6, 7))
    differences = voxel_central_differences(data)
    points = rng.uniform(0.0, 1.0, (400, 3)) * (np.array(data.shape[::-1]) - 1)  # (x, y, z): where rays sample
    points[:40] = np.round(points[:40])  # voxel centres, the border ones included
    interpolated = np.stack([trilinear(differences[..., a], points) for a in range(3)], axis=-1)
    on_the_fly = np.stack([trilinear(data, points + e) - trilinear(data, points - e) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(interpolated, on_the_fly, atol=1e-12)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_shading_from_the_gradient_volume_matches_the_reference(projection):
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, zoom=1.1, size=(64, 48), projection=projection)
    caster = OpenCLRayCaster(vol)
    settings = RenderSettings(0.5, 0.99, ShadingModel(), gradients="volume")
    ref = render(vol, tf, cam, settings=settings, backend="reference").image
    fast = caster.render(tf, cam, settings)
    assert fast.stats["gradients"] == "volume" and fast.stats["gradient_volume_bytes"] == 4 * vol.data.size
    on_the_fly = caster.render(tf, cam, RenderSettings(0.5, 0.99, ShadingModel(), gradients="on_the_fly"))
    assert on_the_fly.stats["gradients"] == "on_the_fly" and on_the_fly.stats["gradient_volume_bytes"] == 0
    # Packing turns normals by under a degree: well under one 8-bit level almost everywhere.
    diff = np.abs(fast.image - ref)
    assert np.quantile(diff, 0.999) < 3e-3 and diff.max() < 2e-2
    assert np.abs(fast.image - on_the_fly.image).max() < 2e-2


def test_the_gradient_volume_is_built_only_for_shaded_renders_and_can_be_released():
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, size=(16, 16))
    caster = OpenCLRayCaster(vol)
    plain = caster.render(tf, cam, RenderSettings(gradients="volume"))  # unshaded: no gradients at all
    assert plain.stats["gradients"] is None and caster._gradient_volume is None
    assert caster.gradient_source(RenderSettings(shading=ShadingModel())) == "volume"  # auto: it fits
    first = caster.render(tf, cam, RenderSettings(shading=ShadingModel()))
    assert caster._gradient_volume is not None
    caster.release_gradients()
    assert caster._gradient_volume is None
    again = caster.render(tf, cam, RenderSettings(shading=ShadingModel()))
    np.testing.assert_array_equal(first.image, again.image)
    with pytest.raises(RenderError, match="gradients must be one of"):
        RenderSettings(gradients="precomputed")


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 7, 9), (6, 6, 6)])
def test_gradient_volume_shading_of_constant_volumes_is_finite_and_as_the_reference(shape):
    vol = Volume(np.full(shape, 3.0, np.float32), (2.0, 1.0, 1.0))
    cx, cy = (shape[2] - 1) / 2, (shape[1] - 1) / 2
    cam = Camera((cx, cy, -40.0), (cx, cy, 0.0), (0, -1, 0), 3, 3, "orthographic", ortho_height_mm=0.4)
    settings = RenderSettings(0.5, 1.0, ShadingModel(), gradients="volume")
    fast = OpenCLRayCaster(vol).render(flat_tf(0.2), cam, settings).image
    ref = render(vol, flat_tf(0.2), cam, settings=settings, backend="reference").image
    assert np.all(np.isfinite(fast))
    np.testing.assert_allclose(fast, ref, atol=1e-5)


@pytest.mark.parametrize("shininess", [0.0, 1.0, 24.0, 500.0])
def test_specular_by_look_up_matches_pow_at_every_shininess(shininess):
    """The kernel reads c ** shininess from a 1024-entry table (pow was half of a shaded sample's cost);
    against the reference's pow it stays within a fraction of an 8-bit level, 0 ** 0 = 1 included."""
    vol = _engine_crop()
    tf = transfer_function_preset("engine")
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, zoom=1.1, size=(48, 40))
    model = ShadingModel(specular=0.6, shininess=shininess)
    settings = RenderSettings(0.5, 0.99, model, gradients="on_the_fly")
    ref = render(vol, tf, cam, settings=settings, backend="reference").image
    fast = render(vol, tf, cam, settings=settings, backend="opencl").image
    assert np.all(np.isfinite(fast)) and ref[..., 3].max() > 0.9
    assert np.quantile(np.abs(fast - ref), 0.999) < 2e-3


# -- pre-integrated classification ---------------------------------------------


def _thin_shell() -> TransferFunction:
    """Opaque only in a 60-unit band: the transfer-function feature post-classification steps over."""
    return TransferFunction([0, 120, 150, 180, 255], [[0, 0, 0, 0], [1, 0.8, 0.6, 0], [1, 0.9, 0.8, 0.9],
                                                      [1, 0.8, 0.6, 0], [1, 1, 1, 0]], name="thin shell")  # fmt: skip


def test_a_constant_segment_integrates_to_the_post_classified_sample():
    from latticecad.rendering._preintegration import preintegration_table, segment_integral

    tf = transfer_function_preset("engine")
    values = np.linspace(-20.0, 300.0, 57)
    for length in (1e-4, 0.5, 3.0):
        seg = segment_integral(tf, values, values, length)
        rgba = tf(values)
        alpha = tf.opacity_for_length(rgba[:, 3], length)
        np.testing.assert_allclose(seg[:, 3], alpha, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(seg[:, :3], rgba[:, :3] * alpha[:, None], rtol=1e-9, atol=1e-15)
    lo, hi, table = preintegration_table(tf, 0.5, size=16)
    assert table.shape == (16, 16, 4) and table.dtype == np.float32 and (lo, hi) == (tf.scalars[0], tf.scalars[-1])
    assert np.all(table[..., :3] <= table[..., 3:] + 1e-6)  # premultiplied: colour never above opacity
    with pytest.raises(RenderError, match="step_mm must be positive"):
        preintegration_table(tf, 0.0)


def test_pre_integration_keeps_a_thin_transfer_function_feature_at_a_large_step():
    """A ramp volume seen through a thin opaque band: at 2 voxels a step the midpoint sample jumps over the
    band on most rays; the pre-integrated segment integrates across it (both against a 0.05-voxel truth)."""
    x = np.linspace(0.0, 255.0, 24)
    data = np.broadcast_to(x[None, None, :] + 3.0 * np.arange(9)[:, None, None], (9, 9, 24)).astype(np.float32)
    vol = Volume(np.ascontiguousarray(data), (1.0, 1.0, 1.0))
    cam = Camera((-10.0, 4.0, 4.0), (23.0, 4.1, 4.2), (0, 0, 1), 8, 8, "orthographic", ortho_height_mm=7.0)
    truth = render(vol, _thin_shell(), cam, settings=RenderSettings(0.05, 1.0), backend="reference").image
    errors = {}
    for classification in ("post", "pre"):
        image = render(vol, _thin_shell(), cam, settings=RenderSettings(2.0, 1.0, classification=classification),
                       backend="reference").image  # fmt: skip
        errors[classification] = float(np.sqrt(np.mean((image - truth) ** 2)))
    assert errors["pre"] < 0.2 * errors["post"], errors


@pytest.mark.parametrize("shading", [None, ShadingModel()])
@pytest.mark.parametrize("tf_name", ["engine", "thin shell"])
def test_the_pre_integrated_kernel_matches_the_reference(shading, tf_name):
    vol = _engine_crop()
    tf = transfer_function_preset("engine") if tf_name == "engine" else _thin_shell()
    cam = orbit_camera(vol, azimuth_deg=35, elevation_deg=25, zoom=1.1, size=(48, 40))
    settings = RenderSettings(1.0, 0.99, shading, classification="pre", gradients="on_the_fly")
    ref = render(vol, tf, cam, settings=settings, backend="reference").image
    caster = OpenCLRayCaster(vol)
    fast = caster.render(tf, cam, settings)
    assert fast.stats["classification"] == "pre" and ref[..., 3].max() > 0.5
    # The kernel interpolates a 512 x 512 table of the reference's integral.
    diff = np.abs(fast.image - ref)
    assert np.sqrt(np.mean(diff**2)) < 3e-3 and np.quantile(diff, 0.999) < 5e-2
    # Empty-space skipping still changes nothing.
    no_ess = caster.render(tf, cam, RenderSettings(1.0, 0.99, shading, ess_block=0, classification="pre",
                                                   gradients="on_the_fly"))  # fmt: skip
    always = caster.render(tf, cam, RenderSettings(1.0, 0.99, shading, classification="pre", gradients="on_the_fly",
                                                   skip_empty="always"))  # fmt: skip
    assert always.stats["bricks"]["skipped"]
    assert np.abs(always.image - fast.image).max() < 1e-5
    assert np.abs(no_ess.image - fast.image).max() < 1e-5


@pytest.mark.parametrize("backend", BACKENDS)
def test_pre_integration_at_the_extremes(backend):
    vol = Volume(np.full((5, 6, 7), 3.0, np.float32), (2.0, 1.0, 1.0))
    cam = Camera((3.0, 2.5, -40.0), (3.0, 2.5, 0.0), (0, -1, 0), 3, 3, "orthographic", ortho_height_mm=0.4)
    for step in (0.01, 0.5, 4.0):  # a constant volume: the same slab as post-classification
        pre = render(vol, flat_tf(0.2), cam, settings=RenderSettings(step, 1.0, classification="pre"), backend=backend)
        np.testing.assert_allclose(pre.image[..., 3], 1 - 0.8**8.0, rtol=3e-4)
    empty = render(vol, flat_tf(0.0), cam, settings=RenderSettings(0.5, 1.0, classification="pre"), backend=backend)
    assert np.all(empty.image == 0)
    opaque = render(vol, flat_tf(1.0), cam, settings=RenderSettings(0.5, 0.99, classification="pre"), backend=backend)
    np.testing.assert_allclose(opaque.image[..., 3], 1.0)
    single = Volume(np.full((1, 1, 1), 3.0, np.float32), (1.0, 1.0, 1.0))
    one = Camera((0.0, 0.0, -10.0), (0.0, 0.0, 0.0), (0, -1, 0), 2, 2, "orthographic", ortho_height_mm=0.4)
    image = render(single, flat_tf(0.2), one, settings=RenderSettings(0.5, 1.0, classification="pre"), backend=backend)
    assert np.all(np.isfinite(image.image))
    with pytest.raises(RenderError, match="classification must be one of"):
        RenderSettings(classification="preintegrated")


# -- the step from an error target ---------------------------------------------


def _blob_scene(size=(64, 64)):
    """A smooth blob whose thin transfer-function band needs small steps (errors fall with the step)."""
    z, y, x = np.indices((40, 40, 40), dtype=np.float64)
    r = np.sqrt((x - 19.5) ** 2 + (y - 19.5) ** 2 + ((z - 19.5) * 1.3) ** 2)
    vol = Volume((100.0 * np.exp(-((r / 12.0) ** 2))).astype(np.float32), (1.0, 0.8, 0.8))
    tf = TransferFunction([0, 40, 45, 50, 100], [[0, 0, 0, 0], [1, 0.5, 0.2, 0], [1, 0.8, 0.4, 0.6],
                                                 [1, 0.5, 0.2, 0], [1, 1, 1, 0.05]])  # fmt: skip
    return vol, tf, orbit_camera(vol, azimuth_deg=30, elevation_deg=20, size=size)


def _rgb_error(image, fine):
    return float(np.sqrt(np.mean((image[..., :3].astype(np.float64) - fine[..., :3]) ** 2)))


@pytest.mark.parametrize("classification", ["post", "pre"])
def test_the_step_follows_from_the_error_target(classification):
    from latticecad.rendering import step_for_error

    vol, tf, cam = _blob_scene(size=(160, 120))
    settings = RenderSettings(classification=classification)
    caster = OpenCLRayCaster(vol)
    choices = [step_for_error(vol, tf, cam, max_error=e, settings=settings, caster=caster, preview_pixels=48)
               for e in (0.05, 0.01, 0.002)]  # fmt: skip
    steps = [c.step_voxels for c in choices]
    assert steps == sorted(steps, reverse=True) and steps[0] > steps[-1]  # a tighter target, a smaller step
    assert choices[0].preview_size == (48, 36)
    fine = caster.render(tf, cam, RenderSettings(0.03125, classification=classification)).image
    for c in choices:
        assert c.met and c.error <= c.max_error
        # The preview's error is the full image's: the same rays, fewer of them.
        full = _rgb_error(caster.render(tf, cam, RenderSettings(c.step_voxels, classification=classification)).image, fine)
        assert full <= 1.3 * c.max_error, (c.step_voxels, full)
        # The next larger step would not have met it (the choice is the largest that does).
        larger = [e for s, e in c.errors if s > c.step_voxels]
        assert not larger or larger[-1] > c.max_error


def test_step_choice_at_the_extremes():
    from latticecad.rendering import step_for_error

    vol, tf, cam = _blob_scene(size=(32, 32))
    # A target no step reaches: the finest step, and it says so.
    hard = step_for_error(vol, tf, cam, max_error=1e-9)
    assert not hard.met and hard.step_voxels == 0.125 and hard.error > 1e-9
    # Nothing visible (opacity 0 everywhere), or a constant volume inside an opaque band: every step is exact.
    clear = TransferFunction([0, 100], [[1, 1, 1, 0], [1, 1, 1, 0]])
    assert step_for_error(vol, clear, cam, max_error=1e-6).step_voxels == 4.0
    constant = Volume(np.full((8, 8, 8), 50.0, np.float32), (1, 1, 1))
    opaque = TransferFunction([0, 100], [[1, 0.5, 0.2, 1.0], [1, 0.5, 0.2, 1.0]])
    choice = step_for_error(constant, opaque, orbit_camera(constant, size=(16, 16)), max_error=1e-4, backend="reference")
    assert choice.met and choice.step_voxels == 4.0 and choice.error < 1e-6
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(RenderError, match="max_error must be a positive finite"):
            step_for_error(vol, tf, cam, max_error=bad)
    with pytest.raises(RenderError, match="steps must be positive"):
        step_for_error(vol, tf, cam, max_error=0.01, steps=(1.0, 0.0))
