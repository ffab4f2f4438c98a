"""Reconstruction pipelines on a loaded scene: the steps each CLI verb runs, as library functions.

Each pipeline reads like its algorithm: choose the views, get silhouettes, bound the scene, build the grid, run
the pass, check the result. Choices made automatically (silhouette method, views from the scene's own list, the
box) are reported through ``log`` (the CLI prints them) and returned, so a run can be repeated with explicit
options. Progress bars (tqdm, on stderr) appear when ``progress`` is true.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import backends
from .errors import InputError
from .grid import Volume, VoxelGrid
from .scene import Scene
from .silhouettes import SilhouetteOptions
from .views import check_number

Log = Callable[[str], None]
# A hull in a box drawn around the silhouettes fills a good share of it (the Middlebury rings: 25-40 %); one below
# this share means silhouettes that disagree with each other or with the cameras.
COLLAPSED_HULL_SHARE = 0.002
COLLAPSED_HULL_VOXELS = 8  # fewer voxels than this is no shape at any resolution


def _quiet(_message: str) -> None:
    pass


@dataclass(frozen=True)
class Execution:
    """Where and how a pipeline runs.

    Attributes:
        backend, device: for every kernel the pipeline calls (see :mod:`ibmgpu.backends`).
        progress: show tqdm progress bars (on stderr). log: receives the pipeline's messages and automatic choices
            (the CLI prints them; warnings start with "warning:").
    """

    backend: str = "auto"
    device: str = "cpu"
    progress: bool = False
    log: Log = _quiet


DEFAULT_EXECUTION = Execution()


def bar(enabled: bool, description: str, unit: str, total: int | None = None):
    """A tqdm progress bar on stderr, or None when disabled."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(desc=description, unit=unit, total=total, leave=False)


def select_views(scene: Scene, views: Sequence[int] | None, *, for_silhouettes: bool, log: Log = _quiet) -> Scene:
    """The scene restricted to ``views``; without them, a silhouette-based pass uses the scene's own list of views
    with good silhouettes (Middlebury ``*_good_silhouette_images.txt``) when it has one."""
    if views is not None:
        if len(views) == 0:
            raise InputError("the view list is empty")
        return scene.subset(views)
    listed = scene.silhouette_views
    if for_silhouettes and listed is not None and len(listed) < len(scene):
        log(f"views: the {len(listed)} of {len(scene)} the scene lists as having good silhouettes ({listed})")
        return scene.subset(listed)
    return scene


def scene_silhouettes(
    scene: Scene, options: SilhouetteOptions, *, progress: bool = False, log: Log = _quiet
) -> tuple[list[np.ndarray], str]:
    """Masks for every view of ``scene`` and the method that made them.

    "auto" takes the scene's masks when it has them, else the method its image borders call for
    (:func:`ibmgpu.silhouettes.choose_method`, reported through ``log``). Implausible silhouettes (most of them
    empty or full frame) are refused with the method that would fit.
    """
    from .io.images import folder_images, read_rgb
    from .silhouettes import BackgroundModel, check_plausible, choose_method, compute_silhouettes

    options.validate()
    method = options.method
    if method in ("auto", "masks") and scene.masks is not None:
        log(f"silhouettes: the scene's masks/ folder ({len(scene)} masks)")
        masks = [np.asarray(scene.masks[v]) for v in range(len(scene))]
        check_plausible(masks, "masks", scene.names)
        return masks, "masks"
    if method == "masks":
        raise InputError(f"the scene {scene.root} has no masks/ folder; choose a silhouette method instead")
    if method == "auto":
        sample = [scene.images[v] for v in np.linspace(0, len(scene) - 1, min(len(scene), 5)).astype(int)]
        method, reason = choose_method(sample, level=options.level)
        log(f"silhouettes: {method} (automatic: {reason})")
    images = scene.images
    if progress:
        from tqdm import tqdm

        images = tqdm(images, desc=f"silhouettes ({method})", unit="view", leave=False)
    if method == "background":
        frames = folder_images(options.background)
        if len(frames) < 2:
            raise InputError(f"background folder {options.background}: needs at least 2 images of the empty scene")
        model = BackgroundModel.fit([read_rgb(path) for path in frames])
        masks = compute_silhouettes(images, method, background=model)
    else:
        masks = compute_silhouettes(images, method, **options.method_arguments(method))
    check_plausible(masks, method, scene.names)
    return masks, method


def reconstruction_box(cameras, masks, bbox: Sequence[float] | None, *, log: Log = _quiet):
    """(lo, hi) world box: ``bbox`` (X0 Y0 Z0 X1 Y1 Z1) when given, else around the silhouettes' cones, else the
    volume every camera sees."""
    from .grid import common_view_box, silhouette_box

    if bbox is not None:
        values = np.asarray(bbox, dtype=np.float64)
        if values.shape != (6,) or not np.all(np.isfinite(values)) or np.any(values[3:] <= values[:3]):
            raise InputError(f"the box must be X0 Y0 Z0 X1 Y1 Z1 (finite, X1 > X0 etc.), got {list(bbox)}")
        return values[:3], values[3:]
    if masks is None:
        lo, hi = common_view_box(cameras)
        log("box: the volume every camera sees (no silhouettes)")
        return lo, hi
    return silhouette_box(cameras, masks, margin=0.05)


@dataclass
class HullRun:
    """A visual hull computed from a scene, with what was chosen on the way.

    Attributes:
        scene: the scene restricted to the views used. masks: their (H, W) bool silhouettes.
        method: silhouette method used. volume: the hull. seconds: time of the hull pass alone.
        backend: the backend that ran. cells_tested: octree cells tested per level (octree only).
    """

    scene: Scene
    masks: list[np.ndarray]
    method: str
    volume: Volume
    seconds: float
    backend: str
    cells_tested: list[int] = field(default_factory=list)


def scene_hull(
    scene: Scene,
    *,
    resolution: int,
    silhouettes: SilhouetteOptions,
    views: Sequence[int] | None = None,
    bbox: Sequence[float] | None = None,
    octree: bool = False,
    execution: Execution = DEFAULT_EXECUTION,
    **hull_options,
) -> HullRun:
    """Views -> silhouettes -> box -> grid -> visual hull (dense or octree) -> a collapse check.

    Args:
        hull_options: fields of :class:`ibmgpu.visual_hull.HullOptions`.

    Raises:
        InputError: bad options, implausible silhouettes, or a hull that collapsed to almost nothing inside the box
            drawn around the silhouettes (the silhouettes then disagree with each other or with the cameras).
    """
    from .visual_hull import visual_hull, visual_hull_octree

    backend, device, progress, log = execution.backend, execution.device, execution.progress, execution.log
    scene = select_views(scene, views, for_silhouettes=True, log=log)
    masks, method = scene_silhouettes(scene, silhouettes, progress=progress, log=log)
    lo, hi = reconstruction_box(scene.cameras, masks, bbox, log=log)
    grid = VoxelGrid.from_bbox(lo, hi, resolution)
    log(f"{len(scene)} views, box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}, grid {grid.shape}")
    name = backends.choose_backend(backend, device, "visual_hull")
    started = time.perf_counter()
    cells: list[int] = []
    if octree:
        levels = bar(progress, "octree levels", "level")

        def on_level(size, n_cells):
            if levels is not None:
                levels.set_postfix(cell=size, cells=n_cells)
                levels.update(1)

        result = visual_hull_octree(
            scene.cameras, masks, grid, backend=name, device=device, progress=on_level, **hull_options
        )
        if levels is not None:
            levels.close()
        volume, cells = result.to_volume(), list(result.cells_tested)
    else:
        volume = visual_hull(scene.cameras, masks, grid, backend=name, device=device, **hull_options)
    seconds = time.perf_counter() - started
    share = volume.n_occupied / grid.n_voxels
    if bbox is None and (share < COLLAPSED_HULL_SHARE or volume.n_occupied < COLLAPSED_HULL_VOXELS):
        raise InputError(
            f"the visual hull collapsed: {volume.n_occupied} voxels, {share:.2%} of the box around the silhouettes "
            f"({method} silhouettes); they disagree with each other or with the cameras. Check them (another "
            "--silhouettes method, its level, masks/), or drop the views whose silhouettes are wrong (--views)"
        )
    return HullRun(scene, masks, method, volume, seconds, name, cells)


@dataclass
class PhotoRun:
    """Voxel colouring or space carving of a scene.

    Attributes:
        scene: the views used. volume: coloured voxels. summary: one line on the result. start: what carving started
            from. report: the carving's :class:`ibmgpu.photo.CarvingReport` (None for colouring).
        converged: False when carving stopped at ``max_rounds`` while still carving.
    """

    scene: Scene
    volume: Volume
    summary: str
    start: str
    report: object | None = None
    converged: bool = True


def scene_photo(
    scene: Scene,
    *,
    verb: str,
    resolution: int,
    silhouettes: SilhouetteOptions,
    views: Sequence[int] | None = None,
    bbox: Sequence[float] | None = None,
    max_rounds: int = 20,
    execution: Execution = DEFAULT_EXECUTION,
    **consistency,
) -> PhotoRun:
    """Views -> silhouettes -> box -> grid -> voxel colouring (``verb="color"``) or space carving (``"carve"``).

    Silhouettes follow the same default as the hull ("auto"); ``SilhouetteOptions(method="none")`` starts from the
    whole box instead.

    Args:
        consistency: fields of :class:`ibmgpu.photo.ConsistencyOptions`.
    """
    from .photo import ConsistencyOptions, space_carving, voxel_coloring

    backend, device, progress, log = execution.backend, execution.device, execution.progress, execution.log
    if verb not in ("color", "carve"):
        raise InputError(f"verb must be 'color' or 'carve', got {verb!r}")
    ConsistencyOptions(**consistency).validate()
    use_silhouettes = silhouettes.method != "none"
    scene = select_views(scene, views, for_silhouettes=use_silhouettes, log=log)
    masks = scene_silhouettes(scene, silhouettes, progress=progress, log=log)[0] if use_silhouettes else None
    lo, hi = reconstruction_box(scene.cameras, masks, bbox, log=log)
    grid = VoxelGrid.from_bbox(lo, hi, resolution)
    start = "the visual hull of the silhouettes" if masks is not None else "the whole box"
    log(
        f"{len(scene)} views, box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}, grid {grid.shape}, "
        f"starting from {start}"
    )
    images = [scene.images[v] for v in range(len(scene))]
    common = dict(masks=masks, backend=backend, device=device, **consistency)
    if verb == "color":
        layers = bar(progress, "color", "layer")

        def on_layer(layer, n_layers):
            if layers is not None:
                layers.total = n_layers
                layers.update(1)

        volume = voxel_coloring(scene.cameras, images, grid, progress=on_layer, **common)
        if layers is not None:
            layers.close()
        return PhotoRun(scene, volume, f"{volume.n_occupied} coloured voxels", start)
    passes = bar(progress, "carve", "pass")

    def on_pass(round_index, direction, tested, carved):
        if passes is not None:
            passes.set_postfix(round=round_index, sweep=direction, tested=tested, carved=carved)
            passes.update(1)

    volume, report = space_carving(scene.cameras, images, grid, max_rounds=max_rounds, progress=on_pass, **common)
    if passes is not None:
        passes.close()
    last_round = [entry for entry in report.passes if entry[0] == report.rounds]
    converged = sum(entry[3] for entry in last_round) == 0
    if not converged:
        log(
            f"warning: carving did not converge: round {report.rounds} (--max-rounds) still carved "
            f"{sum(entry[3] for entry in last_round)} voxels; raise --max-rounds for the photo hull"
        )
    if report.tested == 0:
        log(
            f"warning: no voxel was tested in any sweep: no surface voxel is seen by {common.get('min_views', 2)} "
            "views that are all on one side of its sweep plane; use more views around the object or a lower "
            "--min-views"
        )
    summary = f"photo hull {volume.n_occupied} voxels after {report.rounds} rounds ({report.carved} carved)"
    return PhotoRun(scene, volume, summary, start, report, converged)


def nearest_views(cameras, ref: int, count: int) -> list[int]:
    """The ``count`` views whose centres are nearest the reference's (the natural stereo partners on a ring)."""
    centres = np.stack([camera.center for camera in cameras])
    distance = np.linalg.norm(centres - centres[ref], axis=1)
    distance[ref] = np.inf
    return [int(v) for v in np.argsort(distance)[: min(count, len(cameras) - 1)]]


@dataclass
class StereoRun:
    """Plane-sweep depth maps of a scene (one per reference view), and the fused points when asked for.

    Attributes:
        scene: the views used (indices below are into it). maps: :class:`ibmgpu.stereo.DepthMap` per reference.
        images: the views (decoded, or the lazy sequence for one reference). seconds: sweep time.
        fused: (points (N, 3), colours (N, 3) uint8, median reprojection px) or None.
        tsdf: the maps fused into a truncated signed distance (:class:`ibmgpu.tsdf.TSDFResult`) or None.
    """

    scene: Scene
    maps: list
    images: list[np.ndarray]
    seconds: float
    fused: tuple | None = None
    tsdf: object | None = None


def scene_stereo(
    scene: Scene,
    *,
    refs: Sequence[int] | None = None,
    sources: Sequence[int] | None = None,
    views: Sequence[int] | None = None,
    silhouettes: SilhouetteOptions | None = None,
    bbox: Sequence[float] | None = None,
    depth_range: tuple[float, float] | None = None,
    fuse: dict | None = None,
    tsdf=None,
    resolution: int = 128,
    client=None,
    execution: Execution = DEFAULT_EXECUTION,
    **sweep_options,
) -> StereoRun:
    """Views -> (silhouettes) -> depth range -> a plane sweep per reference -> (fusion into points or a TSDF).

    Args:
        refs: reference views (indices into the views kept by ``views``; default: every view when fusing, else 0).
        sources: source views for every reference (default: the two nearest cameras of each).
        silhouettes: mask the references and bound the depth range by the silhouettes' box (None: no masks unless
            the scene has them).
        depth_range: (near, far) for every reference; default: the box's depths in each reference.
        fuse: fields of :class:`ibmgpu.stereo.FusionOptions` to fuse the maps into points (None: no fusion).
        tsdf: a :class:`ibmgpu.tsdf.TSDFOptions` to fuse the maps into a TSDF (None: none) on a grid of
            ``resolution`` voxels along the box's longest side; with silhouettes, their visual hull closes it.
        client: a ``distributed.Client``: one task per reference view runs its sweep on a worker, which reads the
            views it needs from their files (a loaded scene's images; arrays are scattered to every worker once),
            and the TSDF is fused by tiles (:func:`ibmgpu.tiles.tiled_tsdf`); the same results as in this process
            (None: here).
        sweep_options: fields of :class:`ibmgpu.stereo.PlaneSweepOptions`.
    """
    from .stereo import (
        FusionOptions,
        PlaneSweepOptions,
        depth_range_of_box,
        fuse_depth_maps,
        plane_sweep,
        sweep_masks,
    )

    backend, device, progress, log = execution.backend, execution.device, execution.progress, execution.log
    PlaneSweepOptions(**sweep_options).validate()
    scene = select_views(scene, views, for_silhouettes=False, log=log)
    if len(scene) < 2:
        raise InputError(f"stereo needs at least 2 views, got {len(scene)}")
    if fuse is not None:
        FusionOptions(**fuse).validate(len(scene) if refs is None else len(refs))
    if tsdf is not None:  # before the sweeps: a bad option is known now
        from .tsdf import TSDFOptions

        if not isinstance(tsdf, TSDFOptions):
            raise InputError(f"tsdf must be an ibmgpu.TSDFOptions, got {type(tsdf).__name__}")
        tsdf.validate()
        n_maps = len(scene) if refs is None else len(refs)
        if tsdf.min_agree is not None and tsdf.min_agree > n_maps - 1:
            raise InputError(
                f"min_agree={tsdf.min_agree} asks more other maps to confirm a depth than the {n_maps} depth maps "
                f"will have: at most {n_maps - 1} (0: integrate every depth)"
            )
        check_number(resolution, "resolution", at_least=1, whole=True, unit="voxels")
    masks = references = None
    if silhouettes is not None or scene.masks is not None:
        silhouettes = silhouettes or SilhouetteOptions()
        masks, method = scene_silhouettes(scene, silhouettes, progress=progress, log=log)
        references, line = sweep_masks(masks, silhouettes.padding(method))
        log(line)
    fusing = fuse is not None or tsdf is not None
    refs = list(range(len(scene))) if refs is None and fusing else [0] if refs is None else list(refs)
    for index in [*refs, *(sources or [])]:
        if not 0 <= index < len(scene):
            raise InputError(f"view {index} does not exist: the views used are 0..{len(scene) - 1}")
    if sources and not fusing and refs[0] in sources:
        raise InputError(
            f"the sources {list(sources)} include the reference view {refs[0]}: a view is not its own source"
        )
    partners = {
        ref: [s for s in sources if s != ref] if sources else nearest_views(scene.cameras, ref, 2) for ref in refs
    }
    alone = [ref for ref, chosen in partners.items() if not chosen]
    if alone:
        raise InputError(
            f"the sources {list(sources)} leave reference view(s) {alone} without a source (with --fuse "
            "the sources serve every reference: give at least two, or leave them to the nearest cameras)"
        )
    log(
        f"sources: {'as given' if sources else 'the two nearest cameras'}"
        + (f" ({partners[refs[0]]})" if len(refs) == 1 else "")
    )
    box = None
    if depth_range is None or tsdf is not None:
        if masks is None and bbox is None:
            raise InputError(
                "give a box or silhouettes to bound the TSDF's grid (--bbox, or --silhouettes auto)"
                if tsdf is not None
                else "give a depth range (near, far), a box, or silhouettes to bound the scene (--depth-range, --bbox, "
                "or --silhouettes auto)"
            )
        box = reconstruction_box(scene.cameras, masks, bbox, log=log)
        log(
            ("depth range: from the box " if depth_range is None else "box ")
            + f"{np.round(box[0], 5).tolist()} - {np.round(box[1], 5).tolist()} "
            f"({'--bbox' if bbox is not None else 'around the silhouettes'})"
            + (", per reference" if depth_range is None else "")
        )
    # one reference decodes only its views (the lazy sequence); several decode every view once
    images = scene.images if len(refs) == 1 else [scene.images[v] for v in range(len(scene))]
    started = time.perf_counter()
    sweeps = bar(progress and len(refs) > 1, "plane sweeps", "view", len(refs))
    arguments = {
        ref: dict(
            ref=ref,
            sources=partners[ref],
            depth_range=depth_range if depth_range is not None else depth_range_of_box(scene.cameras[ref], *box),
            backend=backend,
            device=device,
            **sweep_options,
        )
        for ref in refs
    }
    if client is None:
        maps = []
        for ref in refs:
            maps.append(plane_sweep(scene.cameras, images, masks=references, **arguments[ref]))
            if sweeps is not None:
                sweeps.update(1)
    else:  # the backend chosen here, not by each worker (a worker with a GPU would choose another)
        for keywords in arguments.values():
            keywords["backend"] = backends.choose_backend(backend, device, "plane sweep")
        maps = _sweeps_on_cluster(client, scene, references, arguments, sweeps)
        log(f"plane sweeps: {len(refs)} references on {len(client.scheduler_info()['workers'])} Dask workers")
    if sweeps is not None:
        sweeps.close()
    run = StereoRun(scene, maps, images, time.perf_counter() - started)
    if fuse is not None:
        fusing_bar = bar(progress, "fusion", "map", len(maps))
        run.fused = fuse_depth_maps(maps, images, progress=fusing_bar.update if fusing_bar else None, **fuse)
        if fusing_bar is not None:
            fusing_bar.close()
    if tsdf is not None:
        from .tsdf import fuse_tsdf
        from .visual_hull import visual_hull

        grid = VoxelGrid.from_bbox(*box, resolution)
        hull = None if masks is None else visual_hull(scene.cameras, masks, grid, backend=backend, device=device)
        closed = "the silhouettes' hull closes it" if hull is not None else "no silhouettes: an open surface"
        log(f"tsdf: grid {grid.shape} on the box; {closed}")
        if client is None:
            run.tsdf = fuse_tsdf(maps, grid, tsdf, hull=hull, backend=backend, device=device, log=log)
        else:  # by tiles on the cluster: the same distance
            from .tiles import tiled_tsdf

            tiled = tiled_tsdf(maps, grid, tsdf, hull=hull, client=client, backend=backend, device=device, log=log)
            log(f"tsdf: {len(tiled.tiling)} tiles on the cluster in {tiled.seconds:.2f} s")
            run.tsdf = tiled.result
    return run


def _sweeps_on_cluster(client, scene: Scene, masks, arguments: dict, progress) -> list:
    """The depth maps of ``arguments`` (ref -> plane_sweep's keywords), one task per reference on ``client``'s
    workers, in the order of ``arguments``. Images and masks that are files (LazyImages) travel as paths, arrays
    are scattered once to every worker."""
    from distributed import as_completed

    from .io.images import LazyImages
    from .stereo import plane_sweep
    from .tiles import TASK_RETRIES

    def shared(values):
        if values is None or isinstance(values, LazyImages):
            return values
        return client.scatter(list(values), broadcast=True)

    images, masks = shared(scene.images), shared(masks)
    futures = [
        client.submit(plane_sweep, scene.cameras, images, masks=masks, retries=TASK_RETRIES, **keywords)
        for keywords in arguments.values()
    ]
    for _ in as_completed(futures):
        if progress is not None:
            progress.update(1)
    return client.gather(futures)


def scene_graphcut(hull_run: HullRun, options, *, execution: Execution = DEFAULT_EXECUTION):
    """The volumetric graph cut (Vogiatzis et al.) inside a scene's visual hull (from :func:`scene_hull`).

    Args:
        hull_run: the hull and the views it came from. options: :class:`ibmgpu.graphcut.GraphCutOptions`.

    Returns:
        :class:`ibmgpu.graphcut.GraphCutResult`.
    """
    from .graphcut import GRAPH_CUT_STAGES, volumetric_graph_cut

    stages = bar(execution.progress, "graph cut", "stage", len(GRAPH_CUT_STAGES))

    def on_stage(stage: str) -> None:
        if stages is not None:
            stages.update(GRAPH_CUT_STAGES.index(stage) - stages.n)  # the stages before this one are done
            stages.set_postfix_str(stage)

    scene = hull_run.scene
    images = [scene.images[v] for v in range(len(scene))]
    result = volumetric_graph_cut(
        scene.cameras, images, hull_run.volume, options, backend=execution.backend, device=execution.device,
        progress=on_stage, log=execution.log,
    )  # fmt: skip
    if stages is not None:
        stages.close()
    return result


def scene_files(scene: Scene) -> list:
    """Every file a scene was read from: its images, masks and camera files (the outputs must not be these)."""
    files = list(scene.images.paths) + (list(scene.masks.paths) if scene.masks is not None else [])
    root = Path(scene.root)
    patterns = (
        "*_par.txt",
        "*_good_silhouette_images.txt",
        "*.mat",
        "viff.xml",
        "transforms.json",
        "cameras.json",
        "cameras.txt",
        "images.txt",
        "points3D.txt",
        "sparse/**/*.txt",
    )
    for pattern in patterns:
        files.extend(root.glob(pattern))
    return files


def write_volume(
    volume: Volume, path, *, cameras=None, images=None, smooth: int | None = None, points: bool = False
) -> str:
    """Write ``volume`` as ``.npz``, as coloured points (``points``: the voxel centres, PLY), or as a mesh whose
    vertex colours come from the volume's own colours when it has them, else from the views when images are given.

    The mesh is :func:`ibmgpu.mesh.volume_surface` (what the volume encloses, ``smooth`` Taubin steps, None: the
    default; specks dropped).

    Returns:
        a one-line summary of what was written.
    """
    from .mesh import save_mesh, save_points, volume_surface
    from .raster import visible_vertex_colours

    path = Path(path)
    if path.suffix.lower() == ".npz":
        volume.save(path)
        return f"{volume.n_occupied} voxels"
    if points:
        index = np.argwhere(volume.occupancy)
        colours = None if volume.colors is None else volume.colors[tuple(index.T)]
        save_points(volume.grid.index_to_world(index), path, colours)
        return f"{len(index)} coloured points"
    mesh = volume_surface(volume, smooth)
    specks = mesh.metadata["specks"]
    colours = None
    if volume.colors is not None:
        colours = volume_colors_at(volume, np.asarray(mesh.vertices))
    elif images is not None and len(mesh.faces):  # z-buffer visibility, the seeing views weighted by their angle
        colours = visible_vertex_colours(mesh, cameras, images)
    if colours is not None and len(colours):
        mesh.visual.vertex_colors = np.hstack([colours, np.full((len(colours), 1), 255, np.uint8)])
    save_mesh(mesh, path)
    dropped = f", {specks['pieces']} specks dropped ({specks['faces']} faces)" if specks["pieces"] else ""
    return (
        f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}, "
        f"{mesh.metadata['smooth_iterations']} Taubin steps{dropped}"
    )


def volume_colors_at(volume: Volume, points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: the colour of the nearest coloured occupied voxel to each point (grey when none is)."""
    from scipy.spatial import cKDTree

    coloured = volume.occupancy & (np.isfinite(volume.score) if volume.score is not None else True)
    index = np.argwhere(coloured)
    if len(index) == 0:
        return np.full((len(points), 3), 160, np.uint8)
    _, nearest = cKDTree(volume.grid.index_to_world(index)).query(points)
    return volume.colors[tuple(index[nearest].T)]


@dataclass
class CalibrationRun:
    """Zhang calibration from chessboard photographs.

    Attributes:
        calibration: the (left) camera's :class:`ibmgpu.calibration` result (K, dist, poses, residuals, rms).
        pair: the stereo pair's result (left, right, R, t, rms) when right images were given, else None.
        corners: (M, 2) detected corners per (left) image, in the board's point order.
    """

    calibration: object
    pair: object | None
    corners: list[np.ndarray]


def detect_chessboards(paths: Sequence, columns: int, rows: int, *, progress: bool = False) -> list[np.ndarray]:
    """(columns * rows, 2) inner corners of the chessboard in each image; every image must show the whole board."""
    from .calibration import find_chessboard
    from .io.images import read_rgb

    corners, missing = [], []
    views = bar(progress, "chessboard corners", "view", len(paths))
    for path in paths:
        found = find_chessboard(read_rgb(path), columns, rows)
        (missing.append(path.name) if found is None else corners.append(found))
        if views is not None:
            views.update(1)
    if views is not None:
        views.close()
    if missing:
        raise InputError(
            f"no {columns}x{rows} chessboard found in {', '.join(missing)}: remove them or fix the board size"
        )
    return corners


def calibrate_images(
    paths: Sequence, board: tuple[int, int, float], *, right_paths: Sequence | None = None,
    execution: Execution = DEFAULT_EXECUTION,
) -> CalibrationRun:  # fmt: skip
    """Chessboard images -> corners -> Zhang's calibration (a stereo pair when ``right_paths`` are given, paired in
    order with ``paths``).

    Args:
        paths: at least 3 images of the board (one size). board: (columns, rows, square side) of inner corners.
    """
    from .calibration import calibrate_planar, calibrate_stereo, chessboard_points
    from .io.images import image_size

    columns, rows, square = board
    if right_paths is not None:
        if len(paths) != len(right_paths):
            raise InputError(f"stereo: {len(paths)} left images but {len(right_paths)} right images")
        shared = {Path(p).resolve() for p in paths} & {Path(p).resolve() for p in right_paths}
        if shared:
            raise InputError(f"stereo: {len(shared)} images are both left and right (e.g. {sorted(shared)[0]})")
    if len(paths) < 3:
        raise InputError(f"calibration needs at least 3 views of the board, got {len(paths)}")
    sizes = {image_size(p) for p in [*paths, *(right_paths or [])]}
    if len(sizes) > 1:
        raise InputError(f"the images have different sizes: {sorted(sizes)}")
    size, points = sizes.pop(), chessboard_points(columns, rows, square)
    left = detect_chessboards(paths, columns, rows, progress=execution.progress)
    if right_paths is None:
        return CalibrationRun(calibrate_planar(points, left, size), None, left)
    right = detect_chessboards(right_paths, columns, rows, progress=execution.progress)
    pair = calibrate_stereo(points, left, right, size)
    if pair.rms > max(1.0, 3 * max(pair.left.rms, pair.right.rms)):
        execution.log(
            f"warning: the pair's RMS ({pair.rms:.2f} px) is far above each camera's: the left and right images "
            "may not show the board at the same moments (they pair in sorted order)"
        )
    return CalibrationRun(pair.left, pair, left)


def residual_picture(path, paths: Sequence, corners: list[np.ndarray], residuals: list[np.ndarray]) -> int:
    """Write a PNG of the worst view: detected corners (green) and their residuals x 20 (red). Returns its index."""
    import cv2

    from .io.images import read_rgb
    from .render import save_png

    worst = int(np.argmax([np.mean(np.sum(r**2, axis=1)) for r in residuals]))
    rms = float(np.sqrt(np.mean(np.sum(residuals[worst] ** 2, axis=1))))
    image = np.ascontiguousarray(read_rgb(paths[worst]))
    for (u, v), (du, dv) in zip(corners[worst], residuals[worst], strict=True):
        centre = (round(u), round(v))
        cv2.circle(image, centre, 3, (0, 200, 0), 1, cv2.LINE_AA)
        cv2.line(image, centre, (round(u + 20 * du), round(v + 20 * dv)), (230, 0, 0), 1, cv2.LINE_AA)
    label = f"{Path(paths[worst]).name}: RMS {rms:.3f} px (residuals x20)"
    cv2.putText(image, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
    save_png(image, path)
    return worst
