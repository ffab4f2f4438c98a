"""The kernel contract: the operations' signatures and the enums, constants and layouts every backend and the host
share, in one place.

What each operation computes is stated in the NumPy reference's module docstring (``numpy/<family>.py``); this
module fixes the names and numbers all three backends and ``ibmgpu/`` read. It is plain Python, so that it imports
without Warp or Taichi (and without NumPy).

How the compiled backends take a value from here:

- Warp resolves a kernel's global names when it builds a module and hashes the value of every one it references
  (warp 1.19, ``codegen.get_references``; ``wp.constant(x)`` only checks the type and returns ``x``), so an imported
  int or float32 value is used as is. A value a kernel needs in float64 arithmetic is kept as a typed copy under the
  contract's name, ``NAME = wp.constant(wp.float64(contract.NAME))``.
- Taichi takes global Python numbers as compile-time constants typed like literals: a float becomes ``default_fp``
  (f32, KERNELS.md) even inside float64 arithmetic (seen with taichi 1.7.4: ``C * x`` with ``C = 1e-2`` and x f64
  gives 0.009999999776482582), so ``SWEEP_FLAT``, ``SINGULAR`` and ``AT_INFINITY`` act there as their nearest
  float32, exactly as the literals they replaced did; ``ti.f64(C)`` would be exact.

``tests/test_contract.py`` checks every backend's entry functions against :data:`OPERATIONS` and every constant a
backend keeps against this module.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# ---- operation signatures -------------------------------------------------------------------------------------


class Operation(NamedTuple):
    """One registered operation: the module that holds it in every backend (``kernels/<backend>/<module>.py``) and
    its parameters in order; every implementation then ends with the keyword-only :data:`DEVICE`."""

    module: str
    parameters: tuple[str, ...]  # positional (or keyword)
    keywords: tuple[str, ...] = ()  # keyword-only, before ``device``


DEVICE = "device"  # the last parameter of every implementation: "cpu", "cuda" or "cuda:N", bound by the registry

_HULL_OPTIONS = ("conservative", "carve_outside", "min_views")
_LAYER = ("views", "voxels", "active_views")

OPERATIONS: dict[str, Operation] = {
    "project_points": Operation("projection", ("P", "X")),
    "upload_hull_views": Operation("visual_hull", ("Q", "silhouettes", "counts")),
    "hull_dense": Operation("visual_hull", ("views", "shape"), (*_HULL_OPTIONS, "offset")),  # offset: a tile's corner
    "hull_voxels": Operation("visual_hull", ("views", "voxels", "active", "seen"), _HULL_OPTIONS),
    "classify_cells": Operation(
        "visual_hull", ("views", "cells", "cell_size", "active", "seen"), ("carve_outside", "min_views")
    ),
    "upload_photo_views": Operation("photo", ("Q", "images", "background")),
    "reset_occlusion": Operation("photo", ("views",)),
    "splat_layer": Operation("photo", _LAYER),
    "layer_consistency": Operation("photo", _LAYER),
    "layer_ncc": Operation("photo", _LAYER),
    "mark_occlusion": Operation("photo", _LAYER),
    "sweep_winner": Operation(
        "sweep",
        ("ref", "sources", "homographies", "cost", "window", "chunk", "keep_volume"),
        ("ref_mask", "source_sides", "windows"),
    ),
    "distance_pass": Operation("graphcut", ("f", "axis")),
    "photo_consistency": Operation(
        "graphcut",
        (
            "Q",
            "grey",
            "centres",
            "pixel_size",
            "distance",
            "voxels",
            "cos_max_angle",
            "cos_pair_angle",
            "min_spacing",
        ),
    ),
    "edge_weights": Operation("graphcut", ("rho", "offsets", "factors")),
    "score_hypotheses": Operation("geometry", ("models", "x1", "x2", "kind", "threshold")),
    "triangulate": Operation("geometry", ("P", "pixels", "visible", "method", "iterations")),
    "match_descriptors": Operation("matching", ("query", "train")),
    "reprojection_jacobians": Operation(
        "bundle", ("poses", "intrinsics", "points", "pose_index", "intrinsic_index", "point_index", "pixels")
    ),
    "levelset_step": Operation("levelset", ("phi", "rho", "density", "lower", "upper", "area_weight", "band", "dt")),
    "redistance_step": Operation("levelset", ("phi", "phi0", "dt")),
    "tsdf_integrate": Operation(
        "tsdf", ("tsdf", "weight", "Q", "depth", "pixel_weight", "truncation", "max_weight"), ("offset",)
    ),  # offset: a tile's corner in the grid that Q indexes
    "rasterize": Operation("raster", ("P", "vertices", "faces", "height", "width")),
    "texel_colours": Operation("texture", ("P", "images", "points", "views", "gains")),
    "decode_patterns": Operation("structured_light", ("images", "n_bits", "period", "phase_steps")),
    "zncc_pairs": Operation("propagation", ("image1", "image2", "pairs", "radius")),
}

# ---- visual_hull ----------------------------------------------------------------------------------------------

CARVED, INSIDE, AMBIGUOUS = 0, 1, 2  # classify_cells' status (uint8) of an octree cell
# one view's verdict on a point or a cube in the compiled kernels, bit flags (one device function serves the dense,
# list and octree kernels): it carves it, it is full (rectangle inside the image and all object), it cannot see
# any of it (neutral), it sees the point
CARVES, FULL, NEUTRAL, SEES = 1, 2, 4, 8
VIEWS_PER_WORD = 32  # octree state ``active`` (N, W) uint32: view v is bit v % 32 of word v // 32


def active_words(n_views: int) -> int:
    """W, the uint32 words of one row of ``active`` for ``n_views`` views."""
    return (n_views + VIEWS_PER_WORD - 1) // VIEWS_PER_WORD


# ---- photo ----------------------------------------------------------------------------------------------------

PHOTO_PATCH_RADIUS = 1  # layer_ncc's patches are (2 r + 1)^2 pixels (fixed: the compiled kernels keep one in registers)
PHOTO_PATCH_SIDE = 2 * PHOTO_PATCH_RADIUS + 1
PHOTO_PATCH_VALUES = PHOTO_PATCH_SIDE * PHOTO_PATCH_SIDE * 3  # RGB values of one patch
PHOTO_FLAT = 1.0e-6  # a zero-mean patch with a smaller norm (levels) is flat: layer_ncc skips that view
NO_OWNER = -1  # the owner buffer where no voxel of the layer owns the pixel

# ---- sweep ----------------------------------------------------------------------------------------------------

SSD, SAD, NCC = 0, 1, 2  # sweep_winner's ``cost``: per-pixel squared or absolute difference, or the window's NCC
COST_CODES = {"sssd": SSD, "ssad": SAD, "sncc": NCC}  # the host's names: the costs summed over the sources
TERMS = {SSD: 2, SAD: 2, NCC: 4}  # per-pixel terms of one source for each cost, validity last
SWEEP_FLAT = 1.0e-2  # reference windows with less variance (grey levels^2) carry no NCC evidence
WINDOW_METHODS = ("auto", "running", "direct")  # how the compiled backends form the window sums
# rows of sweep_winner's per-pixel reduction state (N_STATE, H, W) float32: the best cost, the costs of the planes
# before and after the best, the best cost left and right off the best's neighbourhood; then two running minima
BEST, LOWER, UPPER, LEFT, RIGHT, PREVIOUS, PREFIX = range(7)
N_STATE = 7


def uses_direct_windows(windows: str, device: str) -> bool:
    """Whether a compiled backend forms the window sums directly ("direct", or "auto" on CUDA) rather than with
    running sums ("running", or "auto" on the CPU); see ``numpy/sweep.py``."""
    if windows not in WINDOW_METHODS:
        raise ValueError(f"windows must be one of {', '.join(WINDOW_METHODS)}, got {windows!r}")
    return windows == "direct" or (windows == "auto" and str(device).startswith("cuda"))


def sweep_scratch_bytes(height: int, width: int, n_sources: int, cost: int, direct: bool) -> int:
    """Device scratch per plane of a chunk: the costs (direct window sums), or the terms' column and row sums too."""
    return height * width * 4 * (1 if direct else 1 + 2 * n_sources * TERMS[cost])


class SweepPlan(NamedTuple):
    """How a compiled backend runs one ``sweep_winner`` call: the sizes, the window's radius, the terms per source,
    the way it forms the window sums and the planes per chunk."""

    height: int
    width: int
    n_planes: int
    n_sources: int
    n_terms: int
    radius: int
    direct: bool
    chunk: int


def sweep_plan(ref, homographies, cost: int, window: int, chunk: int, windows: str, device: str) -> SweepPlan:
    """The :class:`SweepPlan` of ``sweep_winner``'s arguments: ``ref`` (H, W), ``homographies`` (D, S, 3, 3)."""
    n_planes, n_sources = homographies.shape[:2]
    return SweepPlan(
        *ref.shape,
        n_planes,
        n_sources,
        TERMS[cost],
        window // 2,
        uses_direct_windows(windows, device),
        max(1, min(int(chunk), n_planes)),
    )


def reference_images(ref, ref_mask=None) -> np.ndarray:
    """(3, H, W) float32 ``[m x, m x^2, m]`` of the reference ``ref`` (H, W) and its mask (None: m = 1): their
    window sums are the reference's ``[sum m x, sum m x^2, sum m]`` every backend's costs read."""
    ref = np.asarray(ref, np.float32)
    weight = np.ones_like(ref) if ref_mask is None else (np.asarray(ref_mask) > 0).astype(np.float32)
    return np.stack([weight * ref, weight * ref * ref, weight])


def checked_sides(source_sides, n_sources: int) -> np.ndarray:
    """``sweep_winner``'s ``source_sides`` as (S,) int32 of 0 / 1 (None: every source on side 0, the plain mean)."""
    if source_sides is None:
        return np.zeros(n_sources, np.int32)
    sides = np.asarray(source_sides).astype(np.int32).reshape(-1)
    if sides.shape != (n_sources,) or not np.all((sides == 0) | (sides == 1)):
        raise ValueError(f"source_sides must be {n_sources} values of 0 or 1, got {source_sides!r}")
    return sides


# ---- graphcut -------------------------------------------------------------------------------------------------

GRAPHCUT_PATCH_RADIUS = 2  # photo_consistency's patches are (2 R + 1)^2 samples (fixed: kept in registers)
GRAPHCUT_PATCH_SIDE = 2 * GRAPHCUT_PATCH_RADIUS + 1
GRAPHCUT_PATCH_SAMPLES = GRAPHCUT_PATCH_SIDE * GRAPHCUT_PATCH_SIDE
GRAPHCUT_FLAT = 1.0e-3  # a patch whose zero-mean samples have a smaller norm (grey levels) carries no correlation
FAR_DISTANCE = 1.0e30  # the compiled distance passes: a squared distance this large (+inf too) is "nothing there"


def neighbour_slices(shape, offset) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Slices (here, there) of an array of ``shape`` pairing each voxel p with p + ``offset``, both on the grid
    (the neighbours of ``edge_weights``)."""
    here = tuple(slice(max(0, -o), n - max(0, o)) for n, o in zip(shape, offset, strict=True))
    there = tuple(slice(max(0, o), n - max(0, -o)) for n, o in zip(shape, offset, strict=True))
    return here, there


# ---- geometry -------------------------------------------------------------------------------------------------

FUNDAMENTAL, HOMOGRAPHY = 0, 1  # score_hypotheses' ``kind``
MODEL_KINDS = {"fundamental": FUNDAMENTAL, "homography": HOMOGRAPHY}
LINEAR, MIDPOINT, NONLINEAR = 0, 1, 2  # triangulate's ``method``
TRIANGULATION_METHODS = {"linear": LINEAR, "midpoint": MIDPOINT, "nonlinear": NONLINEAR}
SINGULAR = 1.0e-12  # a 3 x 3 normal matrix is singular when |det| <= SINGULAR * |trace|^3
AT_INFINITY = 1.0e-12  # a homography maps x1 to infinity when |(H x1)_3| <= AT_INFINITY
SCORE_BLOCK = 256  # correspondences per thread of the compiled score kernels (partial sums added by atomics)


# ---- matching -------------------------------------------------------------------------------------------------

NO_MATCH = -1  # match_descriptors' index where a query has no (second) nearest train descriptor (M < 2)
# on CUDA the compiled matchers split the train rows into slices, one thread per (query, slice), until the threads
# number this many (an H100 keeps 132 x 2048 = 270k resident; 8k queries alone filled 3 % of it), each slice at
# least MATCH_MIN_SLICE rows; a second pass merges each query's slices in order (ties keep the lower index)
MATCH_THREADS = 1 << 18
MATCH_MIN_SLICE = 256


def train_slice_rows(n_queries: int, n_train: int) -> int:
    """Train rows per slice of a CUDA match call (see ``MATCH_THREADS``); ``n_train`` when one slice suffices."""
    slices = max(1, min(-(-MATCH_THREADS // max(n_queries, 1)), n_train // MATCH_MIN_SLICE))
    return -(-n_train // slices)


# ---- bundle ---------------------------------------------------------------------------------------------------

POSE_PARAMETERS = 6  # reprojection_jacobians' pose row: axis-angle rotation (3), translation (3)
INTRINSIC_PARAMETERS = 5  # an intrinsics row: f, cx, cy, k1, k2 (COLMAP RADIAL in ibmgpu's pixel convention)
POINT_PARAMETERS = 3

# ---- levelset -------------------------------------------------------------------------------------------------

LEVELSET_FLAT = 1.0e-6  # a squared gradient (voxel units) at or below this has no normal: no curvature term there

# ---- tsdf -----------------------------------------------------------------------------------------------------

TSDF_FAR = 1.0  # tsdf_integrate's clamp of the signed distance (truncation units): its value a truncation in front
# voxels further than this in front of a depth (truncation units) are left alone, as a voxel-hashing volume (Open3D's
# VoxelBlockGrid) stores only blocks near surfaces: free space to the camera voted +1 in the dense volume, so one
# depth too deep (a sweep's window on a steep rim) carved the object's inside, where no right depth ever writes
# (it lies beyond their truncation behind the surface); the hull's closing decides the voxels left alone
TSDF_FRONT = 1.0

# ---- raster ---------------------------------------------------------------------------------------------------

RASTER_SUBPIXEL = 256  # rasterize snaps projected vertices to 1/256 pixel (fixed point) before its exact edge tests
RASTER_GUARD = 2**20  # a triangle with a vertex projected beyond this many pixels from (0, 0) in u or v is skipped
# (the snapped coordinates stay within 2^28, so an edge function, a difference of two products, fits in int64)
RASTER_NEAR = 1.0e-6  # a triangle with a vertex at this depth (world units along the camera's axis) or less is skipped
NO_FACE = -1  # rasterize's face index where no triangle covers the pixel (its depth there is +inf)
RASTER_UNSET = 2**31 - 1  # the compiled backends' face buffer before the atomic minimum (then set to NO_FACE)

# ---- texture --------------------------------------------------------------------------------------------------

TEXTURE_GAIN, TEXTURE_OFFSET = 0, 1  # texel_colours' gains (V, 3, 2): colour = gain * sample + offset per channel

# ---- propagation ----------------------------------------------------------------------------------------------

ZNCC_FLAT = 1.0e-8  # a patch whose variance (levels^2, levels in [0, 1]) is below this is flat: no ZNCC
NO_ZNCC = -1.0  # zncc_pairs' score of a pair with a flat patch or a window outside either image
