"""The electronic biopsy image: OpenCL kernel time for a dissertation-size image, against the float64 reference.

The dissertation renders a 4000 x 196 biopsy image in about 300 ms on a 2006
GPU (ch. 5.2). Here: a ``standard`` phantom is segmented and cleansed, its
wall flattened and rasterised to 4000 x 196 pixels, and one ray per pixel
runs from the wall point along the tissue-fraction gradient into the wall
(0.5 mm steps, at most 40, the ``colon-biopsy`` transfer function, stopping
where a ray re-enters the lumen). Figures: kernel and total time of the OpenCL renderer (PoCL on
this machine's CPU, or the GPU's driver where one exists), the float64
numpy reference on the same rays, and their difference.

Usage::

    python benchmarks/bench_biopsy.py [--columns 4000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.detection import biopsy_image, colon_transfer_function
from latticecad.flattening import flatten_colon
from latticecad.rendering import BiopsyRenderer, BiopsySettings
from latticecad.rendering._scene import index_frame
from latticecad.rendering.renderers._constrained_rays import render_biopsy_reference
from latticecad.segmentation import segment_colon
from latticecad.synthetic_phantoms import make_phantom

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--columns", type=int, default=4000)
    parser.add_argument("--rows", type=int, default=196, help="the dissertation's image is 4000 x 196")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "biopsy.json")
    args = parser.parse_args(argv)

    phantom = make_phantom(seed=3, preset="standard")
    seg = segment_colon(phantom.volume)
    surface = seg.surfaces[0]
    flat = flatten_colon(surface, harmonic_check=False)
    lumen = seg.labels == surface.label
    pixel = (flat.height_mm / args.columns, flat.width_mm / args.rows)
    volume = seg.cleansing.volume
    tf = colon_transfer_function("colon-biopsy")
    settings = BiopsySettings(step_mm=0.5, max_steps=40)
    renderer = BiopsyRenderer(volume, lumen, seg.cleansing.tissue_fraction)
    # The whole stage, as the detector calls it (rays along the tissue-fraction gradient, which the
    # kernel takes at each ray's start).
    stage = [
        biopsy_image(flat, volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=pixel, transfer_function=tf, settings=settings, renderer=renderer)
        for _ in range(args.repeats + 1)
    ][1:]
    steps = {k: float(np.median([b.timings_s[k] for b in stage])) for k in stage[0].timings_s}
    image = stage[-1]
    rows, cols = image.raster.shape
    print(f"biopsy image {cols} x {rows} ({rows * cols:,} rays), pixel {image.raster.column_mm:.3f} x "
          f"{image.raster.row_mm:.3f} mm; stage steps (median s): {steps}")
    points, directions = image.raster.position_lps_mm, image.directions_lps
    # The peer, in the same run: the one-ray-per-work-item kernel (what a GPU runs) on this device.
    one_ray = BiopsyRenderer(volume, lumen, simd_lanes=1)
    results, peers = [], []
    for _ in range(args.repeats):  # interleaved, so both see the same machine
        results.append(renderer.render(points, directions, tf, settings))
        peers.append(one_ray.render(points, directions, tf, settings))
    kernel = float(np.median([r.stats["kernel_seconds"] for r in results]))
    total = float(np.median([r.render_seconds for r in results]))
    peer_kernel = float(np.median([r.stats["kernel_seconds"] for r in peers]))
    got = results[-1]
    samples = got.stats["samples"]
    same_bits = got.image.tobytes() == peers[-1].image.tobytes()
    print(f"OpenCL ({got.stats['device']}), {got.stats['rays_per_work_item']} rays per work-item: kernel "
          f"{kernel * 1e3:.1f} ms, with transfers {total * 1e3:.1f} ms ({samples:,} samples, "
          f"{samples / kernel / 1e6:.0f} M samples/s; goal under 300 ms); one ray per work-item {peer_kernel * 1e3:.1f} "
          f"ms ({peer_kernel / kernel:.2f}x); the same image bit for bit: {same_bits}")
    start = time.perf_counter()
    ref = render_biopsy_reference(volume, points, directions, tf, settings, lumen)
    ref_s = time.perf_counter() - start
    diff = np.abs(got.image - ref.image)
    samples = got.stats["samples"]
    off_rays = np.argwhere(diff.max(axis=-1) > 1e-2)
    off = len(off_rays)
    # Why they differ: a sample within rounding of a voxel edge, where the nearest-voxel
    # lumen test can go either way in float32.
    _, a_inv, grid_origin = index_frame(volume)
    edge_gap = 0.0
    for r, c in off_rays:
        o = (points[r, c] - grid_origin) @ a_inv.T
        u = directions[r, c] @ a_inv.T
        p = o + ((np.arange(settings.max_steps) + 0.5) * settings.step_mm)[:, None] * u
        edge_gap = max(edge_gap, float(np.abs(p - np.floor(p) - 0.5).min()))
    print(f"float64 reference: {ref_s:.2f} s ({ref_s / total:.0f}x slower); |difference| 99.9th percentile "
          f"{np.percentile(diff, 99.9):.1e}, max {diff.max():.1e}; {off} rays off by > 0.01, each with a sample "
          f"within {edge_gap:.1e} voxel of a voxel edge (the lumen test rounds either way in float32); "
          f"the dissertation's anchor: ~300 ms on a 2006 GPU")
    result = {
        "benchmark": "biopsy",
        "cpus": os.cpu_count(),
        "device": got.stats["device"],
        "image": [cols, rows],
        "rays": rows * cols,
        "samples": samples,
        "stage_steps_seconds": steps,
        "rays_per_work_item": got.stats["rays_per_work_item"],
        "kernel_seconds": kernel,
        "render_seconds": total,
        "one_ray_per_work_item_kernel_seconds": peer_kernel,
        "speedup_vs_one_ray_per_work_item": peer_kernel / kernel,
        "same_image_as_one_ray_per_work_item": same_bits,
        "reference_seconds": ref_s,
        "difference_p999": float(np.percentile(diff, 99.9)),
        "difference_max": float(diff.max()),
        "rays_off_by_more_than_0.01": off,
        "off_rays_max_distance_to_voxel_edge": edge_gap,
    }
    save_result(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
