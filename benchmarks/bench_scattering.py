"""Single scattering by a lighting volume (§3.2): each optical model's time and memory, the shadowed
image's error, and VTK's volumetric-scattering mode as the peer.

For each scene (the engine and a real abdomen CT at 512², step 0.5 voxel, ERT 0.99), in one process:

* ours, each optical model on the same volume, camera and transfer function: emission-absorption,
  + shading, + shadows, + shading + shadows. Shadowed models are timed twice: *camera moved* (the
  lighting volume built before, reused) and *light moved* (its build included). Median of repeats;
  memory: the volume, the gradient volume, the lighting volume;
* the lighting volume's spacing (1 and 2 voxels): build time, memory, and the error it costs;
* the error of each shadowed image against the float64 reference (``render_reference`` with the
  same settings: every sample's light marched to the light in numpy, quarter-voxel steps), RMS and
  maximum over premultiplied RGB, on a smaller image of the same view;
* VTK 9's ``vtkGPUVolumeRayCastMapper`` (OpenGL; Mesa llvmpipe on a machine without a GPU) with
  ``SetVolumetricScatteringBlending(2)`` (its volumetric shadows), shaded, and without (blending 0):
  a timing peer with its own image definition, not the same image.

* half-angle slicing of a smoke plume (§3.1.2, ``render_particles``): time against the slab count at
  the same image size, and the error against the float64 reference on a small plume.

Goal (issue 21): shadows at < 2x the unshadowed render (light volume included when the light moves;
excluded when only the camera moves) and >= 3x VTK's volumetric-scattering mode.

Usage::

    python benchmarks/bench_scattering.py [--size 512] [--error-size 64] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, VTKPeer, load
from latticecad.rendering import (OpenCLRayCaster, RenderSettings, ShadingModel, Shadows, orbit_camera,
                                  render_reference, transfer_function_preset)
from latticecad.rendering._lighting import DirectionalLight

BASE = {"step_voxels": 0.5, "ert_threshold": 0.99, "ess_block": 4}


def image_error(fast: np.ndarray, reference: np.ndarray) -> dict:
    diff = np.abs(fast[..., :3].astype(np.float64) - reference[..., :3])
    return {"rmse": float(np.sqrt(np.mean(diff**2))), "max": float(diff.max())}


def scenes():
    yield "engine", load("engine"), "engine", (35.0, 25.0), (80.0, 50.0)
    yield "abdomen CT", load("ct"), "ct-bone", (30.0, 15.0), (70.0, 45.0)


def vtk_scattering_seconds(volume, tf, cam, light: DirectionalLight, blending: float, step_mm: float,
                           repeats: int) -> float:
    """vtkGPUVolumeRayCastMapper, shaded, one directional light, ``SetVolumetricScatteringBlending(blending)``
    (0: gradient shading only; 2: its volumetric shadows): median seconds, the camera moving each frame."""
    import vtk

    mapper = vtk.vtkGPUVolumeRayCastMapper()
    mapper.SetVolumetricScatteringBlending(blending)
    peer = VTKPeer(volume, tf, cam, ShadingModel(), mapper=mapper, light_direction_lps=light.direction_lps)
    return peer.render(step_mm, repeats, move_camera=True)[1]


def median_render(caster, tf, cam, settings, repeats, *, rebuild: bool):
    """Median seconds of ``repeats`` renders; ``rebuild``: the lighting volume built anew in each (the light moved)."""
    caster.render(tf, cam, settings)  # warm: kernels, bricks, gradient volume, lighting volume
    runs = []
    for _ in range(repeats):
        if rebuild:
            caster.release_lighting()
        runs.append(caster.render(tf, cam, settings))
    return runs[-1], statistics.median(r.render_seconds for r in runs)


def bench_scene(name, volume, preset, view, light_angles, size, error_size, repeats) -> dict:
    tf = transfer_function_preset(preset)
    cam = orbit_camera(volume, azimuth_deg=view[0], elevation_deg=view[1], size=(size, size))
    small = orbit_camera(volume, azimuth_deg=view[0], elevation_deg=view[1], size=(error_size, error_size))
    light = DirectionalLight.from_angles(*light_angles)
    print(f"\n== {name} {volume.shape[::-1]} (x, y, z) {volume.data.dtype}, {preset}, {size}x{size}, "
          f"light from azimuth {light_angles[0]:g}, elevation {light_angles[1]:g}")
    caster = OpenCLRayCaster(volume)
    models = {
        "emission-absorption": RenderSettings(**BASE),
        "+ shading": RenderSettings(**BASE, shading=ShadingModel()),
        "+ shadows": RenderSettings(**BASE, shadows=Shadows(light)),
        "+ shading + shadows": RenderSettings(**BASE, shading=ShadingModel(), shadows=Shadows(light)),
    }
    rows = {}
    for label, settings in models.items():
        result, seconds = median_render(caster, tf, cam, settings, repeats, rebuild=False)
        row = {"optical_model": settings.optical_model, "seconds": seconds, "samples": result.stats["samples"],
               "volume_bytes": int(volume.data.nbytes), "gradient_bytes": result.stats["gradient_volume_bytes"]}
        if settings.shadows is not None:
            _, row["light_moved_seconds"] = median_render(caster, tf, cam, settings, repeats, rebuild=True)
            lighting = caster.render(tf, cam, settings).stats["lighting"]
            row["lighting_bytes"] = lighting["bytes"]
            row["lighting_cells"] = [lighting["faces"], *lighting["cells"]]
            row["lighting_build_seconds"] = lighting["build_seconds"]
            reference = render_reference(volume, tf, small, settings=settings).image
            row["error"] = image_error(caster.render(tf, small, settings).image, reference)
        rows[label] = row
        extra = ""
        if "error" in row:
            extra = (f"  light moved {row['light_moved_seconds'] * 1e3:7.1f} ms  lighting {row['lighting_bytes'] / 2**20:5.1f} "
                     f"MiB  rmse {row['error']['rmse']:.2e}  max {row['error']['max']:.2e}")
        print(f"ours  {label:<22}: {seconds * 1e3:7.1f} ms{extra}")
    # The lighting volume's spacing: memory and build time against error.
    spacing = {}
    plain_shadows = models["+ shadows"]
    reference = render_reference(volume, tf, small, settings=plain_shadows).image
    for voxels in (1.0, 2.0):
        settings = replace(plain_shadows, shadows=Shadows(light, light_spacing_voxels=voxels))
        result, seconds = median_render(caster, tf, cam, settings, repeats, rebuild=True)
        lighting = result.stats["lighting"]
        spacing[f"{voxels:g}"] = {"light_moved_seconds": seconds, "build_seconds": lighting["build_seconds"],
                                  "bytes": lighting["bytes"],
                                  "error": image_error(caster.render(tf, small, settings).image, reference)}
        s = spacing[f"{voxels:g}"]
        print(f"light spacing {voxels:g} voxel: light moved {seconds * 1e3:7.1f} ms (build {s['build_seconds'] * 1e3:.0f} ms), "
              f"{s['bytes'] / 2**20:.1f} MiB, rmse {s['error']['rmse']:.2e}")
    vtk = {}
    try:
        step_mm = BASE["step_voxels"] * min(volume.spacing_mm)
        for label, blending in (("shaded", 0.0), ("volumetric scattering", 2.0)):
            vtk[label] = vtk_scattering_seconds(volume, tf, cam, light, blending, step_mm, repeats)
            print(f"vtk   {label:<22}: {vtk[label] * 1e3:7.1f} ms (vtkGPUVolumeRayCastMapper)")
    except ImportError:
        print("vtk is not installed (pip install vtk): no peer figures")
    plain = rows["emission-absorption"]["seconds"]
    ratios = {
        "shadows_camera_moved_over_unshadowed": rows["+ shadows"]["seconds"] / plain,
        "shadows_light_moved_over_unshadowed": rows["+ shadows"]["light_moved_seconds"] / plain,
        "shaded_shadows_camera_moved_over_shaded": rows["+ shading + shadows"]["seconds"] / rows["+ shading"]["seconds"],
        "shaded_shadows_light_moved_over_shaded": rows["+ shading + shadows"]["light_moved_seconds"] / rows["+ shading"]["seconds"],
    }
    if vtk:
        scattering = vtk["volumetric scattering"]
        ratios["vtk_scattering_over_ours_shaded_shadows_camera_moved"] = scattering / rows["+ shading + shadows"]["seconds"]
        ratios["vtk_scattering_over_ours_shaded_shadows_light_moved"] = scattering / rows["+ shading + shadows"]["light_moved_seconds"]
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    return {"scene": name, "transfer_function": preset, "shape_xyz": list(volume.shape[::-1]),
            "dtype": str(volume.data.dtype), "image": [size, size], "error_image": [error_size, error_size],
            "light_direction_lps": list(light.direction_lps), "ours": rows, "light_spacing": spacing,
            "vtk_seconds": vtk, "ratios": ratios, "device": caster.backend.description}


def bench_particles(n: int, size: int, repeats: int) -> dict:
    """Half-angle slicing (§3.1.2) of a smoke plume: time against slabs at ``size``², and the error against
    the float64 reference on a small plume (300 particles, 48x48), both with the light before and behind."""
    from latticecad.rendering import Camera, render_particles
    from latticecad.rendering.renderers import render_particles_reference
    from latticecad.synthetic_phantoms import smoke_plume

    def camera(plume, px):
        c = plume.positions_lps_mm.mean(0)
        return Camera(tuple(c + [0.0, -300.0, 0.0]), tuple(c), (0.0, 0.0, 1.0), px, px, "orthographic",
                      ortho_height_mm=150.0)  # fmt: skip

    plume = smoke_plume(7, n=n)
    small = smoke_plume(7, n=300)
    rows = {}
    print(f"\n== smoke plume, {n} particles, {size}x{size} (OpenCL splats, binned by tile on the host); error: 300 particles, 48x48")
    for label, angles in (("light before the scene", (60.0, 30.0)), ("light behind the scene", (200.0, 20.0))):
        light = DirectionalLight.from_angles(*angles)
        reference = render_particles_reference(small, camera(small, 48), light)
        curve = []
        for slabs in (4, 16, 64, 256):
            seconds = statistics.median(render_particles(plume, camera(plume, size), light, slabs=slabs).render_seconds
                                        for _ in range(repeats))  # fmt: skip
            error = image_error(render_particles(small, camera(small, 48), light, slabs=slabs).image, reference.image)
            curve.append({"slabs": slabs, "seconds": seconds, "error": error})
            print(f"{label:<24} {slabs:4d} slabs: {seconds * 1e3:8.1f} ms  rmse {error['rmse']:.2e}  max {error['max']:.2e}")
        rows[label] = {"light_angles_deg": list(angles), "curve": curve, "reference_seconds": reference.render_seconds}
    return {"particles": n, "image": [size, size], "rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--error-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--particles", type=int, default=100000, help="smoke particles for half-angle slicing (0: skip)")
    parser.add_argument("--out", type=Path, default=RESULTS / "scattering.json")
    args = parser.parse_args(argv)
    results = [bench_scene(*scene, args.size, args.error_size, args.repeats) for scene in scenes()]
    particles = bench_particles(args.particles, args.size, args.repeats) if args.particles > 0 else None
    save_result({"benchmark": "scattering", "cpus": os.cpu_count(), "settings": BASE, "scenes": results,
                 "particles": particles}, args.out)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
