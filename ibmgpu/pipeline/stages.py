"""The seven stages of ``ibmgpu reconstruct``, each one function ``(run, folder) -> Outcome``.

Every stage reads what it needs from the finished folders of the stages before it (never from memory of an earlier
stage, so a reused stage and a fresh one feed the next stage alike) and writes its outputs into ``folder`` (the
stage's ``.STAGE.partial`` folder, put in place by :mod:`ibmgpu.pipeline.runner` when the function returns).
Readers of the stage folders are here too (:class:`StageReader`), so the layout is written down once.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..outputs import write_text

BOX_MARGIN = 0.05  # share of the silhouettes' box added on each side (pipelines.reconstruction_box's)
SPARSE_BOX_PERCENTILES = (2.0, 98.0)  # the SfM points that bound the scene without silhouettes
SPARSE_BOX_MARGIN = 0.15  # share of that box added on each side


@dataclass
class Outcome:
    """What a stage reports: the line printed, the automatic choices (name -> value with its reason), notes."""

    summary: str
    choices: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class StageSkipped(Exception):
    """Raised by a stage that finds nothing to do (no silhouette method fits): recorded as skipped, with the reason
    and the choices made on the way."""

    def __init__(self, reason: str, choices: dict | None = None):
        super().__init__(reason)
        self.reason, self.choices = reason, choices or {}


def write_json(path: Path, data) -> None:
    from ..structure_from_motion.scene_folder import json_safe

    write_text(path, json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")


def save_mask_png(mask: np.ndarray, path: Path) -> None:
    """An (H, W) mask as a uint8 0 / 255 PNG."""
    import cv2

    from ..outputs import write_bytes

    write_bytes(path, cv2.imencode(".png", (np.asarray(mask) != 0).astype(np.uint8) * 255)[1].tobytes())


def images_of(scene) -> list[np.ndarray]:
    """Every view of ``scene`` decoded once: (H, W, 3) uint8 RGB."""
    return [scene.images[view] for view in range(len(scene))]


class StageReader:
    """The finished stage folders of one reconstruction folder ``out``, read (and cached) for the next stages."""

    def __init__(self, out: Path):
        self.out = out
        self._cache: dict[str, object] = {}

    def forget(self, stage: str) -> None:
        """Drop what was read of ``stage`` (it has just been rewritten)."""
        for key in [key for key in self._cache if key.startswith(stage)]:
            del self._cache[key]

    def _cached(self, key: str, load):
        if key not in self._cache:
            self._cache[key] = load()
        return self._cache[key]

    def cameras_record(self) -> dict:
        return self._cached("cameras.json", lambda: json.loads((self.out / "cameras" / "cameras.json").read_text()))

    def scene(self):
        """The :class:`ibmgpu.Scene` of the views the cameras stage kept (its ``scene`` folder, ``scene_views``)."""
        from ..scene import load_scene

        def load():
            record = self.cameras_record()
            folder = Path(record["scene"])
            folder = folder if folder.is_absolute() else self.out / folder
            return load_scene(folder).subset(record["scene_views"])

        return self._cached("cameras.scene", load)

    def images(self) -> list[np.ndarray]:
        return self._cached("cameras.images", lambda: images_of(self.scene()))

    def masks(self) -> list[np.ndarray] | None:
        """(H, W) bool per view, or None when the silhouettes stage found none."""
        from ..io.images import read_mask

        def load():
            folder = self.out / "silhouettes"
            if not folder.is_dir():
                return None
            return [read_mask(folder / f"{view:03d}.png") for view in range(len(self.scene()))]

        return self._cached("silhouettes.masks", load)

    def box(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(lo, hi, resolution) of ``hull/box.json``."""
        data = json.loads((self.out / "hull" / "box.json").read_text())
        return np.array(data["lo"], np.float64), np.array(data["hi"], np.float64), int(max(data["resolution"]))

    def grid(self):
        from ..grid import VoxelGrid

        lo, hi, resolution = self.box()
        return VoxelGrid.from_bbox(lo, hi, resolution)

    def hull(self):
        """The visual hull :class:`ibmgpu.Volume`, or None (no silhouettes)."""
        from ..grid import Volume

        path = self.out / "hull" / "hull.npz"
        return self._cached("hull.volume", lambda: Volume.load(path) if path.is_file() else None)

    def depth_maps(self) -> list:
        """The :class:`ibmgpu.stereo.DepthMap` of every reference view of ``depth/``."""
        from ..camera import Camera
        from ..stereo import DepthMap

        def load():
            folder = self.out / "depth"
            maps = []
            for ref in json.loads((folder / "scale.json").read_text())["views"]:
                with np.load(folder / f"{ref:03d}.npz", allow_pickle=False) as data:
                    height, width = data["depth"].shape
                    camera = Camera(data["K"], data["R"], data["t"], width=width, height=height,
                                    cheirality=int(data["cheirality"]))  # fmt: skip
                    maps.append(
                        DepthMap(data["depth"], data["cost"], data["confidence"], data["plane_depths"], ref, camera)
                    )
            return maps

        return self._cached("depth.maps", load)


# ---- cameras ----------------------------------------------------------------------------------------------------


def spread_views(count: int, limit: int | None) -> list[int]:
    """At most ``limit`` view indices of ``count``, evenly spread (all when ``limit`` is None or not smaller)."""
    if limit is None or count <= limit:
        return list(range(count))
    return sorted({int(round(v)) for v in np.linspace(0, count, limit, endpoint=False)})


def one_size(sizes: list[tuple[int, int]], names: list[str], what: str) -> tuple[list[int], str | None]:
    """(indices kept, the choice's reason or None): the ``what`` (photos, views) of the most common (width, height)
    of ``sizes`` (a tie: the most pixels), as the hull, depth maps and texture need one image size; all of them, and
    None, when they share one."""
    counts: dict[tuple[int, int], int] = {}
    for size in sizes:
        counts[size] = counts.get(size, 0) + 1
    if len(counts) == 1:
        return list(range(len(sizes))), None
    chosen = max(counts, key=lambda size: (counts[size], size[0] * size[1]))
    kept = [index for index, size in enumerate(sizes) if size == chosen]
    left = [names[index] for index, size in enumerate(sizes) if size != chosen]
    others = ", ".join(f"{count} of {w}x{h}" for (w, h), count in sorted(counts.items()) if (w, h) != chosen)
    listed = ", ".join(left[:5]) + (f" and {len(left) - 5} more" if len(left) > 5 else "")
    reason = (
        f"the {len(kept)} {what} of {chosen[0]}x{chosen[1]}, the most common size (the hull, depth maps and texture "
        f"need one size); left out {others}: {listed} (resize them to {chosen[0]}x{chosen[1]} to use them)"
    )
    return kept, reason


SFM_FILE = "sfm_key.txt"  # in cameras/scene: the key of the photos and options that SfM ran on


def structure_from_motion(run, photos: list[Path], masks: list[Path] | None, scene_folder: Path) -> tuple[str, str]:
    """Write the SfM scene folder of the photos to ``scene_folder``: copied from the last run's ``cameras/scene``
    when that was made from the same photos with the same backend (a quality change alters which views are kept,
    not the cameras), else by :func:`ibmgpu.sfm` on ``photos`` (features only inside ``masks`` when given: they go
    to the scene folder's ``masks/``). Returns (summary word, how: for the choices)."""
    from ..io.images import read_mask
    from ..structure_from_motion.pipeline import sfm
    from ..structure_from_motion.scene_folder import write_scene

    previous = run.out / "cameras" / "scene"
    key_file = previous / SFM_FILE
    if key_file.is_file() and key_file.read_text().strip() == run.sfm_key and (previous / "sfm.json").is_file():
        shutil.copytree(previous, scene_folder, symlinks=True)
        return "structure from motion reused", "the last run's (same photos, same backend): copied"
    mask_arrays = None if masks is None else [read_mask(path) for path in masks]
    result = sfm(photos, masks=mask_arrays, order="unordered", execution=run.execution)
    if len(result.registered) < 2:
        raise InputError(f"{run.input}: structure from motion registered {len(result.registered)} photos; need 2")
    write_scene(result, scene_folder, photos, mask_paths=masks)
    write_text(scene_folder / SFM_FILE, run.sfm_key + "\n")
    return "structure from motion", f"run on {len(photos)} photos (ibmgpu.sfm, order unordered)"


def cameras_stage(run, folder: Path) -> Outcome:
    """The scene's cameras (a scene folder), or structure from motion (a folder of photos) written as a scene
    folder under ``cameras/scene``; then the views kept (the scene's list of good silhouettes, the quality's
    limit) and ``cameras.json`` (each view's K, R, t and cheirality: -1 for a mirror-image calibration)."""
    from ..scene import load_scene

    choices, notes = {}, []
    reprojection = None
    if run.source == "photos":
        from ..io.images import image_size

        photos, masks = run.photos, run.photo_masks
        kept, why = one_size([image_size(path) for path in photos], [path.name for path in photos], "photos")
        if why is not None:
            choices["photos"] = why
            photos = [photos[index] for index in kept]
            masks = None if masks is None else [masks[index] for index in kept]
        if len(photos) < 3:
            raise InputError(f"{run.input}: {why}; structure from motion needs at least 3 photos of one size")
        summary, how = structure_from_motion(run, photos, masks, folder / "scene")
        shutil.copyfile(folder / "scene" / "sparse" / "points.ply", folder / "sparse_points.ply")
        scene = load_scene(folder / "scene")
        record = json.loads((folder / "scene" / "sfm.json").read_text())
        errors = record["reprojection_error_px"]
        reprojection = [errors.get(name) for name in scene.names]
        choices["structure from motion"] = how
        focals = ", ".join(f"{focal:g}" for focal in record["choices"].get("focal_px", []))  # one per camera (size)
        choices["focal"] = f"{focals} px (from: {record['focal_source']})"
        choices["pairs"] = str(record["choices"].get("pairs"))
        notes += [f"not registered: {name} ({why})" for name, why in record["unregistered"].items()]
        scene_folder, source = "cameras/scene", "sfm"
        known = [e for e in reprojection if e is not None]
        sfm_line = (
            f"{summary}: {len(record['registered'])} of {record['images']} photos registered, {record['points']} "
            f"points, mean reprojection {np.mean(known) if known else float('nan'):.3f} px; "
        )
    else:
        scene = run.scene
        scene_folder, source, sfm_line = str(Path(scene.root).resolve()), scene.format, ""
        notes += list(scene.notes)
    listed = scene.silhouette_views
    views = list(range(len(scene)))
    if listed is not None and len(listed) < len(scene):
        views = list(listed)
        choices["views"] = f"the {len(listed)} of {len(scene)} views the scene lists as having good silhouettes"
    kept, why = one_size([scene.cameras[v].image_size for v in views], [scene.names[v] for v in views], "views")
    if why is not None:
        views = [views[index] for index in kept]
        choices["image size"] = why
    if len(views) > run.tier.max_views:
        views = [views[i] for i in spread_views(len(views), run.tier.max_views)]
        choices["views"] = f"{len(views)} views evenly spread (quality {run.tier.name}: at most {run.tier.max_views})"
    if len(views) < 2:
        raise InputError(f"{run.input}: {len(views)} usable view(s); a reconstruction needs at least 2")
    kept = scene.subset(views)
    entries = []
    inputs = {path.name: path for path in run.photos}  # SfM: the input photo, not its copy in cameras/scene
    for name, path, camera in zip(kept.names, kept.images.paths, kept.cameras, strict=True):
        width, height = camera.image_size
        entries.append(
            {"name": name, "image": str(Path(inputs.get(name, path)).resolve()), "width": width, "height": height,
             "K": camera.K, "R": camera.R, "t": camera.t, "cheirality": camera.cheirality}
        )  # fmt: skip
    if reprojection is not None:
        reprojection = [reprojection[v] for v in views]
    write_json(
        folder / "cameras.json",
        {"views": entries, "source": source, "reprojection_px": reprojection, "scene": scene_folder,
         "scene_views": views},
    )  # fmt: skip
    size = kept.cameras[0].image_size
    return Outcome(f"{sfm_line}{len(views)} views of {size[0]}x{size[1]} ({source})", choices, notes)


# ---- silhouettes ------------------------------------------------------------------------------------------------


def find_silhouettes(scene) -> tuple[list[np.ndarray] | None, str, str]:
    """(masks or None, method, reason): the scene's masks when it has them, else the method its image borders
    call for (:func:`ibmgpu.silhouettes.choose_method`), else none (the reason says why)."""
    from ..pipelines import scene_silhouettes
    from ..silhouettes import SilhouetteOptions, choose_method

    if scene.masks is not None:
        masks, _ = scene_silhouettes(scene, SilhouetteOptions(method="masks"))
        return masks, "masks", f"the scene's masks/ folder ({len(masks)} masks)"
    sample = [scene.images[v] for v in np.linspace(0, len(scene) - 1, min(len(scene), 5)).astype(int)]
    try:
        method, reason = choose_method(sample)
        masks, _ = scene_silhouettes(scene, SilhouetteOptions(method=method))
    except InputError as error:
        found = str(error).split("; give ", 1)[0]  # its fixes name options of the silhouettes verbs, not this one's
        return None, "none", f"{found}; {NO_SILHOUETTES_FIX}"
    return masks, method, reason


NO_SILHOUETTES_FIX = (
    "for the hull-based methods, give a scene folder with a masks/ folder, or photograph the object against a dark "
    "or one-colour backdrop (without silhouettes the surface is the depth maps' TSDF)"
)


def silhouettes_stage(run, folder: Path) -> Outcome:
    """One mask per view (``NNN.png``, 0 / 255) from :func:`find_silhouettes`; none (:class:`StageSkipped`) when
    no method fits the images."""
    masks, method, reason = find_silhouettes(run.reader.scene())
    if masks is None:
        raise StageSkipped(f"no silhouettes: {reason}", {"method": "none (the reason says why)"})
    for view, mask in enumerate(masks):
        save_mask_png(mask, folder / f"{view:03d}.png")
    share = float(np.mean([np.count_nonzero(m) / m.size for m in masks]))
    summary = f"{len(masks)} masks by {method}, {share:.0%} of each image on average"
    from ..silhouettes import SilhouetteOptions

    padding = SilhouetteOptions().padding(method)  # the depth stage erodes its reference masks by it
    return Outcome(summary, {"method": f"{method}: {reason}", "padding_px": padding})


# ---- hull -------------------------------------------------------------------------------------------------------


def scene_box(run) -> tuple[np.ndarray, np.ndarray, str]:
    """(lo, hi, where from): around the silhouettes' cones; without silhouettes the SfM points' box, else the
    volume every camera sees."""
    from ..grid import common_view_box, grown_box, silhouette_box

    scene, masks = run.reader.scene(), run.reader.masks()
    if masks is not None:
        lo, hi = silhouette_box(scene.cameras, masks, margin=BOX_MARGIN)
        return lo, hi, f"around the silhouettes' cones, grown by {BOX_MARGIN:.0%}"
    points_file = run.out / "cameras" / "sparse_points.ply"
    if points_file.is_file():
        import trimesh

        points = np.asarray(trimesh.load(points_file, process=False).vertices)
        lo, hi = np.percentile(points, SPARSE_BOX_PERCENTILES, axis=0)
        lo, hi = grown_box(lo, hi, SPARSE_BOX_MARGIN)
        return (
            lo,
            hi,
            (
                f"the SfM points between their {SPARSE_BOX_PERCENTILES[0]:g}th and {SPARSE_BOX_PERCENTILES[1]:g}th "
                f"percentiles, grown by {SPARSE_BOX_MARGIN:.0%} (no silhouettes)"
            ),
        )
    lo, hi = common_view_box(scene.cameras)
    return lo, hi, "the volume every camera sees (no silhouettes)"


def hull_stage(run, folder: Path) -> Outcome:
    """The box (``box.json``) and, with silhouettes, the visual hull on the quality's grid (``hull.npz``)."""
    from .. import backends
    from ..grid import VoxelGrid
    from ..pipelines import COLLAPSED_HULL_SHARE
    from ..visual_hull import visual_hull

    lo, hi, where = scene_box(run)
    grid = VoxelGrid.from_bbox(lo, hi, run.tier.resolution)
    write_json(folder / "box.json", {"lo": lo, "hi": hi, "resolution": list(grid.shape)})
    choices = {"box": f"{np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}: {where}"}
    masks = run.reader.masks()
    if masks is None:
        return Outcome(f"box only (no silhouettes), grid {grid.shape}", choices)
    scene = run.reader.scene()
    backend = backends.choose_backend(run.execution.backend, run.execution.device, "visual_hull")
    volume = visual_hull(scene.cameras, masks, grid, backend=backend, device=run.execution.device)
    share = volume.n_occupied / grid.n_voxels
    if share < COLLAPSED_HULL_SHARE:
        raise InputError(
            f"the visual hull collapsed to {volume.n_occupied} voxels ({share:.2%} of the box): the silhouettes "
            "disagree with each other or with the cameras; give masks in a masks/ folder, or --method stereo"
        )
    volume.save(folder / "hull.npz")
    return Outcome(f"{volume.n_occupied} voxels on a {grid.shape} grid ({share:.0%} of the box; {backend})", choices)


# ---- depth ------------------------------------------------------------------------------------------------------


def sweep_plan(run) -> tuple[float, int, int]:
    """(image scale, planes, evaluations): the quality's depth-map size and planes on this scene, and the sweep's
    work in pixel x plane x source evaluations over every reference view."""
    record = run.reader.cameras_record()
    scale = run.tier.depth_scale
    pixels = sum(round(scale * v["width"]) * round(scale * v["height"]) for v in record["views"])
    return scale, run.tier.planes, pixels * run.tier.planes * DEPTH_SOURCES


DEPTH_SOURCES = 2  # source views per reference: the two nearest cameras (stereo --fuse's default)


def depth_arrays(depth_map) -> dict[str, np.ndarray]:
    """The arrays of a :class:`ibmgpu.stereo.DepthMap`'s ``NNN.npz`` (:meth:`StageReader.depth_maps` reads them):
    depth, confidence, cost (H, W) float32, plane_depths (D,), the scaled camera's K, R, t and cheirality."""
    camera = depth_map.camera
    return {
        "depth": depth_map.depth.astype(np.float32), "confidence": depth_map.confidence.astype(np.float32),
        "cost": depth_map.cost.astype(np.float32), "plane_depths": np.asarray(depth_map.depths, np.float64),
        "K": camera.K, "R": camera.R, "t": camera.t, "cheirality": np.int8(camera.cheirality),
    }  # fmt: skip


def depth_stage(run, folder: Path) -> Outcome:
    """A plane sweep of every view against its two nearest, at the quality's image scale, over the box's depths:
    ``NNN.npz`` (depth, confidence, cost, plane depths, the scaled camera), ``NNN.png`` (colour-mapped on one
    scale for all views: ``scale.json``)."""
    import cv2

    from ..outputs import write_with
    from ..pipelines import nearest_views
    from ..render import save_png, scaled_camera
    from ..stereo import depth_range_of_box, epipolar_travel, plane_sweep, sweep_masks
    from .report import depth_colours  # the report's colouring of the maps: one scale for the PNGs and the page

    scene, masks = run.reader.scene(), run.reader.masks()
    lo, hi, _ = run.reader.box()
    scale, planes, _ = sweep_plan(run)
    cameras = [scaled_camera(camera, scale) for camera in scene.cameras]
    images, small_masks, notes = [], None if masks is None else [], []
    for view, image in enumerate(run.reader.images()):
        size = cameras[view].image_size
        images.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA) if scale != 1 else image)
        if masks is not None:
            small_masks.append(cv2.resize(masks[view].astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0)
    if small_masks is not None:
        padding = int(run.records["silhouettes"].choices.get("padding_px", 0))
        small_masks, line = sweep_masks(small_masks, int(round(padding * scale)))
        notes.append(line)
    maps = []
    bar = run.bar("depth maps", "view", len(cameras))
    for ref in range(len(cameras)):
        sources = nearest_views(cameras, ref, DEPTH_SOURCES)
        near, far = depth_range_of_box(cameras[ref], lo, hi)
        useful = max(2, int(np.ceil(16 * epipolar_travel(cameras[ref], [cameras[s] for s in sources], near, far))))
        maps.append(
            plane_sweep(
                cameras, images, ref=ref, sources=sources, depth_range=(near, far), masks=small_masks,
                n_planes=min(planes, useful), window=run.tier.window, backend=run.execution.backend,
                device=run.execution.device,
            )
        )  # fmt: skip
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    finite = np.concatenate([m.depth[np.isfinite(m.depth)] for m in maps])
    if finite.size == 0:
        raise InputError("no depth map matched any pixel: the views do not overlap in the box")
    near, far = (float(v) for v in np.percentile(finite, [1, 99]))
    for depth_map in maps:
        arrays = depth_arrays(depth_map)

        def write(temporary: Path, arrays=arrays) -> None:
            with open(temporary, "wb") as stream:
                np.savez_compressed(stream, **arrays)

        write_with(folder / f"{depth_map.ref:03d}.npz", write)
        save_png(depth_colours(depth_map.depth, near, far), folder / f"{depth_map.ref:03d}.png")
    write_json(folder / "scale.json", {"near": near, "far": far, "colormap": "turbo", "views": list(range(len(maps)))})
    valid = float(np.mean([np.isfinite(m.depth).mean() for m in maps]))
    width, height = cameras[0].image_size
    return Outcome(
        f"{len(maps)} depth maps of {width}x{height}, {planes} planes at most, window {run.tier.window}; "
        f"{valid:.0%} of pixels with a depth; colour scale {near:.4g} - {far:.4g}",
        {},
        notes,
    )


# ---- surface ----------------------------------------------------------------------------------------------------


def surface_stage(run, folder: Path) -> Outcome:
    """The method's volume on the hull's grid (``surface.npz``) and, for the level set and the TSDF, the scalar
    field whose zero level is the surface (``field.npz``: ``values``, ``level``, ``inside``, and ``measured`` for
    an unclosed TSDF)."""
    method = run.method
    scene, hull = run.reader.scene(), run.reader.hull()
    execution = {"backend": run.execution.backend, "device": run.execution.device}
    notes: list[str] = []
    field_arrays = None
    if method == "hull":
        volume, summary = hull, f"the visual hull, {hull.n_occupied} voxels"
    elif method == "carve":
        from ..photo import space_carving

        bar = run.bar("carving", "pass")

        def on_pass(round_index, direction, tested, carved):
            if bar is not None:
                bar.set_postfix(round=round_index, sweep=direction, carved=carved)
                bar.update(1)

        volume, report = space_carving(
            scene.cameras, run.reader.images(), hull.grid, masks=run.reader.masks(), initial=hull, progress=on_pass,
            **execution,
        )  # fmt: skip
        if bar is not None:
            bar.close()
        notes += list(report.notes)
        summary = f"photo hull {volume.n_occupied} voxels after {report.rounds} rounds ({report.carved} carved)"
    elif method == "graphcut":
        from ..graphcut import GraphCutOptions, volumetric_graph_cut

        result = volumetric_graph_cut(
            scene.cameras, run.reader.images(), hull, GraphCutOptions(), log=notes.append, **execution
        )
        volume = result.volume
        summary = f"graph cut {volume.n_occupied} of the hull's {hull.n_occupied} voxels"
    elif method == "levelset":
        from ..levelset import LevelSetOptions, volumetric_level_set

        result = volumetric_level_set(
            scene.cameras, run.reader.images(), hull, LevelSetOptions(), log=notes.append, **execution
        )
        volume = result.volume
        field_arrays = {"values": result.phi, "level": np.float64(0.0), "inside": np.str_("below")}
        summary = f"level set {volume.n_occupied} voxels after {result.steps} steps"
    elif method == "stereo":
        from ..tsdf import TSDFOptions, fuse_tsdf

        result = fuse_tsdf(run.reader.depth_maps(), run.reader.grid(), TSDFOptions(), hull=hull, log=notes.append,
                           **execution)  # fmt: skip
        volume = result.volume
        field_arrays = {"values": result.tsdf, "weight": result.weight, "measured": result.measured,
                        "closed": np.bool_(result.hull is not None)}  # fmt: skip
        if result.hull is not None:
            field_arrays["hull"] = result.hull
        closed = "closed by the silhouettes' hull" if hull is not None else "open (no silhouettes)"
        summary = f"TSDF of {len(run.reader.depth_maps())} depth maps, {volume.n_occupied} voxels inside, {closed}"
    else:  # the caller checked the method
        raise InputError(f"unknown method {method!r}")
    if volume.n_occupied == 0:
        raise InputError(f"the {method} surface is empty: nothing to mesh; try another --method")
    volume.save(folder / "surface.npz")
    if field_arrays is not None:
        from ..outputs import write_with

        def write(temporary: Path) -> None:
            with open(temporary, "wb") as stream:
                np.savez_compressed(stream, kind=np.str_(method), **field_arrays)

        write_with(folder / "field.npz", write)
    return Outcome(summary, {}, notes)


# ---- mesh -------------------------------------------------------------------------------------------------------


def surface_mesh(run):
    """The surface stage's mesh: marching cubes of its field's zero level (level set, TSDF), else the occupancy's
    cleaned surface (:func:`ibmgpu.mesh.volume_surface`: smoothed, specks dropped)."""
    from ..grid import Volume
    from ..mesh import volume_surface

    surface = run.out / "surface"
    volume = Volume.load(surface / "surface.npz")
    field_file = surface / "field.npz"
    if not field_file.is_file():
        return volume, volume_surface(volume)
    with np.load(field_file, allow_pickle=False) as data:
        kind = str(data["kind"])
        if kind == "levelset":
            from ..mesh import scalar_to_mesh

            return volume, scalar_to_mesh(data["values"], volume.grid, float(data["level"]), inside="below")
        from ..tsdf import TSDFResult

        hull = data["hull"] if "hull" in data.files else None
        result = TSDFResult(data["values"], data["weight"], volume.grid, data["measured"], hull)
        return volume, result.to_mesh()


def mesh_stage(run, folder: Path) -> Outcome:
    """Marching cubes of the surface, coloured per vertex: the volume's own colours (carving), else the mean of the
    views that see each vertex (z-buffer visibility, weighted by the angle): ``mesh.ply``."""
    from ..mesh import save_mesh
    from ..pipelines import volume_colors_at
    from ..raster import visible_vertex_colours

    volume, mesh = surface_mesh(run)
    if len(mesh.faces) == 0:
        raise InputError("the surface has no mesh (marching cubes found no face); try another --method")
    scene = run.reader.scene()
    if volume.colors is not None:
        colours, source = volume_colors_at(volume, np.asarray(mesh.vertices)), "the carved voxels' colours"
    else:
        colours = visible_vertex_colours(
            mesh, scene.cameras, run.reader.images(), backend=run.execution.backend, device=run.execution.device
        )
        source = "the views that see each vertex (z-buffer), weighted by the angle"
    mesh.visual.vertex_colors = np.hstack([colours, np.full((len(colours), 1), 255, np.uint8)])
    save_mesh(mesh, folder / "mesh.ply")
    summary = f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}"
    return Outcome(summary, {"colours": source})


# ---- texture ----------------------------------------------------------------------------------------------------


def texture_stage(run, folder: Path) -> Outcome:
    """The mesh textured from the views (:func:`ibmgpu.texture.texture_mesh`): ``model.glb`` and ``model.obj``
    with ``model.mtl`` and ``model.png``."""
    import trimesh

    from ..texture import TextureOptions, save_textured_mesh, texture_mesh

    mesh = trimesh.load(run.out / "model" / "mesh.ply", process=False)
    scene = run.reader.scene()
    options = TextureOptions(drop_degenerate=True, max_atlas_size=run.tier.atlas)
    result = texture_mesh(
        mesh, scene.cameras, run.reader.images(), options, backend=run.execution.backend, device=run.execution.device
    )
    for name in ("model.glb", "model.obj"):
        save_textured_mesh(result.mesh, result.uv, result.atlas, folder / name)
    report = result.report
    used = sum(count > 0 for count in report["faces_per_view"])
    height, width = report["atlas_size"]
    return Outcome(
        f"{len(result.labels)} faces from {used} of {len(scene)} views, atlas {width}x{height}",
        {"atlas": f"{width}x{height}: {report['atlas_rule']}"},
        [f"{report['unseen_faces']} faces no view sees; {report['dropped_degenerate_faces']} degenerate faces dropped"],
    )
