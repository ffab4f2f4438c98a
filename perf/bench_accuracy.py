"""Accuracy: every surface method with default options on synthetic scenes of several kinds, against the truth.

Rows scene x method: accuracy (the 90th percentile of the distance from the result's surface voxel centres, or the
fused stereo points, to the analytic surface, in voxels), its ratio to the visual hull's (the baseline every method
must beat: below 1), completeness (the share of the true surface that at least 2 views see lying within 2 voxels
of the result) and the time of the call. The measures and the scenes are :mod:`ibmgpu.synthetic`'s
(:func:`ibmgpu.synthetic.accuracy_completeness`), the same as tests/test_photo_defaults.py and
tests/test_graphcut_defaults.py use; masks come from the renderer. Every method runs through its public API with
its default options (the data-driven thresholds, band and balloon of issue 15); one that raises gets a row saying
so. Voxel colouring runs only where a plane separates the cameras from the volume (its layer order); stereo is a
plane sweep of every view against its two nearest (the ``stereo --fuse`` defaults), depth range from the grid's
box, fused by :func:`ibmgpu.fuse_depth_maps` into points or by :func:`ibmgpu.fuse_tsdf` into a TSDF closed by the
hull (its solid voxels measured like the other volumes'; its time is the fusion's alone when the points row ran the
sweeps). Each method is warmed up once on a small grid first (kernel compiles
are not counted). Usage: ``python perf/bench_accuracy.py [--device cpu|cuda] [--quick] [--methods M,...]``
(``--quick``: 32^3; ``--methods``: only these rows, e.g. ``"stereo fusion"``, printed, not written over the full
table; the hull always runs, as the baseline).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

import ibmgpu  # noqa: E402
from ibmgpu.errors import InputError  # noqa: E402
from ibmgpu.graphcut import GraphCutOptions, volumetric_graph_cut  # noqa: E402
from ibmgpu.grid import VoxelGrid  # noqa: E402
from ibmgpu.photo import separating_direction  # noqa: E402
from ibmgpu.synthetic import (  # noqa: E402
    DimpledDisc,
    PittedSphere,
    PocketedCylinder,
    Sphere,
    SyntheticScene,
    Torus,
    accuracy_completeness,
    floor_grid,
    point_accuracy_completeness,
    scene_depth_maps,
    scene_truth,
    textured_scene,
    two_ring_scene,
)

METHODS = ("hull", "colouring", "carving", "graph cut", "level set", "stereo fusion", "stereo tsdf")


@dataclass(frozen=True)
class SceneKind:
    """A scene of the table: what it tests, how it is built, and its grid."""

    name: str
    kind: str
    build: Callable[[], SyntheticScene]
    grid: Callable[[SyntheticScene, int], VoxelGrid]


def boxed(scene: SyntheticScene, resolution: int) -> VoxelGrid:
    return scene.grid(resolution, 0.08)


SCENES = (
    SceneKind(
        "sphere",
        "convex; full contrast, shading, noise 2",
        lambda: textured_scene(
            Sphere(radius=0.45), elevation=30, contrast=1.0, noise=2.0, shading=True, frequency=9.0, seed=11
        ),
        boxed,
    ),
    SceneKind(
        "pitted sphere",
        "concave (a pit no silhouette shows); full contrast, shading, noise 3",
        lambda: textured_scene(
            PittedSphere(), elevation=40, contrast=1.0, noise=3.0, shading=True, frequency=9.0, seed=1
        ),
        boxed,
    ),
    SceneKind(
        "thin torus",
        "thin parts (tube 0.12 of 0.88 across); full contrast, shading, noise 2",
        lambda: textured_scene(
            Torus(major_radius=0.38, minor_radius=0.06),
            elevation=35,
            contrast=1.0,
            noise=2.0,
            shading=True,
            frequency=12.0,
            seed=12,
        ),
        boxed,
    ),
    SceneKind(
        "pocketed cylinder",
        "concave, low contrast (25 %), no shading, noise 1",
        lambda: textured_scene(
            PocketedCylinder(), elevation=45, contrast=0.25, noise=1.0, shading=False, frequency=12.0, seed=13
        ),
        floor_grid,
    ),
    SceneKind(
        "dimpled disc",
        "concave both sides, image noise 12 levels, two rings (above and below)",
        lambda: two_ring_scene(DimpledDisc(), seed=14, noise=12.0),
        boxed,
    ),
)


_SWEPT: dict[tuple, list] = {}  # a scene's depth maps, swept once for both stereo rows


def depth_maps(scene: SyntheticScene, grid: VoxelGrid, backend: str, device: str) -> list:
    """Plane sweep of every view against its two nearest, depth range from the grid's box, masks given."""
    key = (id(scene), grid.shape, backend, device)
    if key in _SWEPT:
        return _SWEPT[key]
    _SWEPT.clear()
    _SWEPT[key] = maps = scene_depth_maps(scene, grid, backend=backend, device=device)
    return maps


def stereo_points(scene: SyntheticScene, grid: VoxelGrid, backend: str, device: str) -> np.ndarray:
    """The depth maps (:func:`depth_maps`) fused into points."""
    return ibmgpu.fuse_depth_maps(depth_maps(scene, grid, backend, device), list(scene.images))[0]


def reconstruct(method: str, scene: SyntheticScene, grid: VoxelGrid, hull, backend: str, device: str):
    """(occupancy or None, points or None, notes) of ``method`` with default options."""
    cameras, images, masks = scene.cameras, scene.images, scene.masks
    execution = dict(backend=backend, device=device)
    if method == "hull":
        return hull.occupancy, None, []
    if method == "colouring":
        coloured = ibmgpu.voxel_coloring(cameras, images, grid, masks=masks, **execution)
        return coloured.occupancy, None, list(coloured.report.notes)
    if method == "carving":
        carved, report = ibmgpu.space_carving(cameras, images, grid, masks=masks, **execution)
        return carved.occupancy, None, list(report.notes)
    if method == "graph cut":
        result = volumetric_graph_cut(cameras, list(images), hull, GraphCutOptions(), **execution)
        return result.volume.occupancy, None, list(result.notes)
    if method == "level set":
        result = ibmgpu.volumetric_level_set(cameras, list(images), hull, **execution)
        return result.volume.occupancy, None, list(result.notes[:3])
    if method == "stereo fusion":
        return None, stereo_points(scene, grid, backend, device), []
    if method == "stereo tsdf":
        result = ibmgpu.fuse_tsdf(depth_maps(scene, grid, backend, device), grid, hull=hull, **execution)
        return result.volume.occupancy, None, list(result.notes[:1])
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


def layer_order(scene: SyntheticScene, grid: VoxelGrid) -> str | None:
    """None when voxel colouring's ordering constraint holds, else why not."""
    try:
        separating_direction(scene.cameras, grid)
    except InputError as error:
        return str(error).split(":")[0]
    return None


def warm_up(backend: str, device: str, methods: tuple[str, ...] = METHODS) -> None:
    """One call of every method on a 16^3 grid of the sphere: kernel compiles are not timed below."""
    scene = SCENES[0].build()
    grid = boxed(scene, 16)
    hull = ibmgpu.visual_hull(scene.cameras, scene.masks, grid, backend=backend, device=device)
    for method in methods:
        try:
            reconstruct(method, scene, grid, hull, backend, device)
        except InputError:
            pass


def run(resolution: int, backend: str, device: str, methods: tuple[str, ...] = METHODS) -> list[harness.Timing]:
    timings = []
    for spec in SCENES:
        scene = spec.build()
        grid = spec.grid(scene, resolution)
        truth, seen = scene_truth(scene, grid)
        started = time.perf_counter()
        hull = ibmgpu.visual_hull(scene.cameras, scene.masks, grid, backend=backend, device=device)
        hull_seconds = time.perf_counter() - started
        hull_accuracy = None
        no_layers = layer_order(scene, grid)
        case = f"{spec.name} {resolution} ({'x'.join(map(str, grid.shape))})"
        for method in methods:
            extra = {"scene": spec.name, "kind": spec.kind, "method": method, "views": len(scene.cameras)}
            if method == "colouring" and no_layers:
                extra["skipped"] = f"no layer order ({no_layers})"
                nan = float("nan")  # nothing ran: no time
                timings.append(
                    harness.Timing(
                        "accuracy", case, method, device, grid.n_voxels, "voxel", nan, nan, nan, nan, 0, extra
                    )
                )
                print(f"{spec.name:18s} {method:14s} skipped: {extra['skipped']}", flush=True)
                continue
            started = time.perf_counter()
            try:
                occupancy, points, notes = reconstruct(method, scene, grid, hull, backend, device)
            except InputError as error:
                seconds = time.perf_counter() - started
                extra["error"] = str(error)
                print(f"{spec.name:18s} {method:14s} raised after {seconds:.1f} s: {error}", flush=True)
            else:
                seconds = hull_seconds if method == "hull" else time.perf_counter() - started
                if points is None:
                    accuracy, completeness = accuracy_completeness(occupancy, grid, truth, seen=seen)
                    extra["voxels"] = int(np.count_nonzero(occupancy))
                else:
                    accuracy, completeness = point_accuracy_completeness(points, grid, truth, seen=seen)
                    extra["points"] = len(points)
                hull_accuracy = accuracy if method == "hull" else hull_accuracy
                extra |= {
                    "accuracy_voxels": accuracy,
                    "completeness": completeness,
                    "accuracy_vs_hull": accuracy / hull_accuracy,
                    "notes": notes,
                }
                print(
                    f"{spec.name:18s} {method:14s} accuracy {accuracy:5.2f} ({accuracy / hull_accuracy:.2f}x hull) "
                    f"completeness {completeness:.3f}  {seconds:.1f} s",
                    flush=True,
                )
            timings.append(
                harness.Timing(
                    "accuracy",
                    case,
                    method,
                    device,
                    grid.n_voxels,
                    "voxel",
                    seconds,
                    seconds,
                    seconds,
                    seconds,
                    1,
                    extra,
                )
            )
    return timings


def accuracy_table(timings: list[harness.Timing]) -> str:
    rows = [
        "| scene | method | accuracy (voxels) | vs hull | completeness | time (s) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for t in timings:
        e = t.extra
        if "skipped" in e:
            rows.append(f"| {e['scene']} | {e['method']} | skipped: {e['skipped']} | | | |")
        elif "error" in e:
            rows.append(f"| {e['scene']} | {e['method']} | raised: {e['error'][:120]} | | | {t.median_s:.1f} |")
        else:
            rows.append(
                f"| {e['scene']} | {e['method']} | {e['accuracy_voxels']:.2f} | {e['accuracy_vs_hull']:.2f}x | "
                f"{e['completeness']:.3f} | {t.median_s:.1f} |"
            )
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = harness.benchmark_arguments(__doc__)
    parser.add_argument("--backend", default="auto", help="auto, numpy, warp or taichi (every method)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated rows to run (the hull always)")
    args = parser.parse_args(argv)
    methods = tuple(name.strip() for name in args.methods.split(","))
    unknown = [name for name in methods if name not in METHODS]
    if unknown:
        parser.error(f"unknown method {unknown[0]!r}; choose from {', '.join(METHODS)}")
    methods = ("hull", *(name for name in methods if name != "hull"))
    resolution = harness.by_machine(args, quick=32, gpu=64, cpu=64)
    warm_up(args.backend, args.device, methods)
    timings = run(resolution, args.backend, args.device, methods)
    if set(methods) != set(METHODS):  # a partial run prints its rows; it does not replace the full table
        print(accuracy_table(timings))
        return 0
    path = harness.write_results("accuracy", timings, args)
    scenes = "\n".join(f"- **{spec.name}**: {spec.kind}" for spec in SCENES)
    table = accuracy_table(timings)
    header = path.with_suffix(".md").read_text().splitlines()[0]
    path.with_suffix(".md").write_text(
        f"{header}\n\nDefault options, {resolution}^3 grids, backend {args.backend}, device {args.device}. "
        f"Accuracy: 90th percentile of the distance to the true surface; completeness: share of the seen true "
        f"surface within 2 voxels; vs hull: accuracy / the hull's (below 1 beats it).\n\n{scenes}\n\n{table}\n"
    )
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
