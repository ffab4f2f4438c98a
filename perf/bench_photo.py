"""Photo-consistency: voxel tests per second for voxel colouring and space carving, every backend vs the reference.

Scene: the synthetic dented box (matte texture) seen by 16 cameras on a ring above it (so voxel colouring's
ordering constraint holds), 320x240. Colouring tests every voxel of the box (as Seitz & Dyer did, no silhouettes);
carving starts from the visual hull and counts the surface voxels it tests. Usage:
``python perf/bench_photo.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

import ibmgpu  # noqa: E402
from ibmgpu.synthetic import make_scene  # noqa: E402

HISTORICAL = "Seitz & Dyer 1997: 7.6 M voxels tested in 7 min on a 250 MHz SGI Indigo2 (~18 k voxel tests/s)"


def coloring(scene, grid, backend, device):
    return ibmgpu.voxel_coloring(scene.cameras, scene.images, grid, backend=backend, device=device)


def carving(scene, grid, backend, device):
    return ibmgpu.space_carving(
        scene.cameras, scene.images, grid, masks=scene.masks, backend=backend, device=device, max_rounds=3
    )


def run(device: str, coloring_sizes, carving_sizes, repeats: int) -> list[harness.Timing]:
    scene = make_scene("dented_box", 16, width=320, height=240, elevation_deg=40, shading=False, noise=2.0)
    implementations = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    timings = []
    for algorithm, sizes in (("coloring", coloring_sizes), ("carving", carving_sizes)):
        for resolution in sizes:
            grid = scene.grid(resolution)
            for backend in implementations:
                if backend == "numpy" and resolution > (64 if algorithm == "coloring" else 32):
                    continue  # minutes per call: the reference is timed on the smallest size
                call = partial(coloring if algorithm == "coloring" else carving, scene, grid, backend, device)
                result = call()
                tests = grid.n_voxels if algorithm == "coloring" else result[1].tested
                stats = harness.time_call(
                    call,
                    repeats=1 if backend == "numpy" else repeats,
                    sync=partial(harness.synchronize, backend, device),
                )
                case = f"{algorithm} {resolution} ({'x'.join(map(str, grid.shape))}), 16 views"
                timings.append(harness.Timing("photo", case, f"ibmgpu-{backend}", device, tests, "voxel test", **stats))
                print(
                    f"{case:36s} {backend:8s} {stats['median_s']:.3f} s  {tests / stats['median_s']:.3g} tests/s",
                    flush=True,
                )
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    coloring_sizes, carving_sizes = harness.by_machine(
        args, quick=([32], [24]), gpu=([128, 196], [64, 128]), cpu=([64, 128], [32, 64])
    )
    print(HISTORICAL)
    timings = run(args.device, coloring_sizes, carving_sizes, repeats=2 if args.quick else 3)
    harness.write_results("photo", timings, args)
    print(HISTORICAL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
