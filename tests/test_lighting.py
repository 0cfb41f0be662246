"""Shadows by a lighting volume (single scattering, dissertation §3.2): the kernel against the
float64 reference and against closed forms, at the extremes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from latticecad.rendering import (OpenCLRayCaster, RenderSettings, ShadingModel, Shadows, Volume, orbit_camera,
                                  render_reference, transfer_function_from_points)
from latticecad.rendering._lighting import DirectionalLight, PointLight, light_grid, light_transmittance_reference
from latticecad.rendering.errors import RenderError, VolumeError

ALPHA = 0.1  # opacity per mm of the test medium at value 100
SIGMA = -np.log(1.0 - ALPHA)  # its extinction per mm


def _medium(alpha: float = ALPHA):
    return transfer_function_from_points("medium", [(0, 1, 1, 1, 0), (100, 1, 0.9, 0.8, alpha)])


def _slab_volume():
    """Value 100 on slices z = 10..19 of a 40 x 24 x 24 volume (1 mm voxels), 0 elsewhere."""
    data = np.zeros((40, 24, 24), np.float32)
    data[10:20] = 100
    return Volume(data, (1.0, 1.0, 1.0))


def _ramp_optical_depth() -> float:
    """The slab's optical depth along z: 9 mm at full value plus two 1 mm ramps (opacity linear in value)."""
    u = np.linspace(0.0, 1.0, 200001)
    ramp = np.trapezoid(-np.log(1.0 - ALPHA * u), u)
    return 9 * SIGMA + 2 * ramp


def test_a_slab_casts_its_exact_exp_minus_sigma_l_shadow():
    volume = _slab_volume()
    tf = _medium()
    caster = OpenCLRayCaster(volume)
    shadows = Shadows(DirectionalLight((0.0, 0.0, 1.0)))  # travelling towards superior (+z)
    settings = RenderSettings(shadows=shadows)
    points = np.array([[12.0, 12.0, z] for z in (2.0, 8.0, 14.5, 25.0, 38.0)])
    fast = caster.light_transmittance(tf, settings, points)
    reference = light_transmittance_reference(volume, tf, shadows, points)
    behind = np.exp(-_ramp_optical_depth())
    assert reference[[0, 1]] == pytest.approx(1.0)  # in front of the slab: unlit by nothing
    assert reference[[3, 4]] == pytest.approx(behind, rel=1e-4)
    assert fast[[3, 4]] == pytest.approx(behind, abs=1e-3)  # half floats
    assert fast == pytest.approx(reference, abs=2e-3)
    # Half way through the slab: 4.5 mm at full value and one ramp.
    assert reference[2] == pytest.approx(np.exp(-(_ramp_optical_depth() - 9 * SIGMA) / 2 - 4.5 * SIGMA), rel=1e-3)


def test_light_parallel_to_a_face_lights_the_open_side_fully():
    data = np.zeros((24, 24, 32), np.float32)
    data[:, :12, :] = 100  # a block filling y < 12, its face at y = 11.5 parallel to the light
    volume = Volume(data, (1.0, 1.0, 1.0))
    tf = _medium()
    shadows = Shadows(DirectionalLight((1.0, 0.0, 0.0)))  # along +x, grazing the face
    settings = RenderSettings(shadows=shadows)
    x = np.arange(0.0, 31.5, 3.0)
    inside = np.stack([x, np.full_like(x, 5.0), np.full_like(x, 12.0)], axis=1)
    outside = np.stack([x, np.full_like(x, 18.0), np.full_like(x, 12.0)], axis=1)
    fast = OpenCLRayCaster(volume).light_transmittance(tf, settings, np.concatenate([inside, outside]))
    reference = light_transmittance_reference(volume, tf, shadows, np.concatenate([inside, outside]))
    assert reference[: len(x)] == pytest.approx(np.exp(-SIGMA * x), rel=1e-3)
    assert reference[len(x):] == pytest.approx(1.0)
    assert fast == pytest.approx(reference, abs=3e-3)


def test_a_point_light_inside_a_uniform_medium_falls_off_as_exp_minus_sigma_r():
    volume = Volume(np.full((33, 33, 33), 100, np.float32), (1.0, 1.0, 1.0))
    tf = _medium()
    light = PointLight((16.0, 16.0, 16.0))
    shadows = Shadows(light)
    grid = light_grid(volume, shadows)
    assert grid.mode == "cube" and grid.faces == 6
    rng = np.random.default_rng(3)
    points = rng.uniform(0.0, 32.0, (200, 3))
    r = np.linalg.norm(points - 16.0, axis=1)
    fast = OpenCLRayCaster(volume).light_transmittance(tf, RenderSettings(shadows=shadows), points)
    reference = light_transmittance_reference(volume, tf, shadows, points)
    assert reference == pytest.approx(np.exp(-SIGMA * r), rel=1e-6)
    # (a cell at the box's edge mixes in neighbouring rays that have left the box: up to 0.005 over)
    assert fast == pytest.approx(np.exp(-SIGMA * r), abs=6e-3)


def test_a_point_light_outside_gets_one_frustum_and_far_ones_agree_with_directional_light():
    volume = _slab_volume()
    tf = _medium()
    near = light_grid(volume, Shadows(PointLight((12.0, 12.0, -60.0))))
    assert near.mode == "frustum" and near.faces == 1
    assert light_grid(volume, Shadows(PointLight((12.0, 12.0, 0.0)))).mode == "cube"  # on the box: too wide
    far = Shadows(PointLight((11.5, 11.5, -1e5)))
    points = np.array([[12.0, 12.0, z] for z in (5.0, 15.0, 30.0)])
    t_far = OpenCLRayCaster(volume).light_transmittance(tf, RenderSettings(shadows=far), points)
    t_dir = light_transmittance_reference(volume, tf, Shadows(DirectionalLight((0, 0, 1))), points)
    assert t_far == pytest.approx(t_dir, abs=3e-3)


def _scene():
    z, y, x = np.mgrid[0:32, 0:32, 0:32]
    data = np.zeros((32, 32, 32), np.float32)
    data[((x - 16) ** 2 + (y - 16) ** 2 + (z - 20) ** 2) < 36] = 100
    data[4:8] = 60  # a floor under the ball
    from scipy.ndimage import gaussian_filter

    volume = Volume(gaussian_filter(data, 1.0), (1.0, 1.0, 1.0))
    tf = transfer_function_from_points("scene", [(0, 1, 1, 1, 0), (30, 1, 0.8, 0.6, 0.3), (80, 1, 1, 1, 0.9)])
    return volume, tf, orbit_camera(volume, azimuth_deg=30, elevation_deg=20, size=(40, 40))


@pytest.mark.parametrize("light, shaded", [
    (DirectionalLight.from_angles(0, 80), False),
    (PointLight((16.0, 16.0, 45.0)), False),   # above: a cube (the box subtends too wide an angle)
    (PointLight((200.0, -100.0, 100.0)), False),  # far: a frustum
    (PointLight((16.0, 16.0, 12.0)), False),  # inside, between the ball and the floor
    (DirectionalLight.from_angles(40, 60), True),
])  # fmt: skip
def test_the_shadowed_image_matches_the_float64_reference(light, shaded):
    volume, tf, camera = _scene()
    settings = RenderSettings(shadows=Shadows(light), shading=ShadingModel() if shaded else None)
    fast = OpenCLRayCaster(volume).render(tf, camera, settings)
    reference = render_reference(volume, tf, camera, settings=settings)
    error = fast.image - reference.image
    # At one voxel a cell the lighting volume blurs the light's fall-off through a surface of 0.9
    # opacity a mm (measured: RMS 0.002-0.017); the error shrinks with the spacing.
    assert np.sqrt(np.mean(error**2)) < 0.025
    finer = OpenCLRayCaster(volume).render(tf, camera, replace(settings, shadows=Shadows(light, light_spacing_voxels=0.25)))
    fine_error = finer.image - reference.image
    assert np.sqrt(np.mean(fine_error**2)) < min(0.004, 0.5 * np.sqrt(np.mean(error**2)))
    unshadowed = render_reference(volume, tf, camera, settings=RenderSettings(shading=settings.shading))
    assert np.abs(unshadowed.image - reference.image).max() > 0.2  # the shadow is there to be tested
    assert fast.stats["optical_model"] == settings.optical_model


def test_the_lighting_volume_is_rebuilt_only_when_the_light_or_the_transfer_function_changes():
    volume, tf, camera = _scene()
    caster = OpenCLRayCaster(volume)
    settings = RenderSettings(shadows=Shadows(DirectionalLight.from_angles(0, 60)))
    first = caster.render(tf, camera, settings)
    assert first.stats["lighting"]["built"] and first.stats["lighting"]["bytes"] > 0
    moved = caster.render(tf, orbit_camera(volume, azimuth_deg=90, size=(40, 40)), settings)
    assert not moved.stats["lighting"]["built"]
    relit = caster.render(tf, camera, RenderSettings(shadows=Shadows(DirectionalLight.from_angles(90, 60))))
    assert relit.stats["lighting"]["built"]
    retf = caster.render(_medium(), camera, RenderSettings(shadows=Shadows(DirectionalLight.from_angles(90, 60))))
    assert retf.stats["lighting"]["built"]
    again = caster.render(_medium(), camera, RenderSettings(shadows=Shadows(DirectionalLight.from_angles(90, 60))))
    assert np.array_equal(again.image, retf.image)  # the same bytes every time
    caster.release_lighting()
    assert caster.render(tf, camera, settings).stats["lighting"]["built"]


def test_each_optical_model_computes_only_what_it_needs():
    volume, tf, camera = _scene()
    caster = OpenCLRayCaster(volume)
    plain = caster.render(tf, camera, RenderSettings())
    assert plain.stats["optical_model"] == "emission-absorption"
    assert "lighting" not in plain.stats and plain.stats["gradients"] is None
    shadowed = caster.render(tf, camera, RenderSettings(shadows=Shadows(DirectionalLight((0, 0, -1)))))
    assert shadowed.stats["optical_model"] == "emission-absorption + shadows"
    assert shadowed.stats["gradients"] is None  # no gradients without shading
    both = RenderSettings(shading=ShadingModel(), shadows=Shadows(DirectionalLight((0, 0, -1))))
    assert both.optical_model == "emission-absorption + shading + shadows"


def test_shadows_at_the_extremes_of_opacity():
    volume, _, camera = _scene()
    caster = OpenCLRayCaster(volume)
    light = DirectionalLight.from_angles(0, 80)
    # Opacity 0 everywhere: an empty image, lit or not, and no light is lost.
    clear = transfer_function_from_points("clear", [(0, 1, 1, 1, 0), (100, 1, 1, 1, 0)])
    settings = RenderSettings(shadows=Shadows(light))
    assert caster.render(clear, camera, settings).image.max() == 0
    assert caster.light_transmittance(clear, settings, np.full((4, 3), 16.0)) == pytest.approx(1.0)
    # Opacity 1 wherever anything is: the first sample on a light ray takes all the light, so every
    # point past it is in full shadow; shadows only take light away.
    solid = transfer_function_from_points("solid", [(0, 1, 1, 1, 0), (20, 1, 1, 1, 1), (100, 1, 1, 1, 1)])
    deep = np.array([[16.0, 16.0, 18.0], [10.0, 20.0, 6.0]])
    assert caster.light_transmittance(solid, settings, deep) == pytest.approx(0.0, abs=1e-6)
    no_ambient = RenderSettings(shadows=Shadows(light, ambient=0.0))
    shadowed = caster.render(solid, camera, no_ambient).image
    unshadowed = caster.render(solid, camera, RenderSettings()).image
    assert np.all(np.isfinite(shadowed))
    assert np.array_equal(shadowed[..., 3], unshadowed[..., 3])  # light changes colour, never opacity
    assert np.all(shadowed[..., :3] <= unshadowed[..., :3] + 1e-6) and shadowed[..., :3].sum() < unshadowed[..., :3].sum()


@pytest.mark.parametrize("spacing", [0.1, 16.0])
def test_tiny_and_huge_light_spacings_stay_bounded(spacing):
    volume = _slab_volume()
    tf = _medium()
    shadows = Shadows(DirectionalLight((0.0, 0.0, 1.0)), light_spacing_voxels=spacing)
    t = OpenCLRayCaster(volume).light_transmittance(tf, RenderSettings(shadows=shadows),
                                                    np.array([[12.0, 12.0, z] for z in (2.0, 30.0)]))  # fmt: skip
    assert np.all((t >= 0) & (t <= 1)) and t[0] >= t[1]
    # Far behind the slab the light has crossed all of it, whatever the spacing.
    assert t[1] == pytest.approx(np.exp(-_ramp_optical_depth()), abs=2e-3 if spacing < 1 else 0.05)


def test_constant_and_single_voxel_volumes_render_shadowed():
    tf = _medium()
    for data in (np.full((6, 7, 8), 100, np.float32), np.full((1, 1, 1), 100, np.float32)):
        volume = Volume(data, (1.0, 1.0, 1.0))
        camera = orbit_camera(volume, azimuth_deg=20, elevation_deg=10, size=(16, 16))
        settings = RenderSettings(shadows=Shadows(PointLight((20.0, -20.0, 20.0))))
        fast = OpenCLRayCaster(volume).render(tf, camera, settings).image
        reference = render_reference(volume, tf, camera, settings=settings).image
        assert fast.max() > 0 and np.abs(fast - reference).max() < 0.02


def test_bad_lights_and_volumes_are_refused_clearly():
    with pytest.raises(RenderError, match="zero vector"):
        DirectionalLight((0.0, 0.0, 0.0))
    with pytest.raises(RenderError, match="finite"):
        PointLight((0.0, np.nan, 0.0))
    with pytest.raises(RenderError, match="ambient"):
        Shadows(DirectionalLight((0, 0, 1)), ambient=1.5)
    with pytest.raises(RenderError, match="light_spacing_voxels"):
        Shadows(DirectionalLight((0, 0, 1)), light_spacing_voxels=0.0)
    with pytest.raises(RenderError, match="Shadows"):
        RenderSettings(shadows=DirectionalLight((0, 0, 1)))
    data = np.zeros((4, 4, 4), np.float32)
    data[1, 1, 1] = np.nan
    with pytest.raises(VolumeError, match="finite"):
        render_reference(Volume(data, (1.0, 1.0, 1.0)), _medium(), orbit_camera(Volume(np.zeros((4, 4, 4)), (1, 1, 1)),
                         size=(4, 4)), settings=RenderSettings(shadows=Shadows(DirectionalLight((0, 0, 1)))))  # fmt: skip
    from latticecad.rendering import resample_volume

    lattice = resample_volume(_slab_volume(), "bcc")
    with pytest.raises(RenderError, match="Cartesian"):
        OpenCLRayCaster(lattice).render(_medium(), orbit_camera(_slab_volume(), size=(8, 8)),
                                        RenderSettings(shadows=Shadows(DirectionalLight((0, 0, 1)))))  # fmt: skip


def test_shadows_on_the_plain_path_read_the_light_lane_by_lane():
    """Without empty-space skipping a CPU device casts 16 rays a work-item (raycast_lanes): the same image."""
    volume, tf, camera = _scene()
    settings = RenderSettings(ess_block=0, shadows=Shadows(PointLight((16.0, 16.0, 45.0))))
    lanes = OpenCLRayCaster(volume, simd_lanes=16).render(tf, camera, settings)
    single = OpenCLRayCaster(volume, simd_lanes=1).render(tf, camera, settings)
    assert lanes.stats["simd_lanes"] == 16 and single.stats["simd_lanes"] == 1
    assert np.abs(lanes.image - single.image).max() < 1e-5
    assert lanes.stats["samples"] == single.stats["samples"]
    reference = render_reference(volume, tf, camera, settings=settings)
    assert np.sqrt(np.mean((lanes.image - reference.image) ** 2)) < 0.025


def test_the_hybrid_ray_determination_casts_the_same_shadowed_image():
    volume, tf, camera = _scene()
    caster = OpenCLRayCaster(volume)
    settings = RenderSettings(shadows=Shadows.from_angles(20, 60))
    pure = caster.render(tf, camera, settings).image
    hybrid = caster.render(tf, camera, settings, ray_determination="host").image
    assert pure.max() > 0.1 and np.abs(pure - hybrid).max() < 1e-6
