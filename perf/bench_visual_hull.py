"""Visual hull, dense and octree: ibmgpu backends vs NumPy as a user writes it, Open3D's carve_silhouette and PyTorch.

Scene: a synthetic 48-view ring (640x480) of the concave dented box, or ``--scene oxford`` for the Oxford dinosaur
(36 views, chroma key, from ../shared/data). Work = voxels x views (nominal: early exit makes most voxel-view
pairs free). Usage: ``python perf/bench_visual_hull.py [--device cpu|cuda] [--quick] [--sizes 128,256]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
import torch_peers  # noqa: E402

import ibmgpu  # noqa: E402
from ibmgpu.synthetic import make_scene  # noqa: E402

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def load_views(name: str):
    """(cameras, masks (V, H, W) bool, box) of the benchmark scene."""
    if name == "oxford":
        from ibmgpu.silhouettes import chroma_key

        scene = ibmgpu.load_scene(SHARED / "oxford_dinosaur")
        masks = np.stack([chroma_key(image) for image in scene.images])
        return scene.cameras, masks, ibmgpu.silhouette_box(scene.cameras, masks, margin=0.05)
    scene = make_scene("dented_box", 48, width=640, height=480, elevation_deg=30.0)
    lo, hi = scene.solid.bbox()
    pad = 0.1 * (hi - lo)
    return scene.cameras, scene.masks, (lo - pad, hi + pad)


def numpy_by_hand(cameras, masks, grid) -> np.ndarray:
    """The hull as a NumPy user writes it: all voxel centres, one vectorised pass per view over the survivors."""
    centres = grid.centers().reshape(-1, 3)
    keep = np.ones(len(centres), bool)
    height, width = masks.shape[1:]
    for camera, mask in zip(cameras, masks, strict=True):
        alive = np.flatnonzero(keep)
        h = centres[alive] @ camera.P[:, :3].T + camera.P[:, 3]
        u = np.floor(h[:, 0] / h[:, 2] + 0.5).astype(np.int64)
        v = np.floor(h[:, 1] / h[:, 2] + 0.5).astype(np.int64)
        inside = (h[:, 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        background = np.zeros(len(alive), bool)
        background[inside] = ~mask[v[inside], u[inside]]
        keep[alive[background]] = False
    return keep.reshape(grid.shape)


def open3d_carve(cameras, masks, grid):
    import open3d as o3d

    size = grid.voxel_size * np.array(grid.shape)
    voxels = o3d.geometry.VoxelGrid.create_dense(grid.origin, np.zeros(3), grid.voxel_size, *size)
    for camera, mask in zip(cameras, masks, strict=True):
        parameters = o3d.camera.PinholeCameraParameters()
        K = camera.K
        parameters.intrinsic = o3d.camera.PinholeCameraIntrinsic(
            camera.width, camera.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        )
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = camera.R, camera.t
        parameters.extrinsic = extrinsic
        image = o3d.geometry.Image(mask.astype(np.float32))
        voxels.carve_silhouette(image, parameters, keep_voxels_outside_image=True)
    return voxels


def kernel_only(backend: str, cameras, masks, grid, device: str):
    """A zero-argument call launching just the dense kernel on views already on the device, output left there
    (what the GPU targets measure: no host preparation, no transfers)."""
    import importlib

    visual_hull_module = importlib.import_module("ibmgpu.visual_hull")
    module = importlib.import_module(f"ibmgpu.kernels.{backend}.visual_hull")
    silhouettes = visual_hull_module.stack_silhouettes(cameras, masks)
    order = visual_hull_module.discriminating_order(silhouettes)
    Q = visual_hull_module.index_projections([cameras[v] for v in order], grid)
    views = module.upload_hull_views(
        Q, np.ascontiguousarray(silhouettes[order]), np.zeros((1, 1, 1), np.int32), device=device
    )
    if backend == "warp":
        import warp as wp

        out = wp.empty(grid.shape, dtype=wp.uint8, device=device)
        no_mask = wp.zeros((1, 1), dtype=wp.uint32, device=device)
        inputs = [views.Q, views.silhouettes, views.counts, no_mask, 0, 0, 1]
        return partial(wp.launch, module.hull_dense_kernel, dim=grid.shape, inputs=inputs, outputs=[out], device=device)
    import taichi as ti

    out = ti.ndarray(ti.u8, grid.shape)
    no_mask = ti.ndarray(ti.u32, (1, 1))
    return partial(module.hull_dense_kernel, views.Q, views.silhouettes, views.counts, no_mask, 0, 0, 1, out)


def have_open3d() -> bool:
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def run(device: str, scene: str, dense_sizes, octree_sizes, repeats: int) -> list[harness.Timing]:
    cameras, masks, (lo, hi) = load_views(scene)
    views = len(cameras)
    timings = []
    accelerated = harness.runnable_backends(device)
    with_torch = harness.torch_peer_runs(device)
    P = np.stack([camera.P for camera in cameras])
    for kind, sizes in (("dense", dense_sizes), ("octree", octree_sizes)):
        for resolution in sizes:
            grid = ibmgpu.VoxelGrid.from_bbox(lo, hi, resolution)
            case = f"{kind} {resolution} ({'x'.join(map(str, grid.shape))}) x {views} views"
            calls = {}
            if device == "cpu" and kind == "dense":
                if resolution <= 256:
                    calls["numpy-by-hand"] = (partial(numpy_by_hand, cameras, masks, grid), "numpy")
                if resolution <= 128:
                    calls["ibmgpu-numpy"] = (
                        partial(ibmgpu.visual_hull, cameras, masks, grid, backend="numpy"),
                        "numpy",
                    )
                    if have_open3d():
                        calls["open3d"] = (partial(open3d_carve, cameras, masks, grid), "numpy")
            if with_torch and kind == "dense" and resolution <= (512 if device != "cpu" else 256):
                # one pass over the whole grid per view: ~40 B per voxel of temporaries, so 1024^3 does not fit
                torch_call = partial(
                    torch_peers.visual_hull, P, masks, grid.origin, grid.voxel_size, grid.shape, device
                )
                calls["pytorch"] = (torch_call, "torch")
            for backend in accelerated:
                if kind == "dense":
                    call = partial(ibmgpu.visual_hull, cameras, masks, grid, backend=backend, device=device)
                else:
                    call = partial(ibmgpu.visual_hull_octree, cameras, masks, grid, backend=backend, device=device)
                calls[f"ibmgpu-{backend}"] = (call, backend)
                if kind == "dense" and device != "cpu":
                    calls[f"ibmgpu-{backend}-kernel-only"] = (
                        kernel_only(backend, cameras, masks, grid, device),
                        backend,
                    )
            for name, (call, backend) in calls.items():
                slow = name in ("ibmgpu-numpy", "open3d", "numpy-by-hand") or (name == "pytorch" and device == "cpu")
                stats = harness.time_call(
                    call, repeats=1 if slow else repeats, sync=partial(harness.synchronize, backend, device)
                )
                extra = {}
                if name.startswith("ibmgpu") and kind == "octree" and "kernel" not in name:
                    extra["cells_tested"] = call().cells_tested
                timings.append(
                    harness.Timing(
                        "visual_hull", case, name, device, grid.n_voxels * views, "voxel·view", **stats, extra=extra
                    )
                )
                print(f"{case:40s} {name:16s} {stats['median_s']:.4f} s", flush=True)
    return timings


def main(argv=None) -> int:
    parser = harness.benchmark_arguments(__doc__)
    parser.add_argument("--scene", choices=["synthetic", "oxford"], default="synthetic")
    parser.add_argument("--dense", default=None, help="dense resolutions, e.g. 128,256")
    parser.add_argument("--octree", default=None, help="octree resolutions, e.g. 256,512")
    args = parser.parse_args(argv)
    gpu = args.device != "cpu"
    dense = args.dense or ("64" if args.quick else ("128,256,512,1024" if gpu else "128,256"))
    octree = args.octree or ("64" if args.quick else ("256,512,1024" if gpu else "128,256,512"))
    timings = run(
        args.device,
        args.scene,
        [int(n) for n in dense.split(",")],
        [int(n) for n in octree.split(",")],
        repeats=3 if args.quick else 5,
    )
    harness.write_results(f"visual_hull-{args.scene}", timings, args, cpu_baseline="numpy-by-hand")
    return 0


if __name__ == "__main__":
    sys.exit(main())
