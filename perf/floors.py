"""Floors: the time a benchmark's work needs at the machine's measured peak, and achieved ÷ floor.

A floor is ``max(flops / peak_flops, bytes / peak_bandwidth)`` for the arithmetic and the memory traffic the
*algorithm* must do per unit of work (counted below, per family), whatever the implementation; achieved ÷ floor
is ``floor / median`` (1.0 = at the machine's limit). Peaks are measured on the machine itself:

- CPU: bandwidth = a NumPy copy of 256 MiB (read + write counted), FLOP/s = a float32 NumPy matmul of 2048²
  (BLAS on every core; 2 n³ flops). Both are what NumPy reaches, a practical peak rather than the data sheet's.
- GPU (``--device cuda``): a Warp device-to-device copy kernel over 1 GiB (read + write) and an FMA-bound Warp
  kernel (8 independent multiply-add chains per thread, 2 flops each) — what a kernel of ours can reach.

Usage: ``python perf/floors.py [--device cpu] [--reuse-peaks]`` measures the peaks (or takes those stored in
``floors-DEVICE.json``) and prints achieved ÷ floor for every result file of that device in ``perf/results/``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

# Per unit of work: (flops, bytes that must cross memory). A multiply-add counts 2, a division or a square root 1.
WORK_MODELS: dict[str, tuple[float, float, str]] = {
    # point x view: 3 rows of a 3x4 matrix times (X, 1) = 9 multiply-adds + 3 adds, 2 divisions; (u, v, depth)
    # float32 written per point x view (the points are read once per point, amortised over the views)
    "projection": (23.0, 12.0, "project a point: 3 rows x (3 FMA + 1 add), 2 divisions; write u, v, depth"),
    # voxel x view (nominal): the voxel centre projected (as above, no depth written) and one silhouette byte
    # read from cache; the occupancy byte per voxel is amortised over the views
    "visual_hull": (23.0, 0.0, "project a voxel centre, look up one silhouette pixel (cached)"),
    # sample = pixel x plane x source view: homography (3 rows x 2 FMA + 1 add, 2 divisions), bilinear (3 lerps =
    # 6 flops + 4 weights), 4 terms (3 products), window sums by running sums in 2 passes (4 terms x 2 passes x
    # add + subtract = 16), the cost (NCC per source: 3 products, 3 subtractions, a square root and a division =
    # 10); the reduction is per pixel x plane, the images stay in cache
    "sweep": (58.0, 0.0, "warp, bilinear sample, 4 terms, two running-sum passes, per-source NCC"),
    # voxel test (colouring / carving, 16 views in the bench): per view the 8 corners projected for the footprint
    # (8 x 23); the footprint's pixels (a few at these sizes) are read from cache and are not counted
    "photo": (16 * 8 * 23.0, 0.0, "16 views x 8 corner projections (footprints); pixel reads cached"),
}


def measure_cpu_peaks(repeats: int = 5) -> dict:
    """Bandwidth (bytes/s) of a 256 MiB NumPy copy and float32 matmul FLOP/s, best of ``repeats``."""
    a = np.ones(64 << 20, np.float32)
    b = np.empty_like(a)
    copy = min(_timed(lambda: np.copyto(b, a)) for _ in range(repeats))
    n = 2048
    x = np.random.default_rng(0).random((n, n), dtype=np.float32)
    x @ x
    matmul = min(_timed(lambda: x @ x) for _ in range(repeats))
    return {"bandwidth": 2 * a.nbytes / copy, "flops": 2 * n**3 / matmul}


def measure_warp_peaks(device: str, megabytes: int = 1024, threads: int = 1 << 22, steps: int = 1024) -> dict:
    """Bandwidth of a copy kernel and FLOP/s of an FMA-bound kernel, run by Warp on ``device`` (best of 5)."""
    import warp as wp

    from ibmgpu import backends

    backends.start_backend("warp", device)
    kernels = _warp_probe_kernels()
    n = megabytes << 18  # float32 values
    source = wp.ones(n, dtype=wp.float32, device=device)
    target = wp.empty(n, dtype=wp.float32, device=device)
    out = wp.empty(threads, dtype=wp.float32, device=device)

    def copy():
        wp.launch(kernels["copy"], dim=n, inputs=[source], outputs=[target], device=device)
        wp.synchronize_device(device)

    def fma():
        wp.launch(kernels["fma"], dim=threads, inputs=[steps], outputs=[out], device=device)
        wp.synchronize_device(device)

    copy(), fma()  # compile and warm up
    copy_s = min(_timed(copy) for _ in range(5))
    fma_s = min(_timed(fma) for _ in range(5))
    return {"bandwidth": 2 * 4 * n / copy_s, "flops": threads * steps * 8 * 2 / fma_s}


def _warp_probe_kernels() -> dict:
    import warp as wp

    @wp.kernel
    def copy_kernel(source: wp.array(dtype=wp.float32), target: wp.array(dtype=wp.float32)):
        i = wp.tid()
        target[i] = source[i]

    @wp.kernel
    def fma_kernel(steps: int, out: wp.array(dtype=wp.float32)):
        i = wp.tid()
        x = wp.vec4(float(i) * 1.0e-9, 1.0, 2.0, 3.0)
        y = wp.vec4(0.5, 0.25, 0.125, 0.0625)
        for _ in range(steps):  # 8 independent chains: x = x * a + b, y = y * a + b (each lane 2 flops)
            x = wp.cw_mul(x, wp.vec4(0.999)) + wp.vec4(1.0e-3)
            y = wp.cw_mul(y, wp.vec4(0.999)) + wp.vec4(1.0e-3)
        out[i] = x[0] + x[1] + x[2] + x[3] + y[0] + y[1] + y[2] + y[3]

    return {"copy": copy_kernel, "fma": fma_kernel}


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def floor_seconds(family: str, work: float, peaks: dict, extra: dict | None = None) -> float | None:
    """The floor of ``work`` units of a family, or None when the family has no model. A benchmark may count its
    case's work itself (``extra`` with ``flops_per_unit`` and ``bytes_per_unit``: the graph cut, whose work depends
    on how many views see each voxel)."""
    if extra and "flops_per_unit" in extra:
        flops, nbytes = extra["flops_per_unit"], extra["bytes_per_unit"]
    elif family in WORK_MODELS:
        flops, nbytes, _ = WORK_MODELS[family]
    else:
        return None
    return max(work * flops / peaks["flops"], work * nbytes / peaks["bandwidth"])


def report(device: str, reuse_peaks: bool = False) -> str:
    tag = device.replace(":", "")
    if reuse_peaks:  # e.g. results of a GPU merged on another machine: the peaks that GPU measured
        peaks = json.loads((RESULTS / f"floors-{tag}.json").read_text())["peaks"]
    else:
        peaks = measure_cpu_peaks() if device == "cpu" else measure_warp_peaks(device)
    lines = [
        f"peaks ({device}): {peaks['bandwidth'] / 1e9:.1f} GB/s copy, "
        f"{peaks['flops'] / 1e9:.1f} GFLOP/s float32 " + ("matmul" if device == "cpu" else "FMA kernel"),
        "",
        "| family | case | implementation | median (s) | floor (s) | achieved ÷ floor |",
        "|---|---|---|---:|---:|---:|",
    ]
    for path in sorted(RESULTS.glob(f"*-{device.replace(':', '')}.json")):
        record = json.loads(path.read_text())
        for t in record.get("timings", []):  # (the floors file itself has none)
            floor = floor_seconds(t["family"], t["work"], peaks, t.get("extra"))
            if floor is None or t["device"] != device or path.name.startswith("floors-"):
                continue
            lines.append(
                f"| {t['family']} | {t['case']} | {t['implementation']} | {t['median_s']:.4g} | {floor:.3g} | "
                f"{floor / t['median_s']:.3f} |"
            )
    (RESULTS / f"floors-{tag}.json").write_text(json.dumps({"peaks": peaks, "models": WORK_MODELS}, indent=2))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--reuse-peaks", action="store_true", help="take the peaks from floors-DEVICE.json")
    args = parser.parse_args(argv)
    table = report(args.device, args.reuse_peaks)
    (RESULTS / f"floors-{args.device.replace(':', '')}.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
