"""Translucent speed: post-classified against pre-integrated ray casting, the error-time curve, and VTK.

Pre-integrated classification (``rendering/_preintegration.py``) reads a segment's colour and
opacity from the scalars at its two ends, integrated along the ramp between them, so a thin
feature of the transfer function survives a larger step. For each scene this renders, in one
process, at steps 0.25-4 voxels (ERT 0.99, empty-space skipping on, unshaded):

* ours, post-classified and pre-integrated: median time of repeated 512x512 renders;
* VTK's ``vtkFixedPointVolumeRayCastMapper`` at the same steps;
* the image error of each against the float64 reference at 0.05 voxel without early ray
  termination (the truth), RMS over 8-bit RGB in units of full scale, on a 96x96 image of the
  same view (VTK renders that image too).

The summary per scene: VTK at step 0.5 against our fastest render at or below its error.
Scenes: a real abdomen CT (``totalsegmentator_example``, resampled to 1.5 mm, int16) with the
translucent ``ct-soft-tissue`` preset and with a thin bone shell (opaque over 60 HU only), and
the engine. Figures are printed and written to ``benchmarks/results/classification.json``.

Usage::

    python benchmarks/bench_classification.py [--size 512] [--error-size 96] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, VTKPeer, load
from bench_shading import abdomen_ct
from latticecad.rendering import OpenCLRayCaster, RenderSettings, TransferFunction, orbit_camera, render_reference
from latticecad.rendering import transfer_function_preset
from latticecad.rendering._image_io import to_rgb8

STEPS = (0.25, 0.5, 1.0, 2.0, 4.0)
TRUTH_STEP = 0.05


def bone_shell() -> TransferFunction:
    return TransferFunction([-1024, 150, 180, 210, 3071], [[0, 0, 0, 0], [1, 0.8, 0.6, 0], [1, 0.9, 0.8, 0.9],
                                                           [1, 0.8, 0.6, 0], [1, 1, 1, 0]], name="bone shell")  # fmt: skip


def scenes():
    ct = abdomen_ct()
    yield "abdomen CT", ct, transfer_function_preset("ct-soft-tissue"), (30.0, 15.0)
    yield "abdomen CT", ct, bone_shell(), (30.0, 15.0)
    yield "engine", load("engine"), transfer_function_preset("engine"), (35.0, 25.0)


def rgb_rmse(rgb8: np.ndarray, truth_rgb: np.ndarray) -> float:
    return float(np.sqrt(np.mean((rgb8.astype(np.float64) / 255.0 - truth_rgb) ** 2)))


def bench_scene(name, volume, tf, view, size, error_size, repeats) -> dict:
    azimuth, elevation = view
    cam = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(size, size))
    small = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(error_size, error_size))
    print(f"\n== {name} {volume.shape[::-1]} (x, y, z), {tf.name}, {size}x{size} (errors on {error_size}x{error_size})")
    truth = to_rgb8(render_reference(volume, tf, small, settings=RenderSettings(TRUTH_STEP, 1.0)).image) / 255.0
    caster = OpenCLRayCaster(volume)
    rows = []
    for classification in ("post", "pre"):
        for step in STEPS:
            settings = RenderSettings(step, 0.99, classification=classification)
            caster.render(tf, cam, settings)  # warm: build, brick classes, the pre-integrated table
            runs = [caster.render(tf, cam, settings) for _ in range(repeats)]
            seconds = statistics.median(r.render_seconds for r in runs)
            error = rgb_rmse(to_rgb8(caster.render(tf, small, settings).image), truth)
            rows.append({"renderer": f"ours, {classification}", "step_voxels": step, "seconds": seconds,
                         "samples": runs[-1].stats["samples"], "rmse": error})  # fmt: skip
            print(f"ours {classification:<4} step {step:<5}: {seconds * 1e3:8.1f} ms  rmse {error:.5f}")
    try:
        for step in STEPS:
            step_mm = step * min(volume.spacing_mm)
            _, seconds = VTKPeer(volume, tf, cam).render(step_mm, repeats)
            rgb, _ = VTKPeer(volume, tf, small).render(step_mm, 1)
            rows.append({"renderer": "vtk", "step_voxels": step, "seconds": seconds, "rmse": rgb_rmse(rgb, truth)})
            print(f"vtk       step {step:<5}: {seconds * 1e3:8.1f} ms  rmse {rows[-1]['rmse']:.5f}")
    except ImportError:
        print("vtk is not installed (pip install vtk): no peer figures")
    summary = {}
    vtk_half = next((r for r in rows if r["renderer"] == "vtk" and r["step_voxels"] == 0.5), None)
    if vtk_half:
        ours = [r for r in rows if r["renderer"] != "vtk" and r["rmse"] <= vtk_half["rmse"]]
        best = min(ours, key=lambda r: r["seconds"]) if ours else None
        summary = {"vtk_step_0.5": vtk_half, "ours_fastest_at_or_below": best,
                   "vtk_over_ours": vtk_half["seconds"] / best["seconds"] if best else None}  # fmt: skip
        if best:
            print(f"VTK step 0.5 ({vtk_half['seconds'] * 1e3:.1f} ms, rmse {vtk_half['rmse']:.5f}) against our fastest at or "
                  f"below its error ({best['renderer']}, step {best['step_voxels']}, {best['seconds'] * 1e3:.1f} ms): "
                  f"{summary['vtk_over_ours']:.2f}x")
    return {"scene": name, "transfer_function": tf.name, "shape_xyz": list(volume.shape[::-1]), "image": [size, size],
            "error_image": [error_size, error_size], "truth_step_voxels": TRUTH_STEP, "rows": rows, "summary": summary,
            "device": caster.backend.description}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--error-size", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "classification.json")
    args = parser.parse_args(argv)
    results = [bench_scene(*scene, args.size, args.error_size, args.repeats) for scene in scenes()]
    save_result({"benchmark": "classification", "cpus": os.cpu_count(), "scenes": results}, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
