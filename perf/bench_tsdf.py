"""TSDF fusion: the ``tsdf_integrate`` kernel per backend against the NumPy reference, in voxel-view updates per
second (the whole call, NumPy in and out, as ``ibmgpu.fuse_tsdf`` makes it for each launch of views). The views
are V cameras on a circle around an N^3 grid looking at its centre, each with a 640 x 480 depth map of a plane
through the centre plus noise (the band crosses every view) and a uniform weight. Usage: ``python
perf/bench_tsdf.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

from ibmgpu import backends  # noqa: E402

WIDTH, HEIGHT = 640, 480


def views(n: int, n_views: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 3, 4) index-space projections, (V, H, W) depths and weights, float32."""
    rng = np.random.default_rng(0)
    focal = 1.2 * WIDTH
    K = np.array([[focal, 0, (WIDTH - 1) / 2], [0, focal, (HEIGHT - 1) / 2], [0, 0, 1]])
    centre = np.full(3, n / 2)
    Q = np.zeros((n_views, 3, 4))
    for view in range(n_views):
        a = 2 * np.pi * view / n_views
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        Q[view] = K @ np.hstack([R, -(R @ (centre - 1.5 * n * R[2]))[:, None]])
    depth = 1.5 * n + rng.normal(0, 0.5, (n_views, HEIGHT, WIDTH))
    return Q.astype(np.float32), depth.astype(np.float32), np.full(depth.shape, 0.5, np.float32)


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    device = args.device
    sizes = harness.by_machine(args, quick=(32,), gpu=(256, 512), cpu=(64, 128))
    n_views = 4 if args.quick else 8
    repeats = 2 if args.quick else 5
    names = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    timings = []
    for n in sizes:
        Q, depth, weight = views(n, n_views)
        start = (np.ones((n, n, n), np.float32), np.zeros((n, n, n), np.float32))
        reference = None
        for name in names:
            if name == "numpy" and n > 64:
                continue  # minutes per call: the reference is timed at the smaller size
            call = partial(backends.resolve("tsdf_integrate", name, device), *start, Q, depth, weight, 3.0, 64.0)
            stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, name, device))
            result = np.asarray(call()[0], np.float64)
            reference = result if reference is None else reference
            worst = float(np.max(np.abs(result - reference)))
            case = f"tsdf_integrate {n}^3 x {n_views} views"
            updates = float(n) ** 3 * n_views
            timings.append(
                harness.Timing(
                    "tsdf",
                    case,
                    f"ibmgpu-{name}",
                    device,
                    updates,
                    "voxel-view update",
                    **stats,
                    extra={"max_abs_difference_to_first": worst},
                )  # fmt: skip
            )
            print(
                f"{case:32s} {name:8s} {stats['median_s']:.4f} s  {updates / stats['median_s']:.3g} updates/s"
                f"  max |diff| to the first: {worst:.2g}",
                flush=True,
            )
    harness.write_results("tsdf", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
