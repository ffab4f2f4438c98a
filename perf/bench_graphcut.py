"""Volumetric graph cut: energy setup (distance transform, photo-consistency, n-links) per backend against the
NumPy reference, and the max-flow (PyMaxflow, the peer a user would pick) on the same band.

Scene: the synthetic dented box from two rings of 12 cameras (above and below), 320x240; the band is the hull
voxels within 0.3 of its surface. Usage: ``python perf/bench_graphcut.py [--device cpu|cuda] [--quick]``.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

from ibmgpu.graphcut import GraphCutOptions, graph_cut_energy, minimum_cut  # noqa: E402
from ibmgpu.synthetic import dented_box_scene  # noqa: E402
from ibmgpu.visual_hull import visual_hull  # noqa: E402

OPTIONS = GraphCutOptions(offset=0.3, balloon=4.5)


def setup_work(scene, hull, options: GraphCutOptions, energy, sample: int = 2000) -> tuple[float, float]:
    """(flops, bytes) per band voxel of the setup, counted on a sample of the band: per voxel the patches sampled
    (every visible view as a reference, plus its partners within the pair angle) x 25 samples x (projection 23 +
    bilinear 10 flops) + 100 for each patch's normalisation; the grid passes (3 distance passes, rho, 3 weights)
    move 40 B per grid voxel, spread over the band."""
    from ibmgpu.kernels.numpy.graphcut import outward_normals

    from ibmgpu.graphcut import inside_distance

    occupancy = np.pad(hull.occupancy, 1)
    distance = inside_distance(occupancy, backend="auto")
    band = np.argwhere(energy.band)
    chosen = band[np.random.default_rng(0).choice(len(band), min(sample, len(band)), replace=False)]
    h = hull.grid.voxel_size
    centres = np.array([(c.center - (hull.grid.origin - h)) / h for c in scene.cameras])
    towards = centres[None] - (chosen + 0.5)[:, None]
    towards /= np.linalg.norm(towards, axis=2, keepdims=True)
    visible = np.sum(towards * outward_normals(distance, chosen)[:, None], axis=2) > np.cos(
        np.radians(options.max_angle_deg)
    )
    near = np.einsum("nvc,nwc->nvw", towards, towards) > np.cos(np.radians(options.max_pair_angle_deg))
    partners = (near & visible[:, :, None] & visible[:, None, :]).sum(axis=2) - 1  # each view is its own neighbour
    patches = np.where(visible, 1 + partners, 0).sum(axis=1).mean()
    flops = patches * (25 * 33 + 100)
    return float(flops), 40.0 * occupancy.size / len(band)


def warp_kernel_only(scene, hull, options: GraphCutOptions, energy, device: str):
    """A zero-argument call launching just Warp's setup kernels on inputs already on the device, outputs left
    there: the three distance passes, rho's patch correlation over the voxels near the band, the n-link weights
    (from the rho the host computed: the score -> rho map is elementwise). What a device-resident setup pays, next
    to the whole call that takes NumPy in and gives NumPy out."""
    import warp as wp
    from ibmgpu.kernels.warp import graphcut as kernels
    from ibmgpu.kernels.warp._common import to_device

    from ibmgpu.graphcut import VoxelGrid, _dilate, inside_distance, neighbourhood, view_arguments

    h = hull.grid.voxel_size
    occupancy = np.pad(hull.occupancy, 1)
    grid_shape = occupancy.shape
    padded = VoxelGrid(hull.grid.origin - h, h, grid_shape)
    squared = np.zeros(grid_shape, np.float32)
    squared[occupancy] = np.inf
    passes = []
    source = to_device(squared, wp.float32, device)
    for axis in range(3):
        others = [n for a, n in enumerate(grid_shape) if a != axis]
        length = grid_shape[axis]
        out = wp.empty(grid_shape, dtype=wp.float32, device=device)
        scratch = [
            wp.empty((others[0] * others[1], length), dtype=wp.int32, device=device),
            wp.empty((others[0] * others[1], length + 1), dtype=wp.float32, device=device),
        ]
        passes.append((tuple(others), [source, axis, length, others[1], *scratch], out))
        source = out
    distance = to_device(inside_distance(occupancy, backend="warp", device=device), wp.float32, device)
    voxels = np.argwhere(_dilate(energy.band)).astype(np.int32)
    n = len(voxels)
    photo_inputs = [
        *(
            to_device(array, dtype, device)
            for array, dtype in zip(
                view_arguments(scene.cameras, scene.images, padded),
                (wp.float32, wp.float32, wp.vec3, wp.float32),
                strict=True,
            )
        ),
        distance,
        to_device(voxels, wp.int32, device),
        *options.kernel_arguments(),
    ]
    photo_outputs = [wp.empty(n, dtype=wp.float32, device=device), wp.empty(n, dtype=wp.int32, device=device)]
    offsets, factors = neighbourhood(options.connectivity)
    rho = to_device(energy.rho, wp.float32, device)
    weight_inputs = [rho, to_device(offsets, wp.int32, device), to_device(factors * h**2, wp.float32, device)]
    weights = wp.empty((len(offsets), *grid_shape), dtype=wp.float32, device=device)

    def launch():
        for dim, inputs, out in passes:
            wp.launch(kernels.distance_pass_kernel, dim=dim, inputs=inputs, outputs=[out], device=device)
        wp.launch(kernels.photo_consistency_kernel, dim=n, inputs=photo_inputs, outputs=photo_outputs, device=device)
        wp.launch(
            kernels.edge_weights_kernel, dim=weights.shape, inputs=weight_inputs, outputs=[weights], device=device
        )

    return launch


def run(device: str, sizes, reference_size: int, repeats: int) -> list[harness.Timing]:
    scene = dented_box_scene(320, 240)
    images = list(scene.images)
    implementations = (["numpy"] if device == "cpu" else []) + harness.runnable_backends(device)
    timings = []
    for resolution in sizes:
        hull = visual_hull(scene.cameras, scene.masks, scene.grid(resolution))
        energy = graph_cut_energy(scene.cameras, images, hull, OPTIONS, backend="auto", device=device)
        n_band = int(energy.band.sum())
        case = f"{resolution} ({'x'.join(map(str, hull.grid.shape))}), band {n_band}, 24 views"
        flops, nbytes = setup_work(scene, hull, OPTIONS, energy)
        work_model = {"flops_per_unit": flops, "bytes_per_unit": nbytes}
        for backend in implementations:
            if backend == "numpy" and resolution > reference_size:
                continue  # the reference's O(n) per voxel distance pass: timed on the smallest size
            call = partial(graph_cut_energy, scene.cameras, images, hull, OPTIONS, backend=backend, device=device)
            stats = harness.time_call(
                call, repeats=1 if backend == "numpy" else repeats, sync=partial(harness.synchronize, backend, device)
            )
            stages = call().timings
            timings.append(
                harness.Timing(
                    "graphcut",
                    f"setup {case}",
                    f"ibmgpu-{backend}",
                    device,
                    n_band,
                    "band voxel",
                    **stats,
                    extra=work_model,
                )
            )
            print(
                f"setup {case:44s} {backend:8s} {stats['median_s']:.3f} s  "
                + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()),
                flush=True,
            )
        if "warp" in implementations and device != "cpu":
            call = warp_kernel_only(scene, hull, OPTIONS, energy, device)
            stats = harness.time_call(call, repeats=repeats, sync=partial(harness.synchronize, "warp", device))
            timings.append(
                harness.Timing(
                    "graphcut",
                    f"setup {case}",
                    "ibmgpu-warp-kernel-only",
                    device,
                    n_band,
                    "band voxel",
                    **stats,
                    extra=work_model,
                )
            )
            print(f"setup {case:44s} warp kernels only {stats['median_s']:.4f} s", flush=True)
        if device == "cpu":
            solve = partial(minimum_cut, energy)
            stats = harness.time_call(solve, repeats=repeats)
            timings.append(
                harness.Timing("graphcut", f"max-flow {case}", "pymaxflow", "cpu", n_band, "band voxel", **stats)
            )
            print(f"max-flow {case:41s} pymaxflow {stats['median_s']:.3f} s", flush=True)
    return timings


def main(argv=None) -> int:
    args = harness.benchmark_arguments(__doc__).parse_args(argv)
    sizes, reference_size = harness.by_machine(args, quick=([32], 32), gpu=([128, 256], 0), cpu=([48, 96], 48))
    timings = run(args.device, sizes, reference_size, repeats=2 if args.quick else 3)
    harness.write_results("graphcut", timings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
