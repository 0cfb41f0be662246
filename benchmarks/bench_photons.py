"""Multiple scattering by diffuse photon tracing on FCC links (§4.4): time, memory, and the error against
Mitsuba 3 as the accuracy reference.

For each scene, in one process:

* **cloud**: 30 seeded Gaussian puffs inside a 60 x 60 x 50 mm box, sampled exactly on an FCC lattice
  (0.75 mm links); **engine**: the dissertation's engine (``../shared/data/engine.nii.gz``, density
  = value / 255) resampled to FCC at 136 x 136 x 98-like site counts (links of 256/136 mm, Fig. 4.10).
  Isotropic phase function, albedo 0.94 (cloud: sigma_t 0.32/mm at density 1) and 0.9 (engine: 0.1/mm),
  one directional light;
* ours: diffuse photon tracing at 0.1, 1 and 10 M photons (``trace_diffuse_photons``, OpenCL), the
  counts' memory, and the image (``render_diffuse_photons``: the fluence estimate and the rays) at
  512 x 512 and at the error size;
* Mitsuba 3 (``volpath``, the LLVM variant where a libLLVM >= 16 exists, else ``scalar_rgb``): the same
  density on a CC grid over the same box (the cloud sampled from its formula; the engine's own voxels),
  the same camera, light, albedo and phase function; its image at ``--truth-spp`` samples per pixel is
  the truth, and at 1-64 spp its error-time curve;
* error: RMS of radiance over the image, relative to the truth's mean, at the error size (the truth is
  two independent halves, so its own noise is measured and drawn); one error-time plot
  (``results/photons.png``) for the full image size: ours measured (tracing + image), Mitsuba's time
  scaled from the error size by the pixel count (its cost is per pixel sample; ours per photon and ray).

* ours, specular photon tracing at 0.1 and 1 M photons (``trace_specular_photons``: exact directions,
  stored at their scatterings in the FCC O-buffer), the O-buffer's measured bytes (per stored photon and
  per site), and its image (``render_specular_photons``: eq. 4.15 at the sites, then the same rays).

Goal (issue 22): 1 M diffuse photons traced in < 1 s, a 512² image in < 2 s, and a lower error than
Mitsuba at equal time up to 10 s.

Usage (Mitsuba's LLVM variant needs a libLLVM >= 16, found in the system's library folders or named by
``DRJIT_LIBLLVM_PATH``; Debian: ``apt install libllvm19``)::

    python benchmarks/bench_photons.py [--size 512] [--error-size 96] [--truth-spp 8192] [--photons 0.1 1 10]
        [--specular-photons 0.1 1] [--scenes cloud engine]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, load
from latticecad.rendering import Camera, resample_volume
from latticecad.rendering._lattice_volume import sample_function
from latticecad.rendering._lighting import DirectionalLight
from latticecad.rendering.renderers._photons import (COUNT_BYTES_PER_SITE, photon_medium, render_diffuse_photons,
                                                     trace_diffuse_photons)
from latticecad.rendering.renderers._specular_photons import render_specular_photons, trace_specular_photons

LIGHT = DirectionalLight((0.4, 0.5, -0.8))


def cloud_scene():
    # The puffs lie well inside the box (density < 2e-4 at its faces), so that what is compared is the
    # light transport, not how each renderer ends a medium at its box.
    extent = np.array([60.0, 60.0, 50.0])
    rng = np.random.default_rng(0)
    centres = rng.uniform(0.35, 0.65, (30, 3)) * extent
    radii = rng.uniform(3, 5, 30)

    def density(p):
        d = np.zeros(p.shape[:-1])
        for c, r in zip(centres, radii, strict=True):
            d += np.exp(-np.sum((p - c) ** 2, axis=-1) / (2 * r * r))
        return np.minimum(d, 1.5)

    lv = sample_function("fcc", tuple(extent), 0.75, density)
    medium = photon_medium(lv, absorption_per_mm=0.02, scattering_per_mm=0.3)
    lo, hi = medium.box_mm()
    n = np.ceil((hi - lo) / 0.5).astype(int)  # Mitsuba's grid: 0.5 mm voxels
    axes = [lo[a] + (np.arange(n[a]) + 0.5) / n[a] * (hi[a] - lo[a]) for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    grid = density(np.stack([x, y, z], -1))
    return medium, grid, (lo, hi), 0.02, 0.3


def engine_scene():
    volume = load("engine")
    density = volume.with_data(np.asarray(volume.data, dtype=np.float32) / 255.0)
    lv = resample_volume(density, "fcc", unit_mm=256.0 / 136.0)
    medium = photon_medium(lv, absorption_per_mm=0.01, scattering_per_mm=0.09)
    # Mitsuba reads the engine's own voxels; its grid's voxel centres sit at (i + 0.5) / n of its box.
    sz, sy, sx = density.spacing_mm
    n = np.array(density.shape[::-1])
    sp = np.array([sx, sy, sz])
    return medium, np.asarray(density.data, np.float64), (-0.5 * sp, (n - 0.5) * sp), 0.01, 0.09


def camera_for(medium, size: int) -> Camera:
    lo, hi = medium.box_mm()
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2
    eye = centre + radius / np.sin(np.radians(15)) * np.array([0.6, -0.7, 0.4]) / np.linalg.norm([0.6, -0.7, 0.4])
    return Camera(tuple(eye), tuple(centre), (0, 0, 1), size, size, fov_y_deg=30)


def mitsuba_render(mi, cam: Camera, medium, grid, grid_box, sigma_a, sigma_s, spp: int, seed: int = 0):
    T = mi.ScalarTransform4f
    lo, hi = medium.box_mm()
    glo, ghi = grid_box
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": 1024},
        "sensor": {"type": "perspective", "fov": cam.fov_y_deg, "fov_axis": "y",
                   "to_world": T().look_at(origin=list(cam.position_lps_mm), target=list(cam.look_at_lps_mm),
                                           up=list(cam.up_lps)),
                   "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp, "seed": seed}},
        "light": {"type": "directional", "direction": list(LIGHT.direction_lps),
                  "irradiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
        "medium": {"type": "cube", "to_world": T().translate(((lo + hi) / 2).tolist()).scale(((hi - lo) / 2).tolist()),
                   "bsdf": {"type": "null"},
                   "interior": {"type": "heterogeneous", "albedo": sigma_s / (sigma_a + sigma_s),
                                "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(grid.astype(np.float32)[..., None]),
                                            "to_world": T().translate(np.asarray(glo).tolist())
                                            .scale((np.asarray(ghi) - np.asarray(glo)).tolist())},
                                "scale": sigma_a + sigma_s, "phase": {"type": "isotropic"}}},
    })  # fmt: skip
    mi.render(scene, spp=1)  # compile the kernels outside the timing
    start = time.perf_counter()
    image = np.array(mi.render(scene, spp=spp, seed=seed))[..., 0].astype(np.float64)
    return image, time.perf_counter() - start


def _llvm_for_drjit() -> bool:
    """Point Dr.Jit at a libLLVM it can compile with (16 or newer: 14 and 15 abort on ``fminimum``), unless
    ``DRJIT_LIBLLVM_PATH`` says one; False where there is none (Mitsuba's scalar variant then)."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return True
    found = []
    for folder in (Path("/usr/lib/x86_64-linux-gnu"), Path("/usr/lib64"), Path("/usr/lib")):
        for lib in folder.glob("libLLVM-*.so*") if folder.is_dir() else []:
            major = lib.name.removeprefix("libLLVM-").split(".")[0]
            if major.isdigit() and int(major) >= 16:
                found.append((int(major), str(lib)))
    if not found:
        print("no libLLVM >= 16 (Debian: apt install libllvm19): Mitsuba's scalar variant, slower")
        return False
    os.environ["DRJIT_LIBLLVM_PATH"] = max(found)[1]
    return True


def relative_rmse(image: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((image - truth) ** 2)) / max(truth.mean(), 1e-300))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--error-size", type=int, default=96)
    parser.add_argument("--truth-spp", type=int, default=8192)
    parser.add_argument("--photons", type=float, nargs="+", default=[0.1, 1.0, 10.0], help="millions")
    parser.add_argument("--specular-photons", type=float, nargs="*", default=[0.1, 1.0], help="millions")
    parser.add_argument("--mitsuba-spp", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--scenes", nargs="+", default=["cloud", "engine"])
    parser.add_argument("--out", type=Path, default=RESULTS / "photons.json")
    args = parser.parse_args()
    variant = "llvm_ad_rgb" if _llvm_for_drjit() else "scalar_rgb"
    import mitsuba as mi

    try:
        mi.set_variant(variant)
    except Exception as exc:
        print(f"mitsuba {variant} unavailable ({str(exc).splitlines()[0][:120]}); using scalar_rgb")
        variant = "scalar_rgb"
        mi.set_variant(variant)
    doc = {"benchmark": "photons", "cpus": os.cpu_count(), "mitsuba": f"{mi.__version__} {variant}",
           "size": args.size, "error_size": args.error_size, "truth_spp": args.truth_spp, "scenes": {}}
    for name in args.scenes:
        medium, grid, grid_box, sigma_a, sigma_s = {"cloud": cloud_scene, "engine": engine_scene}[name]()
        sites = int(np.prod(medium.shape))
        print(f"{name}: FCC {medium.shape[2]}x{medium.shape[1]}x{medium.shape[0]} sites ({sites / 1e6:.2f} M), "
              f"link {medium.unit_mm:.3f} mm; counts {sites * COUNT_BYTES_PER_SITE / 2**20:.0f} MiB "
              f"({COUNT_BYTES_PER_SITE} bytes a site)")  # fmt: skip
        small, big = camera_for(medium, args.error_size), camera_for(medium, args.size)
        trace_diffuse_photons(medium, LIGHT, 1000, seed=99)  # build the kernel outside the timing
        # The truth: two independent halves, so that its own noise is measured too.
        half_a, ta = mitsuba_render(mi, small, medium, grid, grid_box, sigma_a, sigma_s, args.truth_spp // 2, seed=7)
        half_b, tb = mitsuba_render(mi, small, medium, grid, grid_box, sigma_a, sigma_s, args.truth_spp // 2, seed=8)
        truth = 0.5 * (half_a + half_b)
        truth_noise = float(np.sqrt(np.mean((half_a - half_b) ** 2)) / 2 / max(truth.mean(), 1e-300))
        print(f"  mitsuba truth {args.truth_spp} spp at {args.error_size}^2: {ta + tb:.1f} s, its own noise "
              f"{truth_noise:.4f} (RMS / mean)")  # fmt: skip
        scale = (args.size / args.error_size) ** 2  # Mitsuba's time grows with the pixels; ours with the rays only
        row = {"sites": sites, "link_mm": medium.unit_mm, "counts_mib": sites * COUNT_BYTES_PER_SITE / 2**20,
               "mitsuba_truth_seconds": ta + tb, "truth_noise": truth_noise, "ours": [], "mitsuba": []}
        for millions in args.photons:
            n = int(round(millions * 1e6))
            photons = trace_diffuse_photons(medium, LIGHT, n, seed=1)
            image = render_diffuse_photons(photons, small)
            full = render_diffuse_photons(photons, big)
            err = relative_rmse(image.radiance.astype(np.float64), truth)
            mean_ratio = float(image.radiance.mean() / truth.mean())
            entry = {"photons": n, "trace_seconds": photons.seconds, "scattered_per_photon": photons.scattered / max(
                photons.entered, 1), "render_seconds_full": full.fluence_seconds + full.render_seconds,
                "fluence_seconds_full": full.fluence_seconds, "render_seconds_small":
                image.fluence_seconds + image.render_seconds, "relative_rmse": err, "mean_ratio": mean_ratio}  # fmt: skip
            entry["seconds_small"] = entry["trace_seconds"] + entry["render_seconds_small"]
            entry["seconds_full"] = entry["trace_seconds"] + entry["render_seconds_full"]
            row["ours"].append(entry)
            print(f"  ours {millions:g} M photons: traced {photons.seconds:.2f} s ({entry['scattered_per_photon']:.2f} "
                  f"scatterings a photon); image {args.size}^2 {entry['render_seconds_full']:.2f} s (fluence "
                  f"{full.fluence_seconds:.2f}); {args.error_size}^2 error {err:.4f} (mean x{mean_ratio:.3f})")  # fmt: skip
        trace_specular_photons(medium, LIGHT, 1000, seed=99)  # build the kernels outside the timing
        render_specular_photons(trace_specular_photons(medium, LIGHT, 1000, seed=99), camera_for(medium, 8))
        row["specular"] = []
        for millions in args.specular_photons:
            n = int(round(millions * 1e6))
            photons = trace_specular_photons(medium, LIGHT, n, seed=1)
            image = render_specular_photons(photons, small)
            full = render_specular_photons(photons, big)
            err = relative_rmse(image.radiance.astype(np.float64), truth)
            stored = len(photons.records)
            diffuse_trace = next((o["trace_seconds"] for o in row["ours"] if o["photons"] == n), None)
            entry = {"photons": n, "trace_seconds": photons.seconds, "stored_photons": stored,
                     "o_buffer_bytes": photons.nbytes, "bytes_per_stored_photon": photons.records.nbytes / max(stored, 1),
                     "bytes_per_site": photons.starts.nbytes / len(photons.starts),
                     "trace_over_diffuse": photons.seconds / diffuse_trace if diffuse_trace else None,
                     "render_seconds_full": full.fluence_seconds + full.render_seconds,
                     "estimate_seconds_full": full.fluence_seconds,
                     "render_seconds_small": image.fluence_seconds + image.render_seconds, "relative_rmse": err,
                     "mean_ratio": float(image.radiance.mean() / truth.mean())}  # fmt: skip
            entry["seconds_small"] = entry["trace_seconds"] + entry["render_seconds_small"]
            entry["seconds_full"] = entry["trace_seconds"] + entry["render_seconds_full"]
            row["specular"].append(entry)
            ratio = f", {entry['trace_over_diffuse']:.1f}x the diffuse trace" if diffuse_trace else ""
            print(f"  ours specular {millions:g} M photons: traced {photons.seconds:.2f} s{ratio}; O-buffer "
                  f"{photons.nbytes / 2**20:.1f} MiB ({stored} stored, {entry['bytes_per_stored_photon']:.0f} bytes each, "
                  f"{entry['bytes_per_site']:.0f} a site); image {args.size}^2 {entry['render_seconds_full']:.2f} s "
                  f"(estimate {full.fluence_seconds:.2f}); {args.error_size}^2 error {err:.4f} "
                  f"(mean x{entry['mean_ratio']:.3f})")  # fmt: skip
        for spp in args.mitsuba_spp:
            image, seconds = mitsuba_render(mi, small, medium, grid, grid_box, sigma_a, sigma_s, spp, seed=1)
            err = relative_rmse(image, truth)
            row["mitsuba"].append({"spp": spp, "seconds": seconds, "seconds_full_scaled": seconds * scale,
                                   "relative_rmse": err})  # fmt: skip
            print(f"  mitsuba {spp} spp: {seconds:.2f} s at {args.error_size}^2 ({seconds * scale:.1f} s at "
                  f"{args.size}^2, scaled by the pixels), error {err:.4f}")  # fmt: skip
        doc["scenes"][name] = row
    _plot(doc, args.out.with_suffix(".png"))
    save_result(doc, args.out)


def _plot(doc: dict, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for (name, row), colour in zip(doc["scenes"].items(), ("C0", "C1", "C2"), strict=False):
        ours = row["ours"]
        ax.loglog([o["seconds_full"] for o in ours], [o["relative_rmse"] for o in ours], "o-", color=colour,
                  label=f"{name}: diffuse photons on FCC links")  # fmt: skip
        if row.get("specular"):
            spec = row["specular"]
            ax.loglog([o["seconds_full"] for o in spec], [o["relative_rmse"] for o in spec], "^-.", color=colour,
                      label=f"{name}: specular photons, FCC O-buffer")  # fmt: skip
        m = row["mitsuba"]
        ax.loglog([e["seconds_full_scaled"] for e in m], [e["relative_rmse"] for e in m], "s--", color=colour,
                  label=f"{name}: Mitsuba volpath (time scaled from {doc['error_size']}²)")  # fmt: skip
        ax.axhline(row["truth_noise"], color=colour, lw=0.6, ls=":")
    ax.set_xlabel(f"seconds for a {doc['size']}² image (2 cores); error measured at {doc['error_size']}²")
    ax.set_ylabel(f"RMS error / mean (truth: Mitsuba {doc['truth_spp']} spp)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
