"""Self-shadowed particles by half-angle slicing (§3.1.2) against their float64 definition."""

from __future__ import annotations

import numpy as np
import pytest

from latticecad.pipeline.cli import main
from latticecad.rendering import Camera, Particles, render_particles
from latticecad.rendering._lighting import DirectionalLight, PointLight
from latticecad.rendering.errors import RenderError
from latticecad.rendering.renderers import render_particles_reference
from latticecad.synthetic_phantoms import smoke_plume
from latticecad.synthetic_phantoms.errors import PhantomError


def _camera(centre, size=20, height_mm=140.0):
    centre = np.asarray(centre, dtype=np.float64)
    return Camera(tuple(centre + [0.0, -250.0, 0.0]), tuple(centre), (0.0, 0.0, 1.0), size, size, "orthographic",
                  ortho_height_mm=height_mm)  # fmt: skip


def _rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


@pytest.mark.parametrize("light_angles, order", [((60.0, 30.0), "front to back"), ((200.0, 20.0), "back to front")])
def test_half_angle_slicing_converges_to_the_float64_reference(light_angles, order):
    plume = smoke_plume(1, n=60)
    camera = _camera(plume.positions_lps_mm.mean(0))
    light = DirectionalLight.from_angles(*light_angles)
    reference = render_particles_reference(plume, camera, light).image
    one = render_particles(plume, camera, light, slabs=1)
    many = render_particles(plume, camera, light, slabs=32)
    assert many.stats["order"] == order
    assert reference[..., 3].max() > 0.5  # the plume is in view and dense
    # Within a slab particles do not shadow each other: one slab is far off, 32 close.
    assert _rmse(many.image, reference) < 0.03
    assert _rmse(many.image, reference) < 0.6 * _rmse(one.image, reference)
    # Opacity has no lighting in it: the same for any slab count, and the reference's.
    assert np.abs(many.image[..., 3] - one.image[..., 3]).max() < 1e-6
    assert np.abs(many.image[..., 3] - reference[..., 3]).max() < 0.02


def test_a_particle_between_the_light_and_another_shadows_it():
    light = DirectionalLight((1.0, 0.0, 0.0))  # travelling along +L (towards the patient's left)
    lit_one = Particles(np.array([[10.0, 0.0, 0.0]]), radius_mm=3.0, density=0.3)
    # The blocker sits on the light's way to it, outside the camera's view (x in -20 .. 20 mm).
    shaded = Particles(np.array([[10.0, 0.0, 0.0], [-45.0, 0.0, 0.0]]), radius_mm=[3.0, 6.0], density=[0.3, 2.0])
    camera = Camera((0.0, -200.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40, 40, "orthographic", ortho_height_mm=40.0)
    block = (slice(19, 21), slice(29, 31))  # the pixels around (10, 0, 0)
    for render in (lambda p: render_particles(p, camera, light, slabs=16), lambda p: render_particles_reference(p, camera, light)):
        alone, behind = render(lit_one).image[block].mean((0, 1)), render(shaded).image[block].mean((0, 1))
        assert behind[0] < 0.6 * alone[0]
        assert behind[3] == pytest.approx(alone[3], abs=1e-3)  # the blocker is out of view


def test_one_particle_has_its_exact_opacity_and_no_light_from_nothing():
    particle = Particles(np.zeros((1, 3)), radius_mm=4.0, density=0.25)
    camera = Camera((0.0, -100.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 21, 21, "orthographic", ortho_height_mm=21.0)
    image = render_particles(particle, camera, DirectionalLight((0.0, 1.0, 0.0))).image
    assert image[10, 10, 3] == pytest.approx(1.0 - np.exp(-0.25 * np.sqrt(np.pi) * 4.0), abs=1e-6)
    assert render_particles(Particles(np.zeros((1, 3)), density=0.0), camera, DirectionalLight((0, 1, 0))).image.max() == 0
    assert render_particles(Particles(np.zeros((0, 3))), camera, DirectionalLight((0, 1, 0))).image.max() == 0
    # Extremes: a huge density is opaque and finite; a particle far under a pixel leaves no NaN.
    dense = render_particles(Particles(np.zeros((1, 3)), radius_mm=4.0, density=1e6), camera, DirectionalLight((0, 1, 0)))
    assert dense.image[10, 10, 3] == pytest.approx(1.0) and np.all(np.isfinite(dense.image))
    tiny = render_particles(Particles(np.zeros((1, 3)), radius_mm=1e-4, density=1.0), camera, DirectionalLight((0, 1, 0)))
    assert np.all(np.isfinite(tiny.image)) and np.all(tiny.image >= 0)


def test_the_smoke_plume_is_seeded_and_rises():
    a, b, c = smoke_plume(3, n=500), smoke_plume(3, n=500), smoke_plume(4, n=500)
    assert a.positions_lps_mm.tobytes() == b.positions_lps_mm.tobytes()
    assert a.positions_lps_mm.tobytes() != c.positions_lps_mm.tobytes()
    z = a.positions_lps_mm[:, 2]
    assert z.min() >= 0 and z.max() <= 120.0
    high, low = z > 80, z < 20
    assert a.radius_mm[high].mean() > a.radius_mm[low].mean() and a.density[high].mean() < a.density[low].mean()
    with pytest.raises(PhantomError, match="radius_mm"):
        smoke_plume(0, radius_mm=0.0)


def test_bad_particles_and_options_are_refused_clearly():
    with pytest.raises(RenderError, match=r"\(n, 3\)"):
        Particles(np.zeros((4, 2)))
    with pytest.raises(RenderError, match="particle 1 is not"):
        Particles(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(RenderError, match="one per particle"):
        Particles(np.zeros((3, 3)), radius_mm=[1.0, 2.0])
    with pytest.raises(RenderError, match="radii must be positive"):
        Particles(np.zeros((2, 3)), radius_mm=[1.0, -1.0])
    camera = _camera((0.0, 0.0, 0.0))
    with pytest.raises(RenderError, match="DirectionalLight"):
        render_particles(Particles(np.zeros((1, 3))), camera, PointLight((0.0, 0.0, 50.0)))
    with pytest.raises(RenderError, match="slabs"):
        render_particles(Particles(np.zeros((1, 3))), camera, DirectionalLight((0, 0, 1)), slabs=0)


def test_the_command_line_renders_a_point_cloud(tmp_path, capsys):
    plume = smoke_plume(2, n=400)
    cloud = tmp_path / "plume.csv"
    np.savetxt(cloud, np.column_stack([plume.positions_lps_mm, plume.radius_mm, plume.density]), delimiter=",",
               header="x,y,z,radius_mm,density", comments="")  # fmt: skip
    out = tmp_path / "plume.png"
    assert main(["render", str(cloud), "--renderer", "particles", "--size", "48", "48", "--slabs", "16",
                 "--light-azimuth", "60", "--light-elevation", "30", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "particles: 400" in text and "16 slabs" in text and "render: " in text
    import imageio.v3 as iio

    assert iio.imread(out).max() > 50
    npz = tmp_path / "plume.npz"
    np.savez(npz, positions_lps_mm=plume.positions_lps_mm)
    assert main(["render", str(npz), "--renderer", "particles", "--size", "16", "16", "--out", str(tmp_path / "b.png")]) == 0
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["render", str(bad), "--renderer", "particles", "--out", str(tmp_path / "c.png")]) == 1
    assert "columns x, y, z" in capsys.readouterr().err
    assert main(["render", str(cloud), "--slabs", "8", "--out", str(tmp_path / "d.png")]) == 1  # not a particle render
    assert not (tmp_path / "c.png").exists() and not (tmp_path / "d.png").exists()
