"""Shading at the cost a scene needs: gradients on the fly against a gradient volume, and against VTK.

A shaded sample needs the gradient of the trilinear field. On the fly it costs six more
trilinear samples; the gradient volume (``rendering/renderers/_gradients.py``) computes the
voxels' central differences once per volume and packs them in 4 bytes a voxel, so a sample
reads 8 packed corners instead. For each scene this renders, in one process, with the same
volume, camera, transfer function, step (0.5 voxel) and early ray termination (0.99):

* ours unshaded, shaded on the fly and shaded from the gradient volume: median time of
  repeated renders of a resident volume (the gradient volume built before, its build time
  reported on its own), samples per second, and the device memory the gradients take;
* the image error of each against the float64 reference at the same settings (on the fly is
  the definition), RMS and maximum over premultiplied RGB, on a smaller image of the same view;
* VTK's ``vtkFixedPointVolumeRayCastMapper`` unshaded and shaded (its own precomputed
  normals and lights with our coefficients: a timing peer, not the same image).

Scenes: the engine (8-bit industrial CT) and a real abdomen CT (``totalsegmentator_example``,
resampled from 3 mm to 1.5 mm, int16) with the ``ct-bone`` and the translucent ``ct-soft-tissue``
presets. Figures are printed and written to ``benchmarks/results/shading.json``.

Usage::

    python benchmarks/bench_shading.py [--size 512] [--error-size 128] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
from _results import save_result
from bench_raycast import DATA, RESULTS, VTKPeer, load
from latticecad.pipeline import load_volume
from latticecad.rendering import (OpenCLRayCaster, RenderSettings, ShadingModel, Volume, orbit_camera,
                                  render_reference, transfer_function_preset)
from scipy import ndimage

BASE = {"step_voxels": 0.5, "ert_threshold": 0.99, "ess_block": 4}
SOURCES = ("on_the_fly", "volume")


def abdomen_ct() -> Volume:
    """The real abdomen CT on a 1.5 mm grid, int16 HU, identity frame (as VTK sees it)."""
    v = load_volume(DATA / "totalsegmentator_example" / "example_ct.nii.gz")
    zoom = np.asarray(v.spacing_mm) / 1.5
    data = ndimage.zoom(np.asarray(v.data, np.float32), zoom, order=1)
    return Volume(np.clip(np.rint(data), -1024, 3071).astype(np.int16), (1.5, 1.5, 1.5))


def scenes():
    yield "engine", load("engine"), "engine", (35.0, 25.0)
    ct = abdomen_ct()
    yield "abdomen CT", ct, "ct-bone", (30.0, 15.0)
    yield "abdomen CT", ct, "ct-soft-tissue", (30.0, 15.0)


def timed(caster: OpenCLRayCaster, tf, cam, settings: RenderSettings, repeats: int):
    caster.render(tf, cam, settings)  # warm: builds the kernel, the brick classes, the gradient volume
    runs = [caster.render(tf, cam, settings) for _ in range(repeats)]
    return runs[-1], statistics.median(r.render_seconds for r in runs), statistics.median(
        r.stats["kernel_seconds"] for r in runs)


def image_error(fast: np.ndarray, reference: np.ndarray) -> dict:
    diff = np.abs(fast[..., :3].astype(np.float64) - reference[..., :3])
    return {"rmse": float(np.sqrt(np.mean(diff**2))), "max": float(diff.max())}


def bench_scene(name, volume, preset, view, size, error_size, repeats) -> dict:
    tf = transfer_function_preset(preset)
    azimuth, elevation = view
    cam = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(size, size))
    small = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(error_size, error_size))
    print(f"\n== {name} {volume.shape[::-1]} (x, y, z) {volume.data.dtype}, {preset}, {size}x{size}")
    caster = OpenCLRayCaster(volume)
    rows = {}
    plain = RenderSettings(**BASE)
    result, seconds, kernel = timed(caster, tf, cam, plain, repeats)
    reference = render_reference(volume, tf, small, settings=plain).image
    rows["unshaded"] = {"seconds": seconds, "kernel_seconds": kernel, "samples": result.stats["samples"],
                        "gradient_bytes": 0, "error": image_error(caster.render(tf, small, plain).image, reference)}
    shaded_reference = render_reference(volume, tf, small, settings=RenderSettings(**BASE, shading=ShadingModel())).image
    for source in SOURCES:
        settings = RenderSettings(**BASE, shading=ShadingModel(), gradients=source)
        build = 0.0
        if source == "volume":
            caster.release_gradients()
            start = time.perf_counter()
            caster.gradient_volume()
            build = time.perf_counter() - start
        result, seconds, kernel = timed(caster, tf, cam, settings, repeats)
        rows[f"shaded, {source}"] = {
            "seconds": seconds, "kernel_seconds": kernel, "samples": result.stats["samples"],
            "gradient_bytes": result.stats["gradient_volume_bytes"], "gradient_build_seconds": build,
            "error": image_error(caster.render(tf, small, settings).image, shaded_reference),
        }
    for label, r in rows.items():
        r["samples_per_second"] = r["samples"] / r["kernel_seconds"]
        print(f"ours  {label:<20}: {r['seconds'] * 1e3:8.1f} ms  {r['samples_per_second'] / 1e6:6.1f} M samples/s  "
              f"gradients {r['gradient_bytes'] / 2**20:6.1f} MiB  rmse {r['error']['rmse']:.2e}  max {r['error']['max']:.2e}"
              + (f"  (built in {r['gradient_build_seconds'] * 1e3:.0f} ms)" if r.get("gradient_build_seconds") else ""))
    vtk = {}
    try:
        for label, shading in (("unshaded", None), ("shaded", ShadingModel())):
            _, vtk[label] = VTKPeer(volume, tf, cam, shading).render(BASE["step_voxels"] * min(volume.spacing_mm), repeats)
            print(f"vtk   {label:<20}: {vtk[label] * 1e3:8.1f} ms")
    except ImportError:
        print("vtk is not installed (pip install vtk): no peer figures")
    ratios = {}
    if vtk:
        ratios = {"vtk_over_ours_unshaded": vtk["unshaded"] / rows["unshaded"]["seconds"],
                  **{f"vtk_over_ours_shaded_{s}": vtk["shaded"] / rows[f"shaded, {s}"]["seconds"] for s in SOURCES}}
    ratios["on_the_fly_over_volume"] = rows["shaded, on_the_fly"]["seconds"] / rows["shaded, volume"]["seconds"]
    ratios["shaded_volume_over_unshaded"] = rows["shaded, volume"]["seconds"] / rows["unshaded"]["seconds"]
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    return {"scene": name, "transfer_function": preset, "shape_xyz": list(volume.shape[::-1]),
            "dtype": str(volume.data.dtype), "image": [size, size], "error_image": [error_size, error_size],
            "ours": rows, "vtk_seconds": vtk, "ratios": ratios, "device": caster.backend.description}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--error-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "shading.json")
    args = parser.parse_args(argv)
    results = [bench_scene(*scene, args.size, args.error_size, args.repeats) for scene in scenes()]
    save_result({"benchmark": "shading", "cpus": os.cpu_count(), "settings": BASE, "scenes": results}, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
