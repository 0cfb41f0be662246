"""The electronic biopsy image: OpenCL kernel time for a dissertation-size image, against the float64 reference.

The dissertation renders a 4000 x 196 biopsy image in about 300 ms on a 2006
GPU (ch. 5.2). Here: a ``standard`` phantom is segmented and cleansed, its
wall flattened and rasterised to 4000 columns, and one ray per pixel runs
from the wall point away from its registered camera (0.5 mm steps, at most
40, the ``colon-biopsy`` transfer function, stopping where a ray re-enters
the lumen). Figures: kernel and total time of the OpenCL renderer (PoCL on
this machine's CPU, or the GPU's driver where one exists), the float64
numpy reference on the same rays, and their difference.

Usage::

    python benchmarks/bench_biopsy.py [--columns 4000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from latticecad.detection import rasterize_flat_mesh
from latticecad.flattening import extract_centreline, flatten_colon, register_cameras
from latticecad.rendering import BiopsyRenderer, BiopsySettings, render_biopsy_reference, transfer_function_preset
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
    line = extract_centreline(phantom.volume, seg.labels, surface.label)
    cams = register_cameras(flat, line)
    pixel = (flat.height_mm / args.columns, flat.width_mm / args.rows)
    start = time.perf_counter()
    raster = rasterize_flat_mesh(
        flat.vertices_lps_mm, flat.flat_faces, flat.flat_face_uv_mm, flat.height_mm, flat.width_mm, pixel,
        {"camera": cams.camera_index.astype(float)},
    )  # fmt: skip
    raster_s = time.perf_counter() - start
    points = raster.position_lps_mm
    camera = line.points_lps_mm[np.clip(np.rint(raster.attributes["camera"]), 0, len(line.points_lps_mm) - 1).astype(int)]
    directions = points - camera
    rows, cols = raster.shape
    print(f"biopsy image {cols} x {rows} ({rows * cols:,} rays), pixel {raster.column_mm:.3f} x {raster.row_mm:.3f} mm; "
          f"rasterised in {raster_s:.3f} s")

    volume = seg.cleansing.volume
    tf = transfer_function_preset("colon-biopsy")
    settings = BiopsySettings(step_mm=0.5, max_steps=40)
    renderer = BiopsyRenderer(volume, lumen)
    results = [renderer.render(points, directions, tf, settings) for _ in range(args.repeats + 1)][1:]
    kernel = float(np.median([r.stats["kernel_seconds"] for r in results]))
    total = float(np.median([r.render_seconds for r in results]))
    got = results[-1]
    start = time.perf_counter()
    ref = render_biopsy_reference(volume, points, directions, tf, settings, lumen)
    ref_s = time.perf_counter() - start
    diff = np.abs(got.image - ref.image)
    samples = got.stats["samples"]
    print(f"OpenCL ({got.stats['device']}): kernel {kernel * 1e3:.1f} ms, with transfers {total * 1e3:.1f} ms "
          f"({samples:,} samples, {samples / kernel / 1e6:.0f} M samples/s)")
    off = int(np.sum(diff.max(axis=-1) > 1e-2))
    print(f"float64 reference: {ref_s:.2f} s ({ref_s / total:.0f}x slower); |difference| 99.9th percentile "
          f"{np.percentile(diff, 99.9):.1e}, max {diff.max():.1e} ({off} rays off by > 0.01: a sample on a mask "
          f"voxel's edge, rounded the other way in float32); the dissertation's anchor: ~300 ms on a 2006 GPU")
    result = {
        "benchmark": "biopsy",
        "cpus": os.cpu_count(),
        "device": got.stats["device"],
        "image": [cols, rows],
        "rays": rows * cols,
        "samples": samples,
        "raster_seconds": raster_s,
        "kernel_seconds": kernel,
        "render_seconds": total,
        "reference_seconds": ref_s,
        "difference_p999": float(np.percentile(diff, 99.9)),
        "difference_max": float(diff.max()),
        "rays_off_by_more_than_0.01": off,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
