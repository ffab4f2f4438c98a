"""TSDF fusion (Curless & Levoy 1996): depth maps integrated into a truncated signed distance on a voxel grid, and
the mesh of its zero level.

Each depth map's pixels vote for the signed distance of the voxels along their rays, within a truncation band
around the surface they saw; a voxel keeps the weighted running average over the views (kernel contract:
:mod:`ibmgpu.kernels.numpy.tsdf`). A pixel's weight is its evidence: the plane sweep's confidence (1 - best /
second best cost) times the cosine between its ray and the surface normal its depth map shows (grazing views and
depth discontinuities count little), so no confidence threshold has to be tuned. The truncation comes from the
data: the larger of ``TRUNCATION_VOXELS`` voxels and ``TRUNCATION_PLANES`` of the sweep's plane steps (the depth
maps' own resolution). With a visual hull, the voxels no view measured are decided (:func:`closed_by_hull`) and
the mesh is closed; without one, the mesh covers the measured voxels only. Masks act through the depth maps (a
sweep with masks has no depth off them). A depth counts only when ``min_agree`` other maps confirm it (the point
fusion's test, :func:`ibmgpu.stereo.confirmed_pixels`); the others weigh nothing (a depth too deep would write "in
front" inside the object, where no right depth writes). The mesh is marching cubes of the signed distance
(sub-voxel), not of an occupancy.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from . import backends
from .errors import InputError
from .grid import ChoicesVolume, Volume, VoxelGrid, require_grid, require_volume
from .memory import check_allocation
from .mesh import without_specks
from .views import check_callback, check_number, index_projections

TRUNCATION_VOXELS = 3.0  # the band spans at least this many voxels each side (the sub-voxel zero level needs two)
TRUNCATION_PLANES = 3.0  # and at least this many plane steps of the sweep (a depth map is good to a step or two)
MAX_WEIGHT = 64.0  # a voxel's weight stops growing here (Curless & Levoy's cap: later views still move it)
MIN_WEIGHT_SHARE = 0.5  # a voxel with less weight than this share of the median pixel's is unmeasured
# other maps that must confirm a depth before it is integrated (fuse_depth_maps' default): a depth too deep by more
# than the truncation writes "in front" into the object's inside, where no right depth writes (it lies beyond their
# band behind the surface), so one wrong depth carves a pit there; the accuracy table's scenes at 64^3 (90th
# percentile of the solid's surface voxels' distance, sphere / pocketed cylinder): 7.72 / 5.03 voxels without the
# test, 4.42 / 3.45 with 1, 2.92 / 3.66 with 2 (measured with the depths dropped; now they weigh nothing instead)
MIN_AGREE = 2
# the host's arrays per voxel: the float32 distance and weight, the kernel's two outputs, a float64 meshing copy,
# and the closing's nearest-measured indices (3 x int64)
TSDF_BYTES_PER_VOXEL = 4 * 4 + 8 + 3 * 8
# the depth and weight images one kernel call takes: every view at once when they fit (the volume then stays in the
# kernel, on the GPU on the device, across all views), else this many bytes' worth per call
LAUNCH_BYTES = 512 * 2**20
# the mesh's iso-level, in truncation units: just above 0, so saddles between voxels saturated at -1 and +1 (the
# hull's fill, the clamp) resolve as connected rather than tying (exact ties left edges shared by four faces:
# 117 of 534k on the dino at 128^3; a random +-1 field 198 at level 0, none at 1e-3)
MESH_LEVEL = 1e-3


@dataclass(frozen=True)
class TSDFOptions:
    """Fusion parameters; None picks from the data.

    Attributes:
        truncation: half-width of the band around each measured surface (world units); None: the larger of
            ``TRUNCATION_VOXELS`` voxels and ``TRUNCATION_PLANES`` plane steps of the depth maps (printed, stored).
        max_weight: the cap of a voxel's accumulated weight.
        min_weight: a voxel counts as measured (for the mesh and the occupancy) from this accumulated weight on;
            None: ``MIN_WEIGHT_SHARE`` of the median weight of the maps' pixels with a depth (half of what one
            typical pixel gives: a sweep's confidences are often ~0.05, rendered truth's 1).
        min_agree: a depth is integrated only when this many other maps see its point at their depth there
            (:func:`ibmgpu.stereo.confirmed_pixels`, the tolerance the maps' resolution,
            :func:`ibmgpu.stereo.choose_tolerance`); 0: every depth (the maps are trusted, e.g. rendered truth).
            None: :data:`MIN_AGREE`, or every other map where there are fewer (one map: none).
        tolerance: the relative depth agreement of that test; None: the maps' depth resolution.
    """

    truncation: float | None = None
    max_weight: float = MAX_WEIGHT
    min_weight: float | None = None
    min_agree: int | None = None
    tolerance: float | None = None

    def validate(self) -> None:
        if self.truncation is not None:
            check_number(self.truncation, "truncation (world units, or None)", above=0)
        check_number(self.max_weight, "max_weight", above=0)
        if self.min_agree is not None:
            check_number(self.min_agree, "min_agree (other maps; 0: none; or None)", at_least=0, whole=True)
        if self.tolerance is not None:
            check_number(self.tolerance, "tolerance (a relative depth, or None)", above=0, below=1)
        if self.min_weight is None:
            return
        check_number(self.min_weight, "min_weight (or None)", above=0)
        if self.min_weight > self.max_weight:
            raise InputError(f"min_weight ({self.min_weight:g}) must not exceed max_weight ({self.max_weight:g})")


@dataclass
class TSDFResult:
    """The fused distance.

    Attributes:
        tsdf: (nx, ny, nz) float32 signed distance in units of the truncation, in [-1, 1], negative inside; where
            no view measured a voxel: the hull's side (-1 inside, +1 outside) when a hull was given, else +1.
        weight: (nx, ny, nz) float32 accumulated weight (0: not measured). grid: the grid.
        measured: (nx, ny, nz) bool, weight at least the run's min_weight. hull: the hull's occupancy or None.
        choices: what a repeat of the run needs (truncation and where it came from, the weights' rule).
        timings: seconds per stage. notes: the log lines.
    """

    tsdf: np.ndarray
    weight: np.ndarray
    grid: VoxelGrid
    measured: np.ndarray
    hull: np.ndarray | None
    choices: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def volume(self) -> TSDFVolume:
        """The solid tsdf < 0 as voxels (the weight as the score, the run's choices kept)."""
        return TSDFVolume(self.grid, self.tsdf < 0, score=self.weight, choices=self.choices)

    def to_mesh(self):
        """Marching cubes of the zero level (sub-voxel), world units: closed with a hull; else only the cells whose
        eight corners were measured (no surface is invented where no view looked). Specks are dropped
        (:func:`ibmgpu.mesh.without_specks`; ``mesh.metadata["specks"]`` says how many)."""
        from .mesh import scalar_to_mesh, signed_distance_mesh

        if self.hull is not None:
            mesh = scalar_to_mesh(self.tsdf, self.grid, MESH_LEVEL, inside="below")
        else:
            mesh = signed_distance_mesh(self.tsdf, self.grid, self.measured, level=MESH_LEVEL)
        return without_specks(mesh)


class TSDFVolume(ChoicesVolume):
    """A :class:`ibmgpu.grid.ChoicesVolume` from TSDF fusion: the run's choices (key ``tsdf_choices``;
    :func:`load_choices` reads them)."""

    CHOICES_KEY: ClassVar[str] = "tsdf_choices"


load_choices = TSDFVolume.load_choices


def confirmed_depths(depth_maps: list, options: TSDFOptions) -> tuple[list, dict, str | None]:
    """The maps with the confidence of every depth that fewer than ``options.min_agree`` other maps confirm set to
    0 (None: :data:`MIN_AGREE`, or all the other maps where there are fewer), so that it weighs nothing while the
    normals still see it; the choices (``min_agree``, ``tolerance`` and where it came from) and the line that says
    what was kept (None when nothing was tested: min_agree 0, no depth, or no plane step to take a tolerance from)."""
    from .stereo import choose_tolerance, confirmed_pixels

    n_maps = len(depth_maps)
    min_agree = min(MIN_AGREE, n_maps - 1) if options.min_agree is None else int(options.min_agree)
    if min_agree > n_maps - 1:
        raise InputError(
            f"min_agree={min_agree} asks more other maps to confirm a depth than {n_maps} depth maps have: pass "
            f"min_agree at most {n_maps - 1} (0: integrate every depth)"
        )
    before = sum(int(np.isfinite(m.depth).sum()) for m in depth_maps)
    has_planes = any(len(m.depths) > 1 for m in depth_maps)
    if min_agree == 0 or before == 0 or (options.tolerance is None and not has_planes):
        why = "asked" if min_agree == 0 else "no depth" if before == 0 else "no plane steps to take a tolerance from"
        return depth_maps, {"min_agree": 0, "tolerance": None, "tolerance_source": why}, None
    if options.tolerance is None:
        tolerance, evidence = choose_tolerance(depth_maps)
    else:
        tolerance, evidence = float(options.tolerance), "given"
    confirmed = confirmed_pixels(depth_maps, tolerance, min_agree)
    after = sum(int(kept.sum()) for kept in confirmed)
    if after == 0:
        raise InputError(
            f"no depth is confirmed by {min_agree} other maps (tolerance {tolerance:.4g}): check the depth range and "
            "the views, or pass min_agree=0"
        )
    kept = [
        replace(m, confidence=np.where(mask, np.asarray(m.confidence), 0).astype(np.float32))
        for m, mask in zip(depth_maps, confirmed, strict=True)
    ]
    fewer = f" (every other map: only {n_maps} maps)" if options.min_agree is None and n_maps - 1 < MIN_AGREE else ""
    line = (
        f"tsdf: {after} of {before} depths confirmed by {min_agree}+ other maps{fewer} within {tolerance:.4g} "
        f"(relative; {evidence}); the rest weigh nothing"
    )
    return kept, {"min_agree": min_agree, "tolerance": tolerance, "tolerance_source": evidence}, line


def pixel_weights(depth_map) -> np.ndarray:
    """(H, W) float32 evidence of each pixel of a :class:`ibmgpu.stereo.DepthMap`: its confidence times
    ``|cos|`` of the angle between its ray and the normal of the surface the map shows there (central differences
    of the back-projected pixels); 0 where the depth or a neighbour's is missing."""
    depth = np.asarray(depth_map.depth, np.float64)
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(depth_map.camera.K).T  # (H, W, 3), z = 1
    points = rays * depth[..., None]
    along_u = np.full_like(points, np.nan)
    along_v = np.full_like(points, np.nan)
    along_u[:, 1:-1] = points[:, 2:] - points[:, :-2]
    along_v[1:-1] = points[2:] - points[:-2]
    normals = np.cross(along_u, along_v)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.abs(np.sum(normals * rays, axis=-1)) / (
            np.linalg.norm(normals, axis=-1) * np.linalg.norm(rays, axis=-1)
        )
    confidence = np.nan_to_num(np.asarray(depth_map.confidence, np.float64), nan=0.0)
    return np.where(np.isfinite(cosine), np.clip(confidence, 0, 1) * cosine, 0.0).astype(np.float32)


def closed_by_hull(tsdf: np.ndarray, measured: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The distance (nx, ny, nz) float32 with every unmeasured voxel decided: outside the hull +1; inside it the side
    of the nearest measured voxel (-1 or +1; -1 when none was measured), so the hull's excess that views saw empty
    nearby stays empty (a -1 fill there left specks of solid around the temple) and its unseen interior solid.
    Measured voxels keep what the views measured, also outside the hull (its voxel-centre test can cut half a voxel
    into the object where a pixel spans more than a voxel)."""
    from scipy.ndimage import distance_transform_edt

    if not measured.any():
        return np.where(inside, -1.0, 1.0).astype(np.float32)
    nearest = distance_transform_edt(~measured, return_distances=False, return_indices=True)
    side = np.where(tsdf[tuple(nearest)] < 0, -1.0, 1.0)
    return np.where(measured, tsdf, np.where(inside, side, 1.0)).astype(np.float32)


def choose_truncation(depth_maps: Sequence, grid: VoxelGrid) -> tuple[float, str]:
    """The band's half-width (world units) from the voxel size and the sweeps' plane steps, and the evidence."""
    steps = [np.median(np.abs(np.diff(np.asarray(m.depths, np.float64)))) for m in depth_maps if len(m.depths) > 1]
    plane_step = float(np.median(steps)) if steps else 0.0
    by_voxels, by_planes = TRUNCATION_VOXELS * grid.voxel_size, TRUNCATION_PLANES * plane_step
    truncation = max(by_voxels, by_planes)
    return truncation, (
        f"the larger of {TRUNCATION_VOXELS:g} voxels ({by_voxels:.4g}) and {TRUNCATION_PLANES:g} of the sweeps' median "
        f"plane step {plane_step:.4g} ({by_planes:.4g})"
    )


def checked_inputs(depth_maps: Sequence, grid: VoxelGrid, hull, who: str) -> tuple[list, Volume | None]:
    """The depth maps as a list (at least one :class:`ibmgpu.stereo.DepthMap`, one image size) and the hull (a
    :class:`Volume` on ``grid``, or None), checked; InputError naming ``who`` otherwise."""
    from .stereo import DepthMap

    depth_maps = list(depth_maps)
    if not depth_maps:
        raise InputError(f"{who} needs at least one depth map")
    for index, depth_map in enumerate(depth_maps):
        if not isinstance(depth_map, DepthMap):
            raise InputError(f"depth_maps[{index}] must be an ibmgpu DepthMap, got {type(depth_map).__name__}")
    sizes = {np.shape(m.depth) for m in depth_maps}
    if len(sizes) != 1:
        raise InputError(f"the depth maps must share one image size, got {sorted(sizes)}")
    if hull is not None:
        hull = require_volume(hull, "hull")
        if hull.grid != grid:
            raise InputError("the hull must be on the fusion's grid")
    return depth_maps, hull


def fusion_choices(depth_maps: Sequence, grid: VoxelGrid, options: TSDFOptions, hull: bool) -> dict:
    """The run's choices (what a repeat needs): the truncation (world units, from ``options`` or
    :func:`choose_truncation`), the weight cap, the weight from which a voxel counts as measured (from ``options``
    or :data:`MIN_WEIGHT_SHARE` of the maps' median pixel weight), each with where it came from."""
    if options.truncation is None:
        truncation, truncation_source = choose_truncation(depth_maps, grid)
    else:
        truncation, truncation_source = float(options.truncation), "given"
    if options.min_weight is None:
        evidence = np.concatenate([w[w > 0] for w in (pixel_weights(m) for m in depth_maps)])  # 0: no depth
        min_weight = MIN_WEIGHT_SHARE * float(np.median(evidence)) if evidence.size else 1.0
        min_weight_source = f"{MIN_WEIGHT_SHARE:g} of the median pixel weight of {evidence.size} pixels"
    else:
        min_weight, min_weight_source = float(options.min_weight), "given"
    return {
        "truncation": truncation,
        "truncation_voxels": truncation / grid.voxel_size,
        "truncation_source": truncation_source,
        "max_weight": options.max_weight,
        "min_weight": min_weight,
        "min_weight_source": min_weight_source,
        "pixel_weight": "sweep confidence x |cos| of the angle between the ray and the depth map's normal",
        "hull": hull,
    }


def integrate_depth_maps(
    depth_maps: Sequence,
    grid: VoxelGrid,
    choices: dict,
    *,
    block: tuple[tuple[int, int, int], tuple[int, int, int]] | None = None,
    backend: str = "auto",
    device: str = "cpu",
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``tsdf_integrate`` kernel over the maps in order, launches of a few views: (tsdf, weight) float32 of the
    grid, or of ``block`` = (start, shape) voxels of it; tsdf +1 and weight 0 where no view measured. Voxel by
    voxel through the whole grid's projections: a block gets exactly what the whole grid has there."""
    height, width = np.shape(depth_maps[0].depth)
    per_launch = max(1, min(len(depth_maps), LAUNCH_BYTES // (8 * height * width)))
    integrate = backends.resolve("tsdf_integrate", backends.choose_backend(backend, device, "tsdf"), device)
    offset, shape = ((0, 0, 0), grid.shape) if block is None else block
    tsdf = np.ones(shape, np.float32)
    weight = np.zeros(shape, np.float32)
    Q = index_projections([m.camera for m in depth_maps], grid)
    for start in range(0, len(depth_maps), per_launch):
        chunk = slice(start, start + per_launch)
        depth = np.stack([np.asarray(m.depth, np.float32) for m in depth_maps[chunk]])
        weights = np.stack([pixel_weights(m) for m in depth_maps[chunk]])
        tsdf, weight = integrate(
            tsdf, weight, Q[chunk], depth, weights, choices["truncation"], choices["max_weight"], offset=offset
        )
        if progress is not None:
            progress(min(start + per_launch, len(depth_maps)), len(depth_maps))
    return np.asarray(tsdf, np.float32), np.asarray(weight, np.float32)


def decided(tsdf: np.ndarray, weight: np.ndarray, min_weight: float, inside: np.ndarray | None):
    """(tsdf, measured): every voxel under ``min_weight`` decided (:func:`closed_by_hull` with a hull's occupancy
    ``inside``, else +1: empty), and the measured mask. Not voxel by voxel with a hull (nearest measured voxel)."""
    measured = weight >= min_weight
    if inside is not None:
        return closed_by_hull(tsdf, measured, inside), measured
    return np.where(measured, tsdf, 1.0).astype(np.float32), measured


def fuse_tsdf(
    depth_maps: Sequence,
    grid: VoxelGrid,
    options: TSDFOptions | None = None,
    *,
    hull: Volume | None = None,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> TSDFResult:
    """Fuse depth maps into a truncated signed distance on ``grid``.

    Args:
        depth_maps: :class:`ibmgpu.stereo.DepthMap` of any views (e.g. :func:`ibmgpu.plane_sweep`'s, one per
            reference), integrated in order. grid: the volume (e.g. the box of the silhouettes' hull).
        options: :class:`TSDFOptions` (None: the defaults). hull: a visual hull on ``grid``: the voxels no view
            measured are solid inside it and empty outside (the mesh closes); None: the mesh covers the measured
            voxels only.
        progress: called with (views integrated, views) after each launch. log: receives the choices.

    Raises:
        InputError: no depth maps, a bad map or option, a hull on another grid, ``min_agree`` above the other maps'
            count, or no depth confirmed; MemoryBudgetError.
    """

    grid = require_grid(grid)
    options = TSDFOptions() if options is None else options
    if not isinstance(options, TSDFOptions):
        raise InputError(f"options must be an ibmgpu.TSDFOptions, got {type(options).__name__}")
    options.validate()
    check_callback(progress, "progress")
    check_callback(log, "log")
    depth_maps, hull = checked_inputs(depth_maps, grid, hull, "fuse_tsdf")
    height, width = np.shape(depth_maps[0].depth)
    per_launch = max(1, min(len(depth_maps), LAUNCH_BYTES // (8 * height * width)))
    check_allocation(  # the grids, every view's pixel weights, and one launch's depth and weight images
        grid.n_voxels * TSDF_BYTES_PER_VOXEL + 4 * (len(depth_maps) + 2 * per_launch) * height * width,
        f"TSDF fusion on a {'x'.join(map(str, grid.shape))} grid",
    )
    notes: list[str] = []
    started = time.perf_counter()
    depth_maps, confirmation_choices, confirmation = confirmed_depths(depth_maps, options)
    choices = fusion_choices(depth_maps, grid, options, hull is not None) | confirmation_choices
    notes.append(
        f"tsdf: truncation {choices['truncation']:.4g} ({choices['truncation_voxels']:.1f} voxels; "
        f"{choices['truncation_source']}); weights: confidence x |cos| of the viewing angle, cap "
        f"{options.max_weight:g}; measured from weight {choices['min_weight']:.3g} ({choices['min_weight_source']})"
    )
    notes.extend([confirmation] if confirmation else [])
    for line in notes:
        if log is not None:
            log(line)
    tsdf, weight = integrate_depth_maps(depth_maps, grid, choices, backend=backend, device=device, progress=progress)
    inside = None if hull is None else hull.occupancy
    tsdf, measured = decided(tsdf, weight, choices["min_weight"], inside)
    seconds = time.perf_counter() - started
    share = float(measured.mean())
    line = f"tsdf: {len(depth_maps)} depth maps integrated in {seconds:.2f} s; {share:.1%} of the voxels measured"
    notes.append(line)
    if log is not None:
        log(line)
    return TSDFResult(tsdf, weight, grid, measured, inside, choices, {"integration": seconds}, notes)
