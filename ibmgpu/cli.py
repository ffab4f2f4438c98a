"""Command line: ``ibmgpu VERB SCENE [options] --out FILE`` (DESIGN.md).

Verbs: ``hull`` (visual hull), ``demo`` (the bundled scene, reconstructed), ``info`` (versions, backends,
devices), ``bench`` (the perf runner); further reconstruction verbs land with their pipelines. The output's
extension picks the format. Errors in the input print one clear line and exit 2; outputs are never half-written.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.resources
import platform
import sys
import time
from pathlib import Path

import numpy as np

from . import backends
from .errors import BackendUnavailableError, InputError, MemoryBudgetError
from .mesh import MESH_SUFFIXES

DEMO_SCENE = "dinoSparseRing"
# The published tight bounding box of the bundled dino (its README.txt).
DEMO_BBOX = ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495))


def bundled_scene_path(name: str = DEMO_SCENE) -> Path:
    """Folder of a scene shipped inside the package (``ibmgpu/data/<name>``)."""
    path = Path(str(importlib.resources.files("ibmgpu") / "data" / name))
    if not path.is_dir():
        raise FileNotFoundError(f"bundled scene {name!r} is missing from the installation ({path})")
    return path


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def cmd_info(args: argparse.Namespace) -> int:
    """Print versions, the backends that start here and their devices."""
    from . import __version__

    print(f"ibmgpu {__version__}  Python {platform.python_version()}  {platform.machine()} {platform.system()}")
    for package in (
        "numpy",
        "warp-lang",
        "taichi",
        "opencv-python-headless",
        "trimesh",
        "scipy",
        "scikit-image",
        "PyMaxflow",
    ):
        print(f"  {package:24s} {_version(package)}")
    print(f"CUDA devices (driver): {backends.cuda_device_count()}")
    print("backends:")
    for backend, devices in backends.available().items():
        started = []
        for device in devices:
            try:
                backends.start_backend(backend, device)
                started.append(device)
            except BackendUnavailableError as error:
                started.append(f"{device} (unavailable: {error})")
        print(f"  {backend:8s} {', '.join(started)}")
    cpu_auto = backends.choose_backend("auto", "cpu")
    print(f"auto on cpu -> {cpu_auto}")
    return 0


def parse_views(text: str | None, n_views: int) -> list[int] | None:
    """``"0,3,5"`` or ``"0-7,9"`` -> view indices (checked against the scene)."""
    if not text:
        return None
    views = []
    for part in text.split(","):
        try:
            if "-" in part:
                first, last = (int(x) for x in part.split("-"))
                views.extend(range(first, last + 1))
            else:
                views.append(int(part))
        except ValueError:
            raise InputError(f"--views must be a list like 0,3,5 or 0-7, got {text!r}") from None
    bad = [v for v in views if not 0 <= v < n_views]
    if bad:
        raise InputError(f"--views {bad} do not exist: the scene has views 0..{n_views - 1}")
    return views


def scene_silhouettes(scene, method: str | None, background: str | None, progress: bool) -> list[np.ndarray]:
    """The scene's masks, or silhouettes by ``method`` (default: the masks when present, else threshold)."""
    from .io.images import folder_images, read_rgb
    from .silhouettes import BackgroundModel, compute_silhouettes

    if method is None and scene.masks is not None:
        return [np.asarray(scene.masks[v]) for v in range(len(scene))]
    method = method or "threshold"
    images = _progress(scene.images, progress, f"silhouettes ({method})")
    if method == "background":
        if background is None:
            raise InputError("--silhouettes background needs --background FOLDER (frames of the empty scene)")
        frames = folder_images(background)
        if len(frames) < 2:
            raise InputError(f"--background {background}: needs at least 2 images of the empty scene")
        model = BackgroundModel.fit([read_rgb(path) for path in frames])
        return compute_silhouettes(images, method, background=model)
    return compute_silhouettes(images, method)


def _progress(items, enabled: bool, description: str):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=description, unit="view", leave=False)


def scene_box(args, cameras, masks) -> tuple[np.ndarray, np.ndarray]:
    from .grid import silhouette_box

    if args.bbox is not None:
        lo, hi = np.array(args.bbox[:3], dtype=float), np.array(args.bbox[3:], dtype=float)
        if np.any(hi <= lo):
            raise InputError(f"--bbox needs X0 Y0 Z0 X1 Y1 Z1 with X1 > X0 etc., got {args.bbox}")
        return lo, hi
    return silhouette_box(cameras, masks, margin=0.05)


def write_volume_output(volume, path: Path, *, cameras=None, images=None, smooth: int = 0, points: bool = False) -> str:
    """Write ``volume`` as ``.npz``, as coloured points (``points``: the voxel centres, PLY), or as a mesh whose
    vertex colours come from the volume's own colours when it has them, else from the views when images are given."""
    from .mesh import save_mesh, save_points, vertex_colors_from_views

    suffix = path.suffix.lower()
    if suffix == ".npz":
        volume.save(path)
        return f"{volume.n_occupied} voxels"
    if points:
        index = np.argwhere(volume.occupancy)
        centres = volume.grid.origin + (index + 0.5) * volume.grid.voxel_size
        save_points(centres, path, None if volume.colors is None else volume.colors[tuple(index.T)])
        return f"{len(index)} coloured points"
    mesh = volume.to_mesh(smooth_iterations=smooth)
    colors = None
    if volume.colors is not None:
        colors = volume_colors_at(volume, np.asarray(mesh.vertices))
    elif images is not None:
        colors = vertex_colors_from_views(mesh, volume, cameras, images)
    if colors is not None and len(colors):
        mesh.visual.vertex_colors = np.hstack([colors, np.full((len(colors), 1), 255, np.uint8)])
    save_mesh(mesh, path)
    return f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}"


def volume_colors_at(volume, points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: the colour of the nearest coloured occupied voxel to each point."""
    from scipy.spatial import cKDTree

    coloured = volume.occupancy & (np.isfinite(volume.score) if volume.score is not None else True)
    index = np.argwhere(coloured)
    if len(index) == 0:
        return np.full((len(points), 3), 160, np.uint8)
    centres = volume.grid.origin + (index + 0.5) * volume.grid.voxel_size
    _, nearest = cKDTree(centres).query(points)
    return volume.colors[tuple(index[nearest].T)]


def _check_output(path: Path, allowed: tuple[str, ...]) -> None:
    if path.suffix.lower() not in allowed:
        raise InputError(f"--out {path}: unknown extension, expected one of {', '.join(allowed)}")
    if not path.parent.exists():
        raise InputError(f"--out {path}: folder {path.parent} does not exist")


def compute_hull(scene, args):
    """Silhouettes -> box -> grid -> hull (dense or octree, per the hull options), reporting each step.

    Returns the scene (restricted to ``--views``), its masks and the hull :class:`Volume`.
    """
    from .grid import VoxelGrid
    from .visual_hull import visual_hull, visual_hull_octree

    views = parse_views(args.views, len(scene))
    if views is not None:
        scene = scene.subset(views)
    masks = scene_silhouettes(scene, args.silhouettes, args.background, not args.quiet)
    lo, hi = scene_box(args, scene.cameras, masks)
    grid = VoxelGrid.from_bbox(lo, hi, args.resolution)
    print(f"{len(scene)} views, box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}, grid {grid.shape}")
    options = dict(
        backend=args.backend,
        device=args.device,
        conservative=args.conservative,
        outside=args.outside,
        min_views=args.min_views,
    )
    hull_started = time.perf_counter()
    if args.octree:
        bar = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(desc="octree levels", unit="level", leave=False)

        def progress(size, n_cells):
            if bar is not None:
                bar.set_postfix(cell=size, cells=n_cells)
                bar.update(1)

        octree = visual_hull_octree(scene.cameras, masks, grid, progress=progress, **options)
        if bar is not None:
            bar.close()
        volume = octree.to_volume()
        print(f"octree: cells tested per level {octree.cells_tested}")
    else:
        volume = visual_hull(scene.cameras, masks, grid, **options)
    hull_seconds = time.perf_counter() - hull_started
    vlo, vhi = volume.occupied_bbox()
    backend = backends.choose_backend(args.backend, args.device)
    print(
        f"hull: {volume.n_occupied} voxels in {hull_seconds:.3f} s ({backend} on {args.device}); "
        f"occupied box {np.round(vlo, 5).tolist()} - {np.round(vhi, 5).tolist()}"
    )
    return scene, masks, volume


def run_hull(scene, args, outputs: list[Path]) -> None:
    """The hull of a scene, written to each output."""
    started = time.perf_counter()
    scene, _, volume = compute_hull(scene, args)
    for path in outputs:
        colour = path.suffix.lower() in MESH_SUFFIXES and not args.no_color
        summary = write_volume_output(
            volume, path, cameras=scene.cameras, images=scene.images if colour else None, smooth=args.smooth
        )
        print(f"wrote {path} ({summary})")
    print(f"total {time.perf_counter() - started:.2f} s")


def run_photo(scene, args, out: Path) -> None:
    """Silhouettes (optional) -> box -> grid -> voxel colouring or space carving -> outputs and a rendering."""
    from .grid import VoxelGrid
    from .photo import space_carving, voxel_coloring

    views = parse_views(args.views, len(scene))
    if views is not None:
        scene = scene.subset(views)
    started = time.perf_counter()
    masks = None
    if args.silhouettes is not None or scene.masks is not None:
        masks = scene_silhouettes(scene, args.silhouettes, args.background, not args.quiet)
    if masks is None and args.bbox is None:
        from .grid import common_view_box

        lo, hi = common_view_box(scene.cameras)
    else:
        lo, hi = scene_box(args, scene.cameras, masks)
    grid = VoxelGrid.from_bbox(lo, hi, args.resolution)
    print(
        f"{len(scene)} views, box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}, grid {grid.shape}"
        f"{', starting from the visual hull of the silhouettes' if masks is not None else ''}"
    )
    images = [scene.images[v] for v in range(len(scene))]
    consistency = dict(
        test=args.test, threshold=args.threshold, noise=args.noise, min_ncc=args.min_ncc, min_views=args.min_views
    )
    common = dict(masks=masks, backend=args.backend, device=args.device, **consistency)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc=args.verb, unit="layer" if args.verb == "color" else "pass", leave=False)
    if args.verb == "color":

        def progress(layer, n_layers):
            if bar is not None:
                bar.total = n_layers
                bar.update(1)

        volume = voxel_coloring(scene.cameras, images, grid, progress=progress, **common)
        summary = f"{volume.n_occupied} coloured voxels"
    else:

        def progress(round_index, direction, tested, carved):
            if bar is not None:
                bar.set_postfix(round=round_index, sweep=direction, tested=tested, carved=carved)
                bar.update(1)

        volume, report = space_carving(
            scene.cameras, images, grid, max_rounds=args.max_rounds, progress=progress, **common
        )
        for round_index, direction, tested, carved in report.passes:
            print(f"  round {round_index} sweep {direction}: tested {tested}, carved {carved}")
        summary = f"photo hull {volume.n_occupied} voxels after {report.rounds} rounds ({report.carved} carved)"
    if bar is not None:
        bar.close()
    print(f"{summary} in {time.perf_counter() - started:.2f} s")
    print(f"wrote {out} ({write_volume_output(volume, out, smooth=args.smooth, points=args.points)})")
    if args.render:
        from .render import render_voxels, save_png

        save_png(np.hstack([render_voxels(volume, scene.cameras[0]), images[0]]), args.render)
        print(f"wrote {args.render} (the result from view 0, beside view 0's image)")


def cmd_photo(args: argparse.Namespace) -> int:
    from .scene import load_scene

    out = Path(args.out)
    _check_output(out, (".npz", *MESH_SUFFIXES))
    if args.points and out.suffix.lower() != ".ply":
        raise InputError("--points writes a .ply point cloud")
    if args.render:
        _check_output(Path(args.render), (".png",))
    run_photo(load_scene(args.scene), args, out)
    return 0


def nearest_views(cameras, ref: int, count: int) -> list[int]:
    """The ``count`` views whose centres are nearest the reference's (the natural stereo partners on a ring)."""
    centres = np.stack([camera.center for camera in cameras])
    distance = np.linalg.norm(centres - centres[ref], axis=1)
    distance[ref] = np.inf
    return [int(v) for v in np.argsort(distance)[:count]]


def cmd_stereo(args: argparse.Namespace) -> int:
    """Plane sweep for one reference view (depth map or its points), or fused points over all views."""
    from .mesh import save_points
    from .render import save_png
    from .scene import load_scene
    from .stereo import colour_depth, depth_range_of_box, fuse_depth_maps, plane_sweep, write_pfm

    out = Path(args.out)
    allowed = (".ply",) if args.fuse else (".pfm", ".png", ".ply")
    _check_output(out, allowed)
    scene = load_scene(args.scene)
    images = [scene.images[v] for v in range(len(scene))]
    masks = None
    if args.silhouettes is not None or scene.masks is not None:
        masks = scene_silhouettes(scene, args.silhouettes, None, not args.quiet)

    def depth_range(ref):
        if args.depth_range is not None:
            return tuple(args.depth_range)
        if masks is None and args.bbox is None:
            raise InputError("give --depth-range NEAR FAR (or --bbox, or silhouettes to bound the scene)")
        lo, hi = scene_box(args, scene.cameras, masks)
        return depth_range_of_box(scene.cameras[ref], lo, hi)

    refs = list(range(len(scene))) if args.fuse else [args.ref]
    if not args.fuse and not 0 <= args.ref < len(scene):
        raise InputError(f"--ref {args.ref} does not exist: the scene has views 0..{len(scene) - 1}")
    maps = []
    started = time.perf_counter()
    for ref in _progress(refs, not args.quiet and len(refs) > 1, "plane sweeps"):
        sources = parse_views(args.sources, len(scene)) if args.sources else nearest_views(scene.cameras, ref, 2)
        maps.append(
            plane_sweep(
                scene.cameras,
                images,
                ref=ref,
                sources=sources,
                depth_range=depth_range(ref),
                n_planes=args.planes,
                cost=args.cost,
                window=args.window,
                masks=masks,
                smoothness=args.sgm,
                backend=args.backend,
                device=args.device,
            )
        )
    print(
        f"{len(maps)} depth map(s), {args.planes} planes, {args.cost} w{args.window}"
        f"{f', SGM p1={args.sgm[0]} p2={args.sgm[1]}' if args.sgm else ''}, "
        f"{time.perf_counter() - started:.2f} s"
    )
    if args.fuse:
        points, colours, reprojection = fuse_depth_maps(
            maps, images, min_agree=args.min_agree, tolerance=args.tolerance, min_confidence=args.min_confidence
        )
        save_points(points, out, colours)
        print(f"wrote {out} ({len(points)} fused points, median reprojection {reprojection:.3f} px)")
        return 0
    depth_map = maps[0]
    valid = np.isfinite(depth_map.depth)
    if out.suffix.lower() == ".pfm":
        write_pfm(out, depth_map.depth)
    elif out.suffix.lower() == ".png":
        save_png(colour_depth(depth_map.depth), out)
    else:
        points, colours = depth_map.points(images[args.ref])
        save_points(points, out, colours)
    print(f"wrote {out} ({valid.mean() * 100:.1f} % of pixels with a depth)")
    return 0


def cmd_graphcut(args: argparse.Namespace) -> int:
    """Silhouettes -> visual hull -> volumetric graph cut (Vogiatzis et al.) -> mesh coloured from the views."""
    from .graphcut import GRAPH_CUT_STAGES, GraphCutOptions, volumetric_graph_cut
    from .scene import load_scene

    out = Path(args.out)
    _check_output(out, (".npz", *MESH_SUFFIXES))
    if args.render:
        _check_output(Path(args.render), (".png",))
    started = time.perf_counter()
    scene, _, hull = compute_hull(load_scene(args.scene), args)
    options = GraphCutOptions(
        offset=args.offset,
        balloon=args.balloon,
        sigma=args.sigma,
        max_angle_deg=args.max_angle,
        max_pair_angle_deg=args.pair_angle,
        connectivity=args.connectivity,
    )
    images = [scene.images[v] for v in range(len(scene))]
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(GRAPH_CUT_STAGES), desc="graph cut", unit="stage", leave=False)

    def progress(stage: str) -> None:
        if bar is not None:
            bar.update(GRAPH_CUT_STAGES.index(stage) - bar.n)  # the stages before this one are done
            bar.set_postfix_str(stage)

    result = volumetric_graph_cut(
        scene.cameras, images, hull, options, backend=args.backend, device=args.device, progress=progress
    )
    if bar is not None:
        bar.close()
    stages = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.timings.items())
    print(
        f"cut: {result.volume.n_occupied} voxels of the hull's {hull.n_occupied} (band {int(result.band.sum())}, "
        f"inner surface {result.offset:.4g} deep); "
        f"flow {result.flow:.6g} = cut {result.cut_value:.6g}; {stages}"
    )
    colour = out.suffix.lower() in MESH_SUFFIXES and not args.no_color
    summary = write_volume_output(
        result.volume, out, cameras=scene.cameras, images=images if colour else None, smooth=args.smooth
    )
    print(f"wrote {out} ({summary}) in {time.perf_counter() - started:.2f} s")
    if args.render:
        from .render import render_shaded, save_png

        save_png(
            np.hstack(
                [render_shaded(hull, scene.cameras[0]), render_shaded(result.volume, scene.cameras[0]), images[0]]
            ),
            args.render,
        )
        print(f"wrote {args.render} (view 0: the hull, the cut, the image)")
    return 0


def _board_size(text: str) -> tuple[int, int]:
    try:
        columns, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--board must be COLUMNSxROWS inner corners, e.g. 9x6, got {text!r}") from None
    if columns < 2 or rows < 2:
        raise InputError(f"--board needs at least 2x2 inner corners, got {text!r}")
    return columns, rows


def _image_list(patterns: list[str]) -> list[Path]:
    """Paths from file names, glob patterns or folders (their images, sorted)."""
    import glob

    paths: list[Path] = []
    for pattern in patterns:
        if Path(pattern).is_dir():
            found = sorted(p for p in Path(pattern).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif"))
        else:
            found = sorted(Path(p) for p in glob.glob(pattern)) or ([Path(pattern)] if Path(pattern).exists() else [])
        if not found:
            raise FileNotFoundError(f"no image matches {pattern!r}")
        paths += found
    return paths


def _detect_corners(paths: list[Path], columns: int, rows: int, quiet: bool) -> list[np.ndarray]:
    from .calibration import find_chessboard
    from .io.images import read_rgb

    corners, missing = [], []
    for path in _progress(paths, not quiet, "chessboard corners"):
        found = find_chessboard(read_rgb(path), columns, rows)
        (missing.append(path.name) if found is None else corners.append(found))
    if missing:
        raise InputError(f"no {columns}x{rows} chessboard found in {', '.join(missing)}: remove them or fix --board")
    return corners


def _residual_picture(path: Path, image_path: Path, corners: np.ndarray, residuals: np.ndarray, rms: float) -> None:
    """The worst view: detected corners (green) and residuals x 20 (red)."""
    import cv2

    from .io.images import read_rgb
    from .render import save_png

    image = np.ascontiguousarray(read_rgb(image_path))
    for (u, v), (du, dv) in zip(corners, residuals, strict=True):
        centre = (round(u), round(v))
        cv2.circle(image, centre, 3, (0, 200, 0), 1, cv2.LINE_AA)
        cv2.line(image, centre, (round(u + 20 * du), round(v + 20 * dv)), (230, 0, 0), 1, cv2.LINE_AA)
    label = f"{image_path.name}: RMS {rms:.3f} px (residuals x20)"
    cv2.putText(image, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
    save_png(image, path)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Chessboard images -> Zhang calibration (or a stereo pair) -> cameras.json (+ a residual picture)."""
    from .calibration import calibrate_planar, calibrate_stereo, chessboard_points
    from .io.calibration_json import write_calibration
    from .io.images import image_size

    out = Path(args.out)
    _check_output(out, (".json",))
    if args.render:
        _check_output(Path(args.render), (".png",))
    if args.square <= 0:
        raise InputError(f"--square must be positive, got {args.square}")
    columns, rows = _board_size(args.board)
    board = chessboard_points(columns, rows, args.square)
    if args.stereo:
        if args.images:
            raise InputError("give either IMAGES or --stereo LEFT RIGHT, not both")
        left_paths, right_paths = _image_list([args.stereo[0]]), _image_list([args.stereo[1]])
        if len(left_paths) != len(right_paths):
            raise InputError(f"--stereo: {len(left_paths)} left images but {len(right_paths)} right images")
        paths = left_paths
    else:
        paths = _image_list(args.images)
    if len(paths) < 3:
        raise InputError(f"calibration needs at least 3 views of the board, got {len(paths)}")
    sizes = {image_size(p) for p in paths + (right_paths if args.stereo else [])}
    if len(sizes) > 1:
        raise InputError(f"the images have different sizes: {sorted(sizes)}")
    size = sizes.pop()
    left = _detect_corners(paths, columns, rows, args.quiet)
    board_info = {"columns": columns, "rows": rows, "square": args.square}
    if args.stereo:
        right = _detect_corners(right_paths, columns, rows, args.quiet)
        pair = calibrate_stereo(board, left, right, size)
        write_calibration(out, pair, paths, board_info, right_image_paths=right_paths)
        calibration = pair.left
        print(
            f"left RMS {pair.left.rms:.4f} px, right RMS {pair.right.rms:.4f} px, pair RMS {pair.rms:.4f} px; "
            f"t = {np.round(pair.t, 4).tolist()} (baseline {np.linalg.norm(pair.t):.4f} board units)"
        )
    else:
        calibration = calibrate_planar(board, left, size)
        write_calibration(out, calibration, paths, board_info)
    K = calibration.K
    print(
        f"{len(paths)} views: RMS {calibration.rms:.4f} px; fx {K[0, 0]:.3f} fy {K[1, 1]:.3f} cx {K[0, 2]:.3f} "
        f"cy {K[1, 2]:.3f}; dist {np.round(calibration.dist, 5).tolist()}"
    )
    print(f"wrote {out}")
    if args.render:
        worst = int(np.argmax([np.mean(np.sum(r**2, axis=1)) for r in calibration.residuals]))
        residual = calibration.residuals[worst]
        rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        _residual_picture(Path(args.render), paths[worst], left[worst], residual, rms)
        print(f"wrote {args.render} (the worst view, {paths[worst].name})")
    return 0


def cmd_hull(args: argparse.Namespace) -> int:
    from .scene import load_scene

    out = Path(args.out)
    _check_output(out, (".npz", *MESH_SUFFIXES))
    run_hull(load_scene(args.scene), args, [out])
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Reconstruct the bundled dinoSparseRing (threshold silhouettes, the Middlebury recipe) into a mesh and a grid."""
    from .scene import load_scene

    scene = load_scene(args.scene or bundled_scene_path())
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(scene)
    run_hull(scene, args, [out_dir / "dino_hull.ply", out_dir / "dino_hull.npz"])
    if args.scene is None:
        print(f"published tight box of the dino: {list(DEMO_BBOX[0])} - {list(DEMO_BBOX[1])}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmarks in ``perf/`` (needs a source checkout)."""
    runner = Path(__file__).resolve().parent.parent / "perf" / "run.py"
    if not runner.is_file():
        raise FileNotFoundError(f"perf/run.py not found next to the package ({runner}); bench needs a source checkout")
    import runpy

    sys.argv = [str(runner), *args.bench_args]
    runpy.run_path(str(runner), run_name="__main__")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ibmgpu", description=__doc__.splitlines()[0])
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    def common(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--backend", default="auto", choices=[*backends.BACKENDS, "auto"])
        sub.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
        sub.add_argument("--resolution", type=int, default=128, help="voxels along the longest side of the box")
        sub.add_argument(
            "--bbox",
            type=float,
            nargs=6,
            metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
            help="reconstruction box (default: from the silhouettes)",
        )
        sub.add_argument("--views", help="views to use, e.g. 0,3,5 or 0-7")
        sub.add_argument("--quiet", action="store_true", help="no progress bars")

    def hull_options(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--octree", action="store_true", help="octree (Szeliski 93) instead of the dense grid")
        sub.add_argument(
            "--conservative", action="store_true", help="test whole voxel footprints (hull contains the object)"
        )
        sub.add_argument(
            "--outside",
            choices=["keep", "carve"],
            default="keep",
            help="a voxel outside an image: that view says nothing (keep) or carves it",
        )
        sub.add_argument("--min-views", type=int, default=1, help="keep voxels seen by at least K views")
        sub.add_argument(
            "--silhouettes",
            choices=["threshold", "chroma", "background"],
            help="silhouette method (default: the scene's masks/, else threshold)",
        )
        sub.add_argument("--background", help="folder of empty-scene frames for --silhouettes background")
        sub.add_argument("--smooth", type=int, default=0, help="Taubin smoothing iterations of the mesh")
        sub.add_argument("--no-color", action="store_true", help="mesh without vertex colours")

    hull = verbs.add_parser("hull", help="visual hull of a scene")
    hull.add_argument("scene", help="scene folder (Middlebury, Oxford, COLMAP, NeRF)")
    common(hull)
    hull_options(hull)
    hull.add_argument("--out", required=True, help="output: .npz grid, or .ply / .obj / .glb mesh")
    hull.set_defaults(run=cmd_hull)

    for verb, description in (
        ("color", "voxel colouring (Seitz & Dyer; cameras on one side of the volume)"),
        ("carve", "space carving to the photo hull (Kutulakos & Seitz)"),
    ):
        photo = verbs.add_parser(verb, help=description)
        photo.add_argument("scene", help="scene folder (Middlebury, Oxford, COLMAP, NeRF)")
        common(photo)
        photo.add_argument(
            "--silhouettes",
            choices=["threshold", "chroma", "background"],
            help="silhouettes to start from (default: the scene's masks/, else none: the whole box)",
        )
        photo.add_argument("--background", help="folder of empty-scene frames for --silhouettes background")
        photo.add_argument("--test", choices=["spread", "noise", "ncc"], default="spread", help="consistency test")
        photo.add_argument("--min-ncc", type=float, default=0.4, help="correlation needed by --test ncc (-1..1)")
        photo.add_argument("--threshold", type=float, default=18.0, help="colour spread allowed, levels 0..255")
        photo.add_argument("--noise", type=float, default=3.0, help="image noise, levels (--test noise)")
        photo.add_argument("--min-views", type=int, default=2, help="judge a voxel only when this many views see it")
        photo.add_argument("--max-rounds", type=int, default=20, help="carving: rounds of six sweeps at most")
        photo.add_argument("--points", action="store_true", help="write the coloured voxels as PLY points")
        photo.add_argument("--smooth", type=int, default=0, help="Taubin smoothing iterations of a mesh output")
        photo.add_argument("--render", help="also write a PNG of the result seen from view 0")
        photo.add_argument("--out", required=True, help="output: .npz grid with colors, .ply/.obj/.glb mesh or points")
        photo.set_defaults(run=cmd_photo)

    stereo = verbs.add_parser("stereo", help="plane-sweep multi-baseline stereo (depth map, or --fuse all views)")
    stereo.add_argument("scene", help="scene folder (Middlebury, Oxford, COLMAP, NeRF)")
    common(stereo)
    stereo.add_argument("--ref", type=int, default=0, help="reference view")
    stereo.add_argument("--sources", help="source views (default: the two nearest cameras)")
    stereo.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="plane depths (default: the box from the silhouettes or --bbox)",
    )
    stereo.add_argument("--planes", type=int, default=128, help="planes, uniform in inverse depth")
    stereo.add_argument("--cost", choices=["sssd", "ssad", "sncc"], default="sncc")
    stereo.add_argument("--window", type=int, default=9, help="odd window side, pixels")
    stereo.add_argument("--silhouettes", choices=["threshold", "chroma"], help="mask the reference (and bound depth)")
    stereo.add_argument(
        "--sgm",
        type=float,
        nargs=2,
        metavar=("P1", "P2"),
        help="semi-global smoothness over the cost volume (cost units; e.g. 0.2 2.0 for sncc)",
    )
    stereo.add_argument("--fuse", action="store_true", help="every view as reference, fused into coloured points")
    stereo.add_argument("--min-agree", type=int, default=2, help="fusion: other depth maps that must agree")
    stereo.add_argument("--tolerance", type=float, default=0.002, help="fusion: relative depth agreement")
    stereo.add_argument("--min-confidence", type=float, default=0.2, help="fusion: drop less confident depths")
    stereo.add_argument("--out", required=True, help="depth.pfm | depth.png (colour map) | points.ply")
    stereo.set_defaults(run=cmd_stereo)

    graphcut = verbs.add_parser("graphcut", help="volumetric graph cut between the hull and an inner surface")
    graphcut.add_argument("scene", help="scene folder (Middlebury, Oxford, COLMAP, NeRF)")
    common(graphcut)
    hull_options(graphcut)
    graphcut.add_argument(
        "--lambda",
        dest="balloon",
        type=float,
        default=50.0,
        help="ballooning per unit volume, lengths in units of the hull's size: blobs of radius > 2/lambda of it "
        "survive; 0: the minimal surface",
    )
    graphcut.add_argument(
        "--offset",
        type=float,
        help="depth of the inner surface below the hull (world units; default: a quarter of the hull's deepest voxel)",
    )
    graphcut.add_argument("--sigma", type=float, default=0.5, help="NCC -> cost sharpness")
    graphcut.add_argument("--max-angle", type=float, default=60.0, help="views within this angle of the hull normal")
    graphcut.add_argument("--pair-angle", type=float, default=40.0, help="correlate views within this angle")
    graphcut.add_argument(
        "--connectivity", type=int, choices=[6, 26], default=6, help="edges per voxel (26: Cauchy-Crofton weights)"
    )
    graphcut.add_argument("--render", help="also write a PNG: the hull and the cut seen from view 0, and its image")
    graphcut.add_argument("--out", required=True, help="output: .ply / .obj / .glb mesh or .npz grid")
    graphcut.set_defaults(run=cmd_graphcut)

    calibrate = verbs.add_parser("calibrate", help="Zhang calibration from chessboard images (or --stereo pair)")
    calibrate.add_argument("images", nargs="*", help="chessboard images (files, glob patterns or a folder)")
    calibrate.add_argument("--board", default="9x6", help="inner corners, COLUMNSxROWS")
    calibrate.add_argument("--square", type=float, default=1.0, help="square side (the unit of the poses)")
    calibrate.add_argument("--stereo", nargs=2, metavar=("LEFT", "RIGHT"), help="calibrate a pair: two image sets")
    calibrate.add_argument("--render", help="also write a PNG of the worst view's corners and residuals")
    calibrate.add_argument("--quiet", action="store_true", help="no progress bars")
    calibrate.add_argument("--out", required=True, help="cameras.json (load_scene reads it)")
    calibrate.set_defaults(run=cmd_calibrate)

    demo = verbs.add_parser("demo", help="reconstruct the bundled dinoSparseRing scene")
    demo.add_argument("scene", nargs="?", default=None, help="another scene folder instead of the bundled one")
    common(demo)
    hull_options(demo)
    demo.add_argument("--out", default="out/demo", help="output folder (dino_hull.ply, dino_hull.npz)")
    demo.set_defaults(run=cmd_demo)

    info = verbs.add_parser("info", help="versions, backends and devices found")
    info.set_defaults(run=cmd_info)

    bench = verbs.add_parser("bench", help="run perf/ benchmarks (arguments go to perf/run.py)")
    bench.add_argument("bench_args", nargs=argparse.REMAINDER)
    bench.set_defaults(run=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (InputError, BackendUnavailableError, MemoryBudgetError, FileNotFoundError) as error:
        print(f"ibmgpu {args.verb}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
