"""Volumes larger than memory (issue 20, dissertation §2.3): a store rendered cell by cell within a budget.

The volume has the Visible Male's size, 512x512x1887 int16 (~1 GB), and a 2 GB one twice as tall;
nobody here has either, so they are built from the data we have: the real abdomen CT
(``../shared/data/totalsegmentator_example``) resampled to 0.7 mm pixels and 1 mm slices and
stacked along the patient's axis, every other copy mirrored so that the slices stay continuous,
generated slab by slab (never whole) straight into a store by ``write_volume_store``.

Each case renders in a fresh process (so its peak RSS is its own): ``--frames`` views of 512x1024
(ct-bone, an orbit 10 degrees apart) under ``--budget`` MB, through one ``StoreRenderer``. The first
frame is cold for the renderer's pools (the OS page cache may hold the store: this machine cannot
drop it without privileges; said in the output when it cannot); the others are warm. Per frame:
seconds, cells read and resident, bytes read from the store, the chunk cache's hit rate; per case,
the peak RSS against the interpreter's own after its imports (the budget's baseline).

Figures are printed and written to ``benchmarks/results/large_volume.json``.

Usage::

    python benchmarks/bench_large_volume.py [--slices 1887] [--big] [--budget 256] [--frames 4]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import save_result

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"
RESULTS = HERE / "results"


class StackedAbdomen:
    """The abdomen CT at 0.7 x 0.7 x 1.0 mm, 512 x 512 pixels, stacked to ``slices`` slices (a SlabSource)."""

    def __init__(self, slices: int) -> None:
        from latticecad.pipeline._volume_io import load_volume

        ct = load_volume(DATA / "totalsegmentator_example" / "example_ct.nii.gz")
        self.ct = np.asarray(ct.data, np.float32)
        self.ct_spacing = np.asarray(ct.spacing_mm)
        self.shape = (int(slices), 512, 512)
        self.dtype = np.dtype(np.int16)
        self.spacing_mm = (1.0, 0.7, 0.7)
        self.origin_lps_mm = (0.0, 0.0, 0.0)
        self.direction = np.eye(3)

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        from scipy import ndimage

        nz = self.ct.shape[0]
        period = (nz - 1) * self.ct_spacing[0]  # mm of one copy along z
        z_mm = np.arange(z0, z1) * self.spacing_mm[0]
        copy, within = np.divmod(z_mm, period)
        z_idx = np.where(copy % 2 == 0, within, period - within) / self.ct_spacing[0]  # mirrored every other copy
        y_idx = np.arange(512) * self.spacing_mm[1] / self.ct_spacing[1]
        x_idx = np.arange(512) * self.spacing_mm[2] / self.ct_spacing[2]
        zz, yy, xx = np.meshgrid(z_idx, y_idx, x_idx, indexing="ij")
        values = ndimage.map_coordinates(self.ct, [zz, yy, xx], order=1, mode="nearest")
        outside = (yy > self.ct.shape[1] - 1) | (xx > self.ct.shape[2] - 1)
        values[outside] = -1024.0  # air beyond the abdomen's field
        return np.clip(np.rint(values), -1024, 3071).astype(np.int16)


def build_store(path: Path, slices: int) -> dict:
    from latticecad.rendering.store import write_volume_store

    clock = time.perf_counter()
    store = write_volume_store(path, StackedAbdomen(slices), overwrite=True)
    seconds = time.perf_counter() - clock
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    print(f"store {path.name}: {store.shapes[0][2]}x{store.shapes[0][1]}x{store.shapes[0][0]} int16 "
          f"({np.prod(store.shapes[0]) * 2 / 2**30:.2f} GiB), {store.levels} levels, {size / 2**20:.0f} MiB on disk, "
          f"written in {seconds:.0f} s")  # fmt: skip
    return {"shape_zyx": list(store.shapes[0]), "voxel_bytes": int(np.prod(store.shapes[0]) * 2),
            "disk_bytes": size, "write_seconds": seconds, "levels": store.levels}  # fmt: skip


def reused_store(path: Path, slices: int) -> dict | None:
    """The figures of a store this benchmark wrote before (same slices, with the brick ranges this
    version keeps), or None where there is none to reuse: writing one takes minutes."""
    from latticecad.rendering.store import BRICK_VOXELS, StoreError, open_volume_store

    try:
        store = open_volume_store(path)
    except StoreError:
        return None
    if store.shapes[0] != (slices, 512, 512) or store.brick_voxels != BRICK_VOXELS:
        return None
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    print(f"store {path.name}: reused ({size / 2**20:.0f} MiB on disk)")
    return {"shape_zyx": list(store.shapes[0]), "voxel_bytes": int(np.prod(store.shapes[0]) * 2),
            "disk_bytes": size, "write_seconds": None, "levels": store.levels, "reused": True}  # fmt: skip


def _drop_page_cache() -> bool:
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def _rss_mb(field: str) -> float:
    """``VmHWM`` (peak) or ``VmRSS`` of this process in MB (from /proc: a fresh process's own, where getrusage
    would report the forking parent's peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1]) / 1024
    return float("nan")


def render_case(store_path: str, budget_mb: float, frames: int, width: int, height: int) -> dict:
    """In this (fresh) process: the frames and the peak RSS."""
    from latticecad.rendering import RenderSettings, Volume, orbit_camera, transfer_function_preset
    from latticecad.rendering.store import StoreRenderer, open_volume_store

    # The libraries' own memory is the baseline: the OpenCL runtime, and the cell kernel built once
    # (PoCL's compiler holds its memory after a build, whatever the volume).
    from latticecad.rendering import opencl_backend
    from latticecad.rendering._backend import build_program
    from latticecad.rendering.renderers._raycaster import PARAMETER_DEFINES

    build_program(opencl_backend(), "raycast.cl", {"VOXEL_T": "short", "CELLS": None, "ESS": None, **PARAMETER_DEFINES})
    store = open_volume_store(store_path)
    frame = Volume(np.broadcast_to(np.zeros(1, np.uint8), store.shapes[0]), store.spacing_mm, store.origin_lps_mm,
                   store.direction)  # fmt: skip
    tf = transfer_function_preset("ct-bone")
    # Once on an 8x8 image of the coarsest level, then dropped: zarr's reader and codecs started, and the
    # kernel compiled for its work-group size (PoCL does that at the first launch). The baseline is what
    # the process holds after that.
    warm = StoreRenderer(store, memory_budget_mb=32)
    warm.render(tf, orbit_camera(frame, size=(8, 8)), RenderSettings(0.5, 0.99), level=store.levels - 1)
    del warm
    import gc

    gc.collect()
    baseline_mb = _rss_mb("VmRSS")
    dropped = _drop_page_cache()
    renderer = StoreRenderer(store, memory_budget_mb=budget_mb)
    rows = []
    for k in range(frames):
        camera = orbit_camera(frame, azimuth_deg=30.0 + 10.0 * k, elevation_deg=10.0, size=(width, height))
        result = renderer.render(tf, camera, RenderSettings(0.5, 0.99))
        s = result.stats
        chunks = s["chunk_hits"] + s["chunk_misses"]
        rows.append({"frame": k, "seconds": result.render_seconds, "compile_seconds": s["compile_seconds"],
                     "cells_read": s["cells_read"], "device_hits": s["device_hits"], "cells_hidden": s["cells_hidden"],
                     "cells_empty": s["cells_skipped_empty"], "bytes_read": s["bytes_read"],
                     "chunk_hit_rate": s["chunk_hits"] / chunks if chunks else None, "samples": s["samples"],
                     "read_seconds": s["read_seconds"], "cast_seconds": s["cast_seconds"],
                     "pools_bytes": s["image_bytes"] + s["device_pool_bytes"] + s["device_brick_bytes"]
                                    + s["host_peak_bytes"]})  # fmt: skip
    peak_mb = _rss_mb("VmHWM")
    return {"budget_mb": budget_mb, "baseline_rss_mb": baseline_mb, "peak_rss_mb": peak_mb, "page_cache_dropped": dropped,
            "device": s["device"], "frames": rows, "image": [width, height]}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--slices", type=int, default=1887)
    parser.add_argument("--big", action="store_true", help="also the 2 GB volume (twice the slices)")
    parser.add_argument("--budget", type=float, default=256.0, help="memory budget, MB")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(512, 1024), metavar=("W", "H"))
    parser.add_argument("--workdir", type=Path, default=None, help="where the stores go (default: a temporary folder)")
    parser.add_argument("--reuse", action="store_true",
                        help="render the stores already in --workdir where they are this benchmark's, of this version")
    parser.add_argument("--out", type=Path, default=RESULTS / "large_volume.json")
    parser.add_argument("--render", default=None, help=argparse.SUPPRESS)  # the child process's job
    args = parser.parse_args(argv)
    if args.render is not None:
        print(json.dumps(render_case(args.render, args.budget, args.frames, *args.size)))
        return 0
    work = args.workdir or Path(tempfile.mkdtemp(prefix="large-volume-"))
    cases = []
    for slices in [args.slices] + ([2 * args.slices] if args.big else []):
        path = work / f"stacked_{slices}.zarr"
        built = reused_store(path, slices) if args.reuse else None
        built = built or build_store(path, slices)
        child = subprocess.run([sys.executable, __file__, "--render", str(path), "--budget", str(args.budget),
                                "--frames", str(args.frames), "--size", *map(str, args.size)],
                               capture_output=True, text=True, check=True)  # fmt: skip
        case = {**built, **json.loads(child.stdout.strip().splitlines()[-1])}
        cases.append(case)
        print(f"  {args.size[0]}x{args.size[1]}, budget {args.budget:g} MB on {case['device']}"
              f"{'' if case['page_cache_dropped'] else ' (the OS page cache could not be dropped: disk reads may be warm)'}")
        for row in case["frames"]:
            rate = f"{100 * row['chunk_hit_rate']:.0f} %" if row["chunk_hit_rate"] is not None else "-"
            print(f"  frame {row['frame']}: {row['seconds']:6.2f} s ({row['read_seconds']:.2f} s reading, "
                  f"{row['cast_seconds']:.2f} s casting), {row['cells_read']} cells read, {row['device_hits']} resident, "
                  f"{row['cells_hidden']} hidden, {row['bytes_read'] / 2**20:.0f} MiB read, chunk hits {rate}, "
                  f"{row['samples'] / 1e6:.1f} M samples, pools {row['pools_bytes'] / 2**20:.0f} MiB")  # fmt: skip
        print(f"  peak RSS {case['peak_rss_mb']:.0f} MB = interpreter and libraries {case['baseline_rss_mb']:.0f} MB "
              f"+ {case['peak_rss_mb'] - case['baseline_rss_mb']:.0f} MB (budget {args.budget:g} MB)")  # fmt: skip
    save_result({"benchmark": "large_volume", "cpus": os.cpu_count(), "cases": cases}, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
