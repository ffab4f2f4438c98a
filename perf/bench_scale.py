"""Scale-out of the visual hull (in memory, tiled in one process, and on 1 and 2 Dask workers, LocalCluster) and of
the plane sweeps (one task per reference view; in this process, and on 1 and 2 workers).

Scene: bench_visual_hull.py's synthetic 48-view ring (640x480) of the dented box. Each Dask run uses a LocalCluster
of single-threaded worker processes, started once before its timings (start-up reported apart as
``cluster_start_s``; the warm-up call also compiles the kernels on every worker). Reported per run: time (median),
peak resident memory per worker (ru_maxrss, MiB; the process's lifetime peak, so it includes the warm-up) and the
payload moved: bytes of the masks scattered to the workers plus the packed tile results gathered (counted here),
and Dask's own count of the bytes the workers sent to each other and to the client in the timed call
(``dask_worker_bytes_sent``, ``Worker.transfer_outgoing_bytes_total``). Work = voxels x views.

Sweeps: a synthetic 16-view ring of the textured sphere written as a scene folder (the workers read its PNGs), every
view a reference with its two nearest sources, fused into points; work = pixels x planes x sources. On the Warp
backend by default: its CPU kernels run on one thread, so a worker's speed does not depend on how many workers
share the cores (Taichi's threads would). Usage: ``python perf/bench_scale.py [--quick] [--sizes 128,256]
[--tile 64] [--backend auto] [--numpy-sizes 64] [--sweep-size 320x240] [--sweep-backend warp]``.
"""

from __future__ import annotations

import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
from bench_visual_hull import load_views  # noqa: E402

import ibmgpu  # noqa: E402
from ibmgpu.tiles import Tiling, tiled_visual_hull  # noqa: E402


def _peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _worker_bytes_sent(client) -> int:
    """Dask's own count of the bytes the workers have sent (to each other and to the client: ``get_data``
    transfers, ``Worker.transfer_outgoing_bytes_total``), summed over the workers."""
    return int(sum(client.run(lambda dask_worker: dask_worker.transfer_outgoing_bytes_total).values()))


def run(cases, tile: int | None, repeats: int) -> list[harness.Timing]:
    """Timings of every (resolution, backend) in ``cases``; tiles of ``tile`` voxels a side (None: a quarter of the
    resolution, some 48 tiles)."""
    import distributed

    cameras, masks, (lo, hi) = load_views("synthetic")
    views = len(cameras)
    timings = []
    for resolution, backend in cases:
        name = ibmgpu.backends.choose_backend(backend, "cpu", "visual_hull")
        side = tile or max(8, resolution // 4)
        grid = ibmgpu.VoxelGrid.from_bbox(lo, hi, resolution)
        case = f"hull {resolution} ({'x'.join(map(str, grid.shape))}) x {views} views, tile {side}, {name}"
        work = grid.n_voxels * views
        expected = ibmgpu.visual_hull(cameras, masks, grid, backend=name).occupancy
        calls = {
            "in-memory": (partial(ibmgpu.visual_hull, cameras, masks, grid, backend=name), None),
            "tiled-1-process": (partial(tiled_visual_hull, cameras, masks, grid, tile=side, backend=name), None),
        }
        for label, (call, _) in calls.items():
            stats = harness.time_call(call, repeats=repeats)
            result = call()
            occupancy = result.occupancy if label == "in-memory" else result.result.occupancy
            extra = {"identical": bool(np.array_equal(occupancy, expected)), "peak_rss_mib": _peak_rss_mib()}
            timings.append(harness.Timing("scale", case, label, "cpu", work, "voxel·view", **stats, extra=extra))
            print(f"{case:60s} {label:18s} {stats['median_s']:.3f} s", flush=True)
        for workers in (1, 2):
            label = f"dask-{workers}-worker{'s' if workers > 1 else ''}"
            started = time.perf_counter()
            with distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            ) as cluster, distributed.Client(cluster) as client:  # fmt: skip
                cluster_start = time.perf_counter() - started
                call = partial(tiled_visual_hull, cameras, masks, grid, tile=side, backend=name, client=client)
                stats = harness.time_call(call, repeats=repeats)
                before = _worker_bytes_sent(client)
                result = call()
                sent = _worker_bytes_sent(client) - before
                peaks = sorted(client.run(_peak_rss_mib).values())
            tiles = len(Tiling(grid.shape, (side,) * 3))
            moved = workers * np.asarray(masks).size + sum(
                -(-int(np.prod(np.minimum(side, np.array(grid.shape) - np.array(b) * side))) // 8)
                for b in np.ndindex(*Tiling(grid.shape, (side,) * 3).counts)
            )
            extra = {
                "identical": bool(np.array_equal(result.result.occupancy, expected)),
                "workers": workers,
                "tiles": tiles,
                "peak_rss_mib_per_worker": peaks,
                "payload_bytes": int(moved),
                "dask_worker_bytes_sent": sent,
                "cluster_start_s": cluster_start,
            }
            timings.append(harness.Timing("scale", case, label, "cpu", work, "voxel·view", **stats, extra=extra))
            print(f"{case:60s} {label:18s} {stats['median_s']:.3f} s  peak {peaks} MiB, workers sent {sent} B",
                  flush=True)  # fmt: skip
    return timings


def run_sweeps(width: int, height: int, backend: str, repeats: int, folder: Path) -> list[harness.Timing]:
    """Timings of the 16 plane sweeps of the sphere ring in this process and on 1 and 2 Dask workers."""
    import distributed

    from ibmgpu.pipelines import Execution, scene_stereo
    from ibmgpu.stereo import PlaneSweepOptions
    from ibmgpu.synthetic import make_scene

    scene = ibmgpu.load_scene(make_scene("sphere", 16, width=width, height=height).write(folder / "sweep_scene"))
    planes = PlaneSweepOptions().n_planes
    work = len(scene) * width * height * planes * 2
    case = f"sweeps 16 refs {width}x{height} x {planes} planes x 2 sources, {backend}"
    execution = Execution(backend=backend)
    expected = scene_stereo(scene, fuse={}, execution=execution)
    timings = []
    for workers in (0, 1, 2):
        label = "in-memory" if not workers else f"dask-{workers}-worker{'s' if workers > 1 else ''}"
        cluster = None
        if workers:
            started = time.perf_counter()
            cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = distributed.Client(cluster)
            cluster_start = time.perf_counter() - started
        call = partial(scene_stereo, scene, fuse={}, client=client if workers else None, execution=execution)
        stats = harness.time_call(call, repeats=repeats)
        before = _worker_bytes_sent(client) if workers else 0
        result = call()
        sent = _worker_bytes_sent(client) - before if workers else 0
        extra = {
            "identical": all(
                np.array_equal(a.depth, b.depth, equal_nan=True)
                for a, b in zip(result.maps, expected.maps, strict=True)
            ),
            "fused_points": len(result.fused[0]),
        }
        if workers:
            extra |= {"workers": workers, "cluster_start_s": cluster_start, "dask_worker_bytes_sent": sent}
            extra["peak_rss_mib_per_worker"] = sorted(client.run(_peak_rss_mib).values())
            client.close()
            cluster.close()
        timings.append(harness.Timing("scale", case, label, "cpu", work, "pixel·plane·source", **stats, extra=extra))
        print(f"{case:60s} {label:18s} {stats['median_s']:.3f} s", flush=True)
    return timings


def main(argv=None) -> int:
    parser = harness.benchmark_arguments(__doc__)
    parser.add_argument("--sizes", default=None, help="resolutions, e.g. 128,256")
    parser.add_argument("--tile", type=int, default=None, help="tile side (default: a quarter of the resolution)")
    parser.add_argument("--backend", default="auto", help="kernel backend of --sizes (auto: the fastest here)")
    parser.add_argument("--numpy-sizes", default=None, help="resolutions also run on the single-threaded NumPy "
                        "backend, whose scaling is not blurred by a backend's own threads (default: 64)")  # fmt: skip
    parser.add_argument("--sweep-size", default=None, help="the sweeps' image size WxH (default 320x240)")
    parser.add_argument("--sweep-backend", default="warp", help="the sweeps' kernel backend (default warp)")
    args = parser.parse_args(argv)
    if args.device != "cpu":
        raise SystemExit("bench_scale runs on the CPU (one GPU per worker is issue 19's later slice)")
    sizes = args.sizes or ("64" if args.quick else "128,256")
    numpy_sizes = args.numpy_sizes or ("32" if args.quick else "64")
    cases = [(int(n), args.backend) for n in sizes.split(",")] + [(int(n), "numpy") for n in numpy_sizes.split(",")]
    timings = run(cases, args.tile, repeats=2 if args.quick else 3)
    width, height = map(int, (args.sweep_size or ("96x72" if args.quick else "320x240")).split("x"))
    with tempfile.TemporaryDirectory() as folder:
        timings += run_sweeps(width, height, args.sweep_backend, 2 if args.quick else 3, Path(folder))
    harness.write_results("scale", timings, args, cpu_baseline="in-memory")
    return 0


if __name__ == "__main__":
    sys.exit(main())
