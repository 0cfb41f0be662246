"""The hybrid caster (host ray determination, device casting) against the pure caster, in one run.

Dissertation §2.2, Table 2.2: the hybrid CPU-GPU caster was 16-94 % faster than pure GPU ray
casting. Here, per data set (the engine, the bonsai, the abdomen CT), per transfer function (an
opaque and a semi-transparent one) and per image size (512x512, 1024x1024): the pure
``OpenCLRayCaster`` (its defaults: skipping where at most half the bricks hold something) and the
same with ``ray_determination="host"`` (the host projects the coarse min-max cells and starts each tile's rays at the
nearest of them; the device casts without walking bricks, 16 rays a work-item on a CPU), rendered
in turns, the median of ``--repeats``: time, samples, the host's and the device's seconds, and the
largest difference between the two images.

On a CPU-only machine the "device" is PoCL on the same cores as the host: the two cannot run at
once, so the host's share adds to the device's. Figures are printed and written to
``benchmarks/results/hybrid.json``.

Usage::

    python benchmarks/bench_hybrid.py [--datasets engine bonsai ct] [--sizes 512 1024] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, load
from latticecad.rendering import OpenCLRayCaster, RenderSettings, TransferFunction, orbit_camera, transfer_function_preset

VIEWS = {"engine": (35.0, 25.0), "bonsai": (20.0, 15.0), "ct": (30.0, 15.0)}


def engine_translucent() -> TransferFunction:
    """The engine's metal at a tenth of its opacity: every sample through it shows."""
    base = transfer_function_preset("engine")
    rgba = np.array(base.rgba, dtype=np.float64)
    rgba[:, 3] *= 0.1
    return TransferFunction(np.array(base.scalars), rgba, base.unit_length_mm, name="engine translucent")


def transfer_functions(name: str) -> dict[str, TransferFunction]:
    if name == "ct":
        return {"opaque": transfer_function_preset("ct-bone"), "semi-transparent": transfer_function_preset("ct-soft-tissue")}
    if name == "engine":
        return {"opaque": transfer_function_preset("engine"), "semi-transparent": engine_translucent()}
    return {"opaque": transfer_function_preset("bonsai")}


def bench(name: str, sizes: list[int], repeats: int) -> list[dict]:
    volume = load(name)
    pure, hybrid = OpenCLRayCaster(volume), OpenCLRayCaster(volume)  # each keeps its own tables
    settings = RenderSettings(0.5, 0.99)
    rows = []
    for label, tf in transfer_functions(name).items():
        for size in sizes:
            cam = orbit_camera(volume, azimuth_deg=VIEWS[name][0], elevation_deg=VIEWS[name][1], size=(size, size))
            a = pure.render(tf, cam, settings)  # warm (builds, tables)
            b = hybrid.render(tf, cam, settings, ray_determination="host")
            ta, tb, host, device = [], [], [], []
            for _ in range(repeats):
                a = pure.render(tf, cam, settings)
                b = hybrid.render(tf, cam, settings, ray_determination="host")
                ta.append(a.render_seconds)
                tb.append(b.render_seconds)
                host.append(b.stats["hybrid"]["host_seconds"])
                device.append(b.stats["hybrid"]["device_seconds"])
            row = {
                "dataset": name, "transfer_function": label, "size": size,
                "pure_seconds": statistics.median(ta), "pure_samples": a.stats["samples"],
                "pure_skipped": a.stats.get("bricks", {}).get("skipped"), "pure_simd_lanes": a.stats["simd_lanes"],
                "hybrid_seconds": statistics.median(tb), "hybrid_samples": b.stats["samples"],
                "hybrid_host_seconds": statistics.median(host), "hybrid_device_seconds": statistics.median(device),
                "hybrid_simd_lanes": b.stats["simd_lanes"],
                "tiles": b.stats["hybrid"]["tiles"], "tiles_with_nothing": b.stats["hybrid"]["tiles_with_nothing"],
                "max_abs_difference": float(np.abs(a.image - b.image).max()),
            }  # fmt: skip
            row["pure_over_hybrid"] = row["pure_seconds"] / row["hybrid_seconds"]
            rows.append(row)
            print(f"{name:<7} {label:<16} {size:>4}^2: pure {row['pure_seconds'] * 1e3:7.1f} ms "
                  f"({row['pure_samples'] / 1e6:5.1f} M samples, skipping {row['pure_skipped']}, "
                  f"{row['pure_simd_lanes']} a work-item); hybrid {row['hybrid_seconds'] * 1e3:7.1f} ms "
                  f"(host {row['hybrid_host_seconds'] * 1e3:5.1f} + device {row['hybrid_device_seconds'] * 1e3:6.1f} ms, "
                  f"{row['hybrid_samples'] / 1e6:5.1f} M samples, {row['tiles_with_nothing']}/{row['tiles']} tiles empty); "
                  f"pure/hybrid {row['pure_over_hybrid']:.2f}x; images within {row['max_abs_difference']:.1e}",
                  flush=True)  # fmt: skip
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=list(VIEWS), choices=list(VIEWS))
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=RESULTS / "hybrid.json")
    args = parser.parse_args(argv)
    rows = [row for name in args.datasets for row in bench(name, args.sizes, args.repeats)]
    device = OpenCLRayCaster(load(args.datasets[0])).backend.description
    save_result({"benchmark": "hybrid", "cpus": os.cpu_count(), "device": device, "rows": rows}, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
