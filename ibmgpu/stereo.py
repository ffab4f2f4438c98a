"""Plane-sweep multi-baseline stereo (Collins 1996; Okutomi & Kanade 1993).

For a reference view, planes fronto-parallel to it are swept through the scene, uniformly in inverse depth. At each
plane every other view is warped onto the reference through the plane's homography, matched over w x w windows
(SSD, SAD or zero-mean NCC, with box sums so the cost per pixel does not depend on w) and the costs are averaged
over views (SSSD, SSAD, SNCC). Depth is the winner-take-all plane, refined by a parabola through its neighbours;
confidence compares the best cost with the best one off its neighbourhood. Kernel contract:
:mod:`ibmgpu.kernels.numpy.sweep`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import backends
from .camera import Camera
from .errors import InputError
from .kernels.contract import (
    BEST,
    COST_CODES,
    LEFT,
    LOWER,
    RIGHT,
    UPPER,
    WINDOW_METHODS,
    sweep_scratch_bytes,
    uses_direct_windows,
)
from .kernels.numpy import sweep as _sweep
from .memory import check_allocation, memory_budget
from .views import (
    as_array,
    box_corners,
    check_callback,
    check_cameras,
    check_choice,
    check_flag,
    check_number,
    check_numbers,
    check_per_view,
    grey_image,
    make_options,
)

Cost = Literal["sssd", "ssad", "sncc"]
# scratch for the planes processed together (measured on an H100, running window sums, 256 planes: 256 MB = 6 planes
# per chunk 0.143 s with Warp, 4 GB = 100 planes 0.212 s; the CPU is no faster with more)
SWEEP_SCRATCH_BYTES = 256 << 20
SGM_VOLUMES = 6  # cost volumes alive at once in a sweep with semi-global aggregation (plane_sweep's estimate)
MAX_SMOOTHNESS = 1.0e6  # p1, p2 bound: float32 holds them, and their sums along a path, with margin
NCC_MIN_WINDOW = 3  # a correlation over one pixel is undefined (zero variance): every cost would be NaN
# far / near above this (1e6: a 1 mm near plane with a 1 km far one) bounds no scene: a slip or a degenerate box;
# and near planes next to a camera centre make the corner homographies singular
MAX_DEPTH_RATIO = 1e6


@dataclass
class DepthMap:
    """A reference view's depth.

    Attributes:
        depth: (H, W) float32 depth along the reference camera's axis, NaN where nothing matched.
        cost: (H, W) float32 best aggregated cost (+inf where nothing matched).
        confidence: (H, W) float32 in [0, 1]: 1 - best / second best (off the best plane's neighbours).
        depths: (D,) float64 plane depths swept. volume: (D, H, W) float32 costs when kept, else None.
        ref: index of the reference view; camera: its camera.
    """

    depth: np.ndarray
    cost: np.ndarray
    confidence: np.ndarray
    depths: np.ndarray
    ref: int
    camera: Camera
    volume: np.ndarray | None = None

    def points(self, image: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """World points (N, 3) of the valid pixels, and their colours (N, 3) uint8 from ``image`` when given."""
        v, u = np.nonzero(np.isfinite(self.depth))
        X = self.camera.backproject(np.stack([u, v], axis=1).astype(np.float64), self.depth[v, u].astype(np.float64))
        return X, (None if image is None else np.asarray(image)[v, u])


def check_depth_range(near: float, far: float) -> None:
    """Raise InputError unless ``0 < near < far`` are finite and ``far / near <= MAX_DEPTH_RATIO``."""
    if not (np.isfinite(near) and np.isfinite(far)) or near <= 0 or far <= near:
        raise InputError(f"the depth range must satisfy 0 < near < far (finite), got near={near:g}, far={far:g}")
    if far / near > MAX_DEPTH_RATIO:
        raise InputError(
            f"the depth range {near:g} - {far:g} spans a ratio far / near of {far / near:.3g}, over "
            f"{MAX_DEPTH_RATIO:g}: the planes cannot sample it; bound the scene's depths (--depth-range or --bbox)"
        )


def plane_depths(near: float, far: float, n_planes: int) -> np.ndarray:
    """(D,) depths from near to far, uniform in inverse depth (see :func:`check_depth_range`)."""
    check_depth_range(near, far)
    check_number(n_planes, "the number of planes", at_least=2, whole=True)
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, n_planes)


def plane_homographies(reference: Camera, sources: Sequence[Camera], depths: np.ndarray) -> np.ndarray:
    """(D, S, 3, 3) maps from reference pixels to source pixels through each plane at ``depths`` in front of the
    reference (fronto-parallel to it): the four image corners back-projected onto the plane and projected into
    each source, the 4-point homography solved exactly (``H[2, 2] = 1``), batched over planes and sources."""
    width, height = reference.image_size
    corners = np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])
    depths = np.asarray(depths, np.float64)
    X = reference.backproject(np.tile(corners, (len(depths), 1)), np.repeat(depths, 4))  # (D * 4, 3)
    targets = np.stack([source.project(X)[0].reshape(len(depths), 4, 2) for source in sources], axis=1)
    u, v = corners[:, 0], corners[:, 1]
    x, y = targets[..., 0], targets[..., 1]  # (D, S, 4)
    zero, one = np.zeros_like(x), np.ones_like(x)
    U, V = np.broadcast_to(u, x.shape), np.broadcast_to(v, x.shape)
    rows_x = np.stack([U, V, one, zero, zero, zero, -U * x, -V * x], axis=-1)  # (D, S, 4, 8)
    rows_y = np.stack([zero, zero, zero, U, V, one, -U * y, -V * y], axis=-1)
    A = np.concatenate([rows_x, rows_y], axis=-2)  # (D, S, 8, 8)
    b = np.concatenate([x, y], axis=-1)[..., None]
    try:
        with np.errstate(invalid="ignore", over="ignore"):
            h = np.linalg.solve(A, b)[..., 0]
    except np.linalg.LinAlgError:
        h = np.full((*b.shape[:-2], 8), np.nan)
    if not np.all(np.isfinite(h)):
        raise InputError(
            f"the plane homographies of depths {depths.min():g} - {depths.max():g} are singular: the reference "
            "image's corners do not map to four distinct points of a source there (a depth next to a camera centre, "
            "a plane through a source camera, or an image of one pixel); check the depth range and the cameras"
        )
    return np.concatenate([h, np.ones((*h.shape[:-1], 1))], axis=-1).reshape(*h.shape[:-1], 3, 3)


def plane_homography(reference: Camera, source: Camera, depth: float) -> np.ndarray:
    """(3, 3) map from reference pixels to source pixels through the plane at ``depth`` (see
    :func:`plane_homographies`)."""
    return plane_homographies(reference, [source], np.array([depth]))[0, 0]


def winner_depth(state: np.ndarray, index: np.ndarray, depths: np.ndarray) -> tuple[np.ndarray, ...]:
    """Depth, best cost and confidence (H, W) float32 from a winner-take-all reduction over ``depths``.

    ``state`` (7, H, W) and ``index`` (H, W) as returned by the ``sweep_winner`` kernels. The winner's depth is
    refined by the parabola through its neighbours' costs (in plane units, at most half a plane, mapped to inverse
    depth by the step to the neighbour it moves toward); confidence is
    ``1 - best / second`` with the second best taken off the winner's neighbourhood; NaN depth where no plane
    matched.
    """
    n_planes = len(depths)
    best, lower, upper = state[BEST], state[LOWER], state[UPPER]
    second = np.minimum(state[LEFT], state[RIGHT])
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        curvature = lower - 2 * best + upper  # not finite unless all three costs are
        interior = (index > 0) & (index < n_planes - 1) & np.isfinite(curvature) & (curvature > 0)
        offset = np.clip(np.where(interior, 0.5 * (lower - upper) / curvature, 0.0), -0.5, 0.5)
        confidence = np.where(np.isfinite(second) & (second > 0), 1 - best / second, 0.0)
    inverse = 1.0 / depths
    # the step in inverse depth toward the neighbour the offset points at (planes need not be evenly spaced)
    toward = np.clip(index + np.where(offset > 0, 1, -1), 0, n_planes - 1)
    depth = 1.0 / (inverse[index] + np.abs(offset) * (inverse[toward] - inverse[index]))
    valid = np.isfinite(best)
    return (
        np.where(valid, depth, np.nan).astype(np.float32),
        best.astype(np.float32),
        np.clip(np.where(valid, confidence, 0.0), 0, 1).astype(np.float32),
    )


def refine_winner(volume: np.ndarray, depths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`winner_depth` of a whole (D, H, W) cost volume (the reference reduction, plane by plane)."""
    state, index = _sweep.new_winner_state(*volume.shape[1:])
    for plane, costs in enumerate(volume):
        _sweep.winner_update(state, index, costs, plane)
    return winner_depth(state, index, depths)


SGM_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1))  # (dy, dx)


def semi_global_aggregation(volume: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """Hirschmüller's semi-global aggregation of a (D, H, W) cost volume along 8 image directions.

    Along each direction r, ``L(p, d) = C(p, d) + min(L(p - r, d), L(p - r, d +- 1) + p1, min_k L(p - r, k) + p2)
    - min_k L(p - r, k)``, starting afresh (``L = C``) where the path enters the image; the result is the sum
    over directions, (D, H, W) float32. Planes are the smoothness axis: ``p1`` penalises a one-plane step between
    neighbouring pixels, ``p2`` any larger jump (in cost units: 1 - NCC for SNCC). +inf costs (nothing matched)
    count as the volume's largest finite cost. The winner of the aggregated volume (:func:`refine_winner`) is the
    smooth depth map that fills untextured regions from their borders.
    """
    if not (0 <= p1 <= p2 <= MAX_SMOOTHNESS):
        raise InputError(f"SGM needs 0 <= p1 <= p2 <= {MAX_SMOOTHNESS:g}, got p1={p1}, p2={p2}")
    C = np.asarray(volume, np.float32)
    finite = np.isfinite(C)
    C = np.where(finite, C, C[finite].max() if finite.any() else 0.0).astype(np.float32)
    total = np.zeros_like(C)
    for dy, dx in SGM_DIRECTIONS:
        total += _aggregate_path(C, dy, dx, np.float32(p1), np.float32(p2))
    return total


def _aggregate_path(C: np.ndarray, dy: int, dx: int, p1, p2) -> np.ndarray:
    """One SGM direction: slices along the scan (rows when dy != 0, else columns), the previous one shifted by the
    other component of the step."""
    D, H, W = C.shape
    L = np.empty_like(C)
    along_rows = dy != 0
    steps = range(H) if dy > 0 else range(H - 1, -1, -1) if dy < 0 else range(W) if dx > 0 else range(W - 1, -1, -1)
    shift = dx if along_rows else 0
    previous = None
    for index in steps:
        cost = C[:, index, :] if along_rows else C[:, :, index]
        if previous is None:
            current = cost.copy()
        else:
            before = np.full_like(previous, np.inf)  # L(p - r) for each pixel of this slice
            if shift > 0:
                before[:, shift:] = previous[:, :-shift]
            elif shift < 0:
                before[:, :shift] = previous[:, -shift:]
            else:
                before = previous
            entering = ~np.isfinite(before[0])  # the path starts here
            lowest = before.min(axis=0)
            best = before.copy()  # stay on the plane, step to a neighbouring one (+ p1), or jump (+ p2)
            best[:-1] = np.minimum(best[:-1], before[1:] + p1)
            best[1:] = np.minimum(best[1:], before[:-1] + p1)
            best = np.minimum(best, lowest + p2)
            with np.errstate(invalid="ignore"):
                current = np.where(entering, cost, cost + best - lowest)
        if along_rows:
            L[:, index, :] = current
        else:
            L[:, :, index] = current
        previous = current
    return L


@dataclass(frozen=True)
class PlaneSweepOptions:
    """How a plane sweep matches views.

    Attributes:
        n_planes: planes between near and far, uniform in inverse depth (when no explicit depths are given).
        cost: "sssd", "ssad" or "sncc" (sum of 1 - NCC), averaged over the views that see a pixel's window (see
            ``occlusion``).
        window: odd window side w, pixels (at most the reference image's smaller side). Default 9: on the
            untextured Middlebury dino 5 leaves speckle over most of the object, 9 a coherent map.
        smoothness: (p1, p2) in cost units to take the winner of the semi-global aggregation of the volume
            (:func:`semi_global_aggregation`; e.g. (0.2, 2.0) for sncc) instead of the raw costs, or None.
        windows: how Warp and Taichi form the window sums: "running" (cost independent of w), "direct" (w^2
            samples per pixel and source, every (plane, pixel) independent) or "auto" (direct on CUDA); the same
            costs either way (``ibmgpu.kernels.numpy.sweep``).
        keep_volume: return the (D, H, W) cost volume too (otherwise planes are reduced as they are computed:
            memory is a few (H, W) images whatever the number of planes).
        occlusion: "sides" (default): the sources split by the side of the reference they lie on (left or right
            of its optical axis) and a pixel's cost is the lower of the two sides' means (Kang, Szeliski & Chai
            2001): near an occluding contour one side sees what the reference sees and the other does not, and
            its mean no longer pulls the depth away (on a sphere of 128x96 views with its two ring neighbours as
            sources, the median depth error fell from 2.5 to 0.7 voxels too far, the 90th percentile of |error|
            from 11.3 to 6.5); "mean": the mean over every source that sees the window.
    """

    n_planes: int = 128
    cost: Cost = "sncc"
    window: int = 9
    smoothness: tuple[float, float] | None = None
    windows: str = "auto"
    keep_volume: bool = False
    occlusion: Literal["sides", "mean"] = "sides"

    def validate(self) -> None:
        check_number(self.n_planes, "n_planes", at_least=2, whole=True)
        check_choice(self.cost, "cost", tuple(COST_CODES))
        window = self.window
        if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
            raise InputError(f"window must be an odd positive integer, got {window!r}")
        if self.cost == "sncc" and window < NCC_MIN_WINDOW:
            raise InputError(
                f"window {window} is too small for cost sncc: a correlation over one pixel is undefined; "
                f"use a window of at least {NCC_MIN_WINDOW}"
            )
        check_choice(self.windows, "windows", WINDOW_METHODS)
        if self.smoothness is not None:
            meaning = f"None or (p1, p2), 0 <= p1 <= p2 <= {MAX_SMOOTHNESS:g} in cost units"
            p1, p2 = check_numbers(self.smoothness, "smoothness", 2, meaning)
            if not 0 <= p1 <= p2 <= MAX_SMOOTHNESS:
                raise InputError(f"smoothness must be {meaning}, got {self.smoothness!r}")
        check_flag(self.keep_volume, "keep_volume")
        check_choice(self.occlusion, "occlusion", OCCLUSION_RULES)


OCCLUSION_RULES = ("sides", "mean")


def source_sides(reference: Camera, sources: Sequence[Camera]) -> np.ndarray:
    """(S,) int32: 1 for a source whose centre lies right of the reference's optical axis (positive x in the
    reference's camera frame), else 0. The split is the one a ring or a row of views makes (neighbours left and
    right); sources all above or below the reference, or all on one side, fall on one or two sides by that sign
    alone, and with every source on one side the cost is their plain mean."""
    centres = np.stack([camera.center for camera in sources])
    return (((centres @ reference.R.T) + reference.t)[:, 0] > 0).astype(np.int32)


@dataclass(frozen=True)
class FusionOptions:
    """When a depth-map point survives fusion (:func:`fuse_depth_maps`).

    Attributes:
        min_agree: other depth maps that must see the point at the depth they measured.
        tolerance: relative depth agreement (0.002 = 0.2 % of the depth). Default None: the depth maps' own depth
            resolution (:func:`choose_tolerance`).
        min_confidence: drop depths of lower confidence (0..1) before fusing. Default None: from the maps'
            confidences (:func:`choose_min_confidence`).
        merge_spacing: the side (world units) of the cells in which the kept points are merged into one (their
            mean position, colour and normal): the maps of neighbouring views measure the same surface again and
            again. Default None: the larger of the kept points' median pixel footprint (depth / focal length) and
            the median depth difference between agreeing maps (no finer than a pixel, and points that close are
            one surface point measured twice); 0: every point kept.
    """

    min_agree: int = 2
    tolerance: float | None = None
    min_confidence: float | None = None
    merge_spacing: float | None = None

    def validate(self, n_maps: int) -> None:
        """Raise InputError for a bad field, or for too few depth maps (``n_maps``) for ``min_agree``."""
        if n_maps < 2:
            raise InputError(f"fusion needs the depth maps of at least 2 reference views, got {n_maps}")
        min_agree = check_number(self.min_agree, "min_agree", at_least=1, whole=True)
        if min_agree > n_maps - 1:
            default = " (the default)" if min_agree == FusionOptions.min_agree else ""
            raise InputError(
                f"min_agree={min_agree}{default} asks more other maps to agree than {n_maps} depth maps have "
                f"(each has {n_maps - 1} other{'s' if n_maps > 2 else ''}): pass min_agree at most {n_maps - 1} "
                f"or fuse more views"
            )
        if self.tolerance is not None:
            check_number(self.tolerance, "tolerance (a relative depth)", above=0, below=1)
        if self.min_confidence is not None:
            check_number(self.min_confidence, "min_confidence", at_least=0, at_most=1)
        if self.merge_spacing is not None:
            check_number(self.merge_spacing, "merge_spacing (world units; 0: no merging)", at_least=0)


MIN_CONFIDENCE_SAMPLES = 100  # confidences the min_confidence rule needs (fewer: no confidence filter)


def choose_tolerance(depth_maps: Sequence[DepthMap]) -> tuple[float, str]:
    """The relative depth agreement fusion asks for, from the depth maps' own depth resolution, and the evidence.

    A map's depth at a pixel is known to about one plane spacing (the sweep's planes; the sub-plane parabola
    refines it, but only as well as the costs allow), and the agreement test reads another map's depth at the
    *nearest* pixel to where the point projects, which can be half a pixel off: on a surface slanted to that view
    the depth there differs by half the map's depth change per pixel. The tolerance is the sum of the two, as
    relative depths, each the median over every valid pixel of every map: the plane spacing at the pixel's depth
    ``|d(1/z)| z`` and half the depth gradient ``|grad z| / 2z``. It needs no scene scale: on the Middlebury dino
    ring (640x480, 128 planes over the silhouettes' box) it gives 0.0019, where the hand-tuned default was 0.002;
    on 128x96 synthetic renders it gives 0.007-0.009, where 0.002 is finer than one plane step (0.003-0.006)
    and kept almost no point (issue 15).
    """
    spacing, footprint = [], []
    for depth_map in depth_maps:
        depth = np.asarray(depth_map.depth, np.float64)
        valid = np.isfinite(depth)
        z = depth[valid]
        inverse = 1.0 / np.sort(np.asarray(depth_map.depths, np.float64))[::-1]  # increasing
        if len(z) == 0 or len(inverse) < 2:
            continue
        steps = np.diff(inverse)
        middles = (inverse[:-1] + inverse[1:]) / 2
        spacing.append(np.interp(1.0 / z, middles, steps) * z)
        with np.errstate(invalid="ignore"):
            rows, cols = (
                np.gradient(depth, axis=axis) if depth.shape[axis] > 1 else np.zeros_like(depth) for axis in (0, 1)
            )
            slope = np.hypot(rows, cols)[valid] / (2 * z)
        footprint.append(slope[np.isfinite(slope)])
    plane = float(np.median(np.concatenate(spacing)))
    pixel = float(np.median(np.concatenate(footprint))) if sum(map(len, footprint)) else 0.0
    tolerance = float(np.clip(plane + pixel, 1e-6, 0.5))
    return tolerance, (
        f"the depth maps' resolution: median plane spacing {plane:.4f} + half a pixel's depth change {pixel:.4f} "
        f"(relative depths over {sum(map(len, spacing))} pixels of {len(depth_maps)} maps)"
    )


def choose_min_confidence(depth_maps: Sequence[DepthMap]) -> tuple[float, str]:
    """The confidence below which a depth is dropped before fusion, from the maps' confidences, and the evidence.

    Confidence (``1 - best / second``) is a mixture: ambiguous matches (flat cost curves: untextured or repeated
    texture, windows across an occluding contour) near 0, distinct ones higher. Otsu's split
    (:func:`ibmgpu.photo.otsu_split`) separates the two classes of every valid pixel's confidence; the bound is
    the *lower* edge of the ambiguous class, its mean less one standard deviation (at least 0), so only its
    flattest matches go. The filter is lenient because fusion tests every depth again: a wrong depth rarely
    agrees with two other maps, while a right depth dropped here is lost. On the synthetic scenes of issue 15
    the confidence of a right depth (within 1 %) was no higher than that of a wrong one, and the old fixed 0.2
    dropped 98-100 % of the depths. With fewer than :data:`MIN_CONFIDENCE_SAMPLES` valid pixels, or a single
    confidence value, nothing is dropped (0).
    """
    values = np.concatenate([np.asarray(m.confidence)[np.isfinite(m.depth)] for m in depth_maps]).astype(np.float64)
    values = values[np.isfinite(values)]
    if len(values) < MIN_CONFIDENCE_SAMPLES or np.ptp(values) == 0:
        return 0.0, f"none: {len(values)} confidences, the rule needs {MIN_CONFIDENCE_SAMPLES} that differ"
    from .photo import otsu_split

    split = otsu_split(values)
    low = values[values < split]
    if len(low) == 0:
        return 0.0, f"none: no confidence below the Otsu split {split:.3f} of {len(values)} confidences"
    bound = float(np.clip(low.mean() - low.std(), 0.0, split))
    dropped = float(np.mean(values < bound))
    return bound, (
        f"the confidences of {len(values)} depths: Otsu split {split:.3f}, the ambiguous class ({len(low)} depths, "
        f"{len(low) / len(values):.0%}) mean {low.mean():.3f} - sd {low.std():.3f}; drops {dropped:.0%}"
    )


class FusedPoints(tuple):
    """What :func:`fuse_depth_maps` returns: the 3-tuple ``(points, colours, reprojection)``, plus ``normals``
    ((N, 3) float64 unit normals from the depth maps, turned towards the cameras that saw the points; NaN where no
    map gave one), ``choices`` (dict: ``tolerance``, ``min_confidence``, ``min_agree``, ``merge_spacing`` used, and
    ``chosen``: which came from the data) and ``notes`` (one line per automatic choice with its evidence, and the
    merge's counts), so a run can be repeated with explicit options."""

    normals: np.ndarray
    choices: dict
    notes: list[str]

    def __new__(cls, points, colours, reprojection, choices: dict, notes: list[str], normals=None):
        fused = super().__new__(cls, (points, colours, reprojection))
        fused.choices, fused.notes = choices, notes
        fused.normals = np.full(np.shape(points), np.nan) if normals is None else normals
        return fused


def grouped_median(group: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups, C) uint8 per-channel medians (the mean of the two middle values for an even count, rounded) of the
    rows of ``values`` (R, C) uint8 that ``group`` (R,) assigns to each group; every group needs a row. Memory: the
    rows, not groups x views."""
    counts = np.bincount(group, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    low, high = starts + (counts - 1) // 2, starts + counts // 2
    medians = np.empty((n_groups, values.shape[1]), np.uint8)
    for channel in range(values.shape[1]):
        ordered = values[np.lexsort((values[:, channel], group)), channel].astype(np.float64)
        medians[:, channel] = np.rint((ordered[low] + ordered[high]) / 2)
    return medians


def merge_points(
    points: np.ndarray, colours: np.ndarray, normals: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3) merged per cell of a grid of side ``spacing`` (world units, > 0): each occupied cell gives
    the mean of its points, of their colours (N, 3) uint8 (rounded) and of their finite normals (N, 3), normalised
    (NaN where none of its points has one). Cells in the order of their first point."""
    low = points.min(axis=0)
    keys = np.floor((points - low) / spacing).astype(np.int64)
    _, first, cell = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    cell = cell.ravel()
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))  # cells numbered by their first point
    cell = rank[cell]
    count = np.bincount(cell, minlength=len(first)).astype(np.float64)[:, None]

    def total(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(cell, values[:, k], minlength=len(first)) for k in range(3)], axis=1)

    merged = total(points) / count
    colour = np.clip(np.rint(total(colours.astype(np.float64)) / count), 0, 255).astype(np.uint8)
    has = np.isfinite(normals).all(axis=1)
    summed = total(np.where(has[:, None], normals, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = summed / np.linalg.norm(summed, axis=1, keepdims=True)
    normal[~np.isfinite(normal).all(axis=1)] = np.nan
    return merged, colour, normal


SMOOTH_JUMPS = 2.0  # a depth map's normal: central differences unless one neighbour's jump exceeds the other's x this
PLANES_PER_PIXEL = 16  # planes 1/16 px apart along the epipolar lines: finer than any window match can resolve


def epipolar_travel(reference: Camera, sources: Sequence[Camera], near: float, far: float) -> float:
    """Largest distance (pixels) a reference pixel's match moves in any source as its depth goes from near to far
    (over the reference image's corners and centre): the disparity range the planes sample."""
    width, height = reference.image_size
    pixels = np.array(
        [[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1], [(width - 1) / 2, (height - 1) / 2]]
    )
    ends = [reference.backproject(pixels, np.full(len(pixels), depth)) for depth in (near, far)]
    travel = 0.0
    for source in sources:
        (a, za), (b, zb) = source.project(ends[0]), source.project(ends[1])
        seen = (za > 0) & (zb > 0)
        if seen.any():
            travel = max(travel, float(np.max(np.linalg.norm(a[seen] - b[seen], axis=1))))
    return travel


def plane_sweep(
    cameras: Sequence[Camera],
    images,
    *,
    ref: int,
    depths: np.ndarray | None = None,
    depth_range: tuple[float, float] | None = None,
    sources: Sequence[int] | None = None,
    masks=None,
    backend: str = "auto",
    device: str = "cpu",
    **options,
) -> DepthMap:
    """Depth of view ``ref`` by a fronto-parallel plane sweep over the other views.

    Args:
        cameras, images: V views, 8-bit: (H, W, 3) uint8 RGB or (H, W) uint8 grey (sources may differ in size from
            the reference). 16-bit and float images are refused, as by every other pass (their scale would change
            the costs silently): convert them to 8 bits first. The reference's size is its image's; a camera with
            an image size must agree with its image.
        ref: the reference view. sources: the views matched against it (default: all others; the reference is
            never its own source).
        depths: (D,) plane depths; or ``depth_range=(near, far)`` with ``n_planes`` uniform in inverse depth (not
            both; ``0 < near < far``, ``far / near`` at most :data:`MAX_DEPTH_RATIO`).
            More planes than ``PLANES_PER_PIXEL`` per pixel of :func:`epipolar_travel` are refused (they cost time
            and add nothing).
        masks: optional, one per view (non-zero = object); pixels outside the reference's mask are NaN, and a
            window is the reference's masked pixels only (the background beside the outline would otherwise pull
            the depth of pixels near it towards the depth at which the outlines align: on a sphere of 128x96 views,
            a median 4.6 voxels too far, 2.5 with masked windows).
        options: fields of :class:`PlaneSweepOptions` (``n_planes``, ``cost``, ``window``, ``smoothness``,
            ``windows``, ``keep_volume``, ``occlusion``).

    Raises:
        InputError: a bad index, depth range, window, cost, plane count, mask or image; a sweep in which no pixel
        (inside the reference's mask) matched at any plane. MemoryBudgetError: the volume does not fit.
    """
    options = make_options(PlaneSweepOptions, options, "plane_sweep")
    options.validate()
    cameras = check_cameras(cameras, "the plane sweep", sized=False)
    n_views = len(cameras)
    check_per_view(images, "images", n_views)
    if isinstance(ref, bool) or not isinstance(ref, int | np.integer) or not 0 <= ref < n_views:
        raise InputError(f"ref must be a view index in 0..{n_views - 1}, got {ref!r}")
    sources = _check_sources(sources, ref, n_views)
    ref_grey = grey_image(cameras[ref], images[ref], ref)
    height, width = ref_grey.shape
    if min(width, height) < 2:
        raise InputError(f"the reference image {ref} is {width}x{height}: the plane sweep needs at least 2x2 pixels")
    reference = cameras[ref] if cameras[ref].image_size is not None else cameras[ref].with_image_size(width, height)
    if options.window > min(width, height):
        raise InputError(f"window {options.window} is larger than the reference image ({width}x{height})")
    inside = None if masks is None else _reference_mask(masks, ref, n_views, width, height)
    source_grey = [grey_image(cameras[s], images[s], s) for s in sources]
    if len({g.shape for g in source_grey}) > 1:
        raise InputError(f"the source views must share one image size, got {sorted({g.shape for g in source_grey})}")
    source_cameras = [cameras[s] for s in sources]
    if depths is not None and depth_range is not None:
        raise InputError("give depths= or depth_range=(near, far), not both")
    if depths is None:
        if depth_range is None:
            raise InputError("give depths= or depth_range=(near, far)")
        near, far = check_numbers(depth_range, "depth_range", 2, "(near, far): 2 depths with 0 < near < far")
        check_depth_range(near, far)
        _check_plane_count(int(options.n_planes), reference, source_cameras, near, far)
        depths = plane_depths(near, far, int(options.n_planes))
    else:
        try:
            depths = np.asarray(depths, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"depths must be an array of plane depths, got {type(depths).__name__}") from None
        if depths.ndim != 1 or len(depths) < 2 or not np.all(np.isfinite(depths)) or np.any(depths <= 0):
            raise InputError("depths must be at least 2 positive finite plane depths")
        check_depth_range(float(depths.min()), float(depths.max()))
        _check_plane_count(len(depths), reference, source_cameras, float(depths.min()), float(depths.max()))
    cost, window, smoothness, windows = options.cost, options.window, options.smoothness, options.windows
    keep_volume = options.keep_volume
    n_planes = len(depths)
    plane_bytes = height * width * 4
    name = backends.choose_backend(backend, device, "plane sweep")
    direct = uses_direct_windows(windows, device) and name != "numpy"
    scratch_per_plane = sweep_scratch_bytes(height, width, len(sources), COST_CODES[cost], direct)
    # the aggregation's working copies, measured (peak memory of a 640x480 x 200-plane SGM sweep of
    # templeSparseRing: 1.71 GB): the swept volume, its finite copy, the sum over paths and one path's L on the
    # host, and the compiled backends' volume on the device with its transfer copy
    volumes = SGM_VOLUMES if smoothness is not None else 1 if keep_volume else 0
    scratch = min(SWEEP_SCRATCH_BYTES, memory_budget() // 4)
    chunk = int(max(1, min(n_planes, scratch // scratch_per_plane)))
    check_allocation(
        volumes * n_planes * plane_bytes + chunk * scratch_per_plane + 8 * plane_bytes,
        f"plane sweep of {n_planes} planes x {width}x{height} ({'volume kept' if volumes else 'reduced on the fly'})",
        advice="use fewer planes (n_planes), a smaller window or image"
        + (", or no smoothness (SGM keeps the whole cost volume)" if smoothness is not None else ""),
    )
    sweep_winner = backends.resolve("sweep_winner", name, device)
    homographies = plane_homographies(reference, source_cameras, depths)
    state, index, volume = sweep_winner(
        ref_grey,
        np.ascontiguousarray(np.stack(source_grey)),
        homographies,
        COST_CODES[cost],
        window,
        chunk,
        keep_volume or smoothness is not None,
        ref_mask=None if inside is None else inside.astype(np.float32),
        source_sides=source_sides(reference, source_cameras) if options.occlusion == "sides" else None,
        windows=windows,
    )
    if smoothness is None:
        depth_map, best_cost, confidence = winner_depth(state, index, depths)
    else:
        depth_map, best_cost, confidence = refine_winner(semi_global_aggregation(volume, *smoothness), depths)
        volume = volume if keep_volume else None
    if not np.isfinite(depth_map).any() and inside is not None:  # masked windows: nothing beyond the mask counts
        raise InputError(
            f"no pixel inside view {ref}'s mask matched views {sources} at any plane of depths {depths.min():g} - "
            f"{depths.max():g}: check the masks, the depth range and the sources, and the window ({window} px of "
            f"the masked pixels; {cost} needs texture inside it)"
        )
    if not np.isfinite(depth_map).any():
        raise InputError(
            f"no pixel of view {ref} matched views {sources} at any plane of depths {depths.min():g} - "
            f"{depths.max():g}: check that the depth range holds the scene in this view, that the sources see what "
            f"it sees, and the window ({window} px; {cost} needs texture inside it)"
        )
    if inside is not None:
        depth_map[~inside] = np.nan
        if not np.isfinite(depth_map).any():
            raise InputError(
                f"no pixel inside view {ref}'s mask matched views {sources} at any plane (pixels outside it did): "
                "check the masks, the depth range and the sources"
            )
    return DepthMap(depth_map, best_cost, confidence, depths, ref, reference, volume)


def _check_sources(sources, ref: int, n_views: int) -> list[int]:
    """The source views as a list of ints (default: every view but ``ref``), or InputError naming the problem."""
    if sources is None:
        sources = [v for v in range(n_views) if v != ref]
        if not sources:
            raise InputError("the plane sweep needs at least 2 views: a reference and a source, got 1 camera")
        return sources
    if isinstance(sources, str | bytes) or not hasattr(sources, "__iter__"):
        raise InputError(f"sources must be a list of view indices, got {sources!r} (for one view: [{sources!r}])")
    sources = list(sources)
    for source in sources:
        if isinstance(source, bool) or not isinstance(source, int | np.integer):
            raise InputError(f"sources must be view indices (integers), got {source!r} in {sources}")
        if not 0 <= source < n_views:
            raise InputError(f"source view {source} does not exist: the views are 0..{n_views - 1}")
    if ref in sources:
        raise InputError(f"the reference view {ref} cannot be its own source: drop it from sources {sources}")
    if not sources:
        raise InputError("sources is empty: give at least one view other than the reference")
    if len(set(sources)) != len(sources):
        raise InputError(f"sources must not repeat a view, got {sources}")
    return [int(source) for source in sources]


def sweep_masks(masks, padding: int) -> tuple[list[np.ndarray], str]:
    """The masks a plane sweep's references should keep, and a line saying how they were made: the silhouettes
    (V of (H, W), non-zero = object) eroded by ``padding`` pixels, how far they reach beyond the object's outline
    (:meth:`ibmgpu.silhouettes.SilhouetteOptions.padding`: a conservative mask, right for the hull). The sweep's
    window still matches the object's edge from a background pixel beside the outline, so such pixels would take the
    edge's depth (and the backdrop's colour): consistent in neighbouring views, that rim passes fusion. Masks that
    follow the outline (padding 0) are kept as they are; a mask the erosion would empty is kept whole (said)."""
    import cv2

    inside = [np.asarray(m) != 0 for m in masks]
    if padding <= 0:
        return inside, "stereo: the reference masks are the silhouettes (they follow the outline)"
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * padding + 1, 2 * padding + 1))
    eroded, kept = [], []
    for view, mask in enumerate(inside):
        smaller = cv2.erode(mask.astype(np.uint8), disc, borderType=cv2.BORDER_REPLICATE) > 0
        eroded.append(smaller if smaller.any() else mask)
        if not smaller.any():
            kept.append(view)
    line = (
        f"stereo: reference masks eroded by {padding} px, the silhouettes' reach beyond the outline (a background "
        "pixel there would take the object's depth by the window's match)"
    )
    if kept:
        line += f"; the masks of views {kept} kept whole (the erosion would empty them)"
    return eroded, line


def _reference_mask(masks, ref: int, n_views: int, width: int, height: int) -> np.ndarray:
    """(H, W) bool: the reference view's mask (non-zero = object), checked against its image."""
    check_per_view(masks, "masks", n_views)
    mask = as_array(masks[ref], f"mask {ref}")
    if mask.shape != (height, width):
        raise InputError(
            f"mask {ref} has shape {mask.shape} (rows, columns), but its image has ({height}, {width}): "
            f"{width}x{height} pixels"
        )
    if mask.dtype.kind not in "biuf":
        raise InputError(f"mask {ref} is {mask.dtype}: masks are bool or numbers (non-zero = object)")
    inside = mask != 0
    if not inside.any():
        raise InputError(f"mask {ref} (the reference view's) is empty: there is no pixel to match")
    return inside


def _check_plane_count(n_planes: int, reference: Camera, sources: Sequence[Camera], near: float, far: float) -> None:
    """Refuse more than ``PLANES_PER_PIXEL`` planes per pixel a match moves over the depth range (before any plane
    is allocated)."""
    travel = epipolar_travel(reference, sources, near, far)
    useful = max(2, int(np.ceil(PLANES_PER_PIXEL * travel)))
    if n_planes > useful and travel < 1:
        raise InputError(
            f"a match moves at most {travel:.2g} px in the sources over depths {near:g} - {far:g}: the source "
            "cameras are identical to the reference, or the baseline is too small for this depth range; use "
            "sources with a wider baseline or a wider depth range (no plane count can tell depths apart here)"
        )
    if n_planes > useful:
        raise InputError(
            f"{n_planes} planes for a depth range over which a match moves at most {travel:.1f} px in the sources: "
            f"more than {useful} planes ({PLANES_PER_PIXEL} per pixel) cost time and add nothing; use fewer planes"
        )


def rectified_cameras(width: int, height: int, focal: float = 1.0e3, baseline: float = 1.0) -> list[Camera]:
    """Left and right cameras of a rectified pair: identical K, the right one ``baseline`` along +x.

    A plane at depth Z is the disparity ``d = focal * baseline / Z`` (left u minus right u).
    """
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return [
        Camera(K, np.eye(3), np.zeros(3), width=width, height=height),
        Camera(K, np.eye(3), np.array([-baseline, 0.0, 0.0]), width=width, height=height),
    ]


def disparity_sweep(left, right, disparities: Sequence[float], **options) -> np.ndarray:
    """Disparity (H, W) float32 of a rectified pair (left reference) by the plane sweep; NaN where invalid.

    ``disparities`` are the candidate disparities in pixels (they become fronto-parallel planes).
    """
    left, right = as_array(left, "the left image"), as_array(right, "the right image")
    if left.ndim not in (2, 3):
        raise InputError(f"the left image must be (H, W, 3) RGB or (H, W) grey, got shape {left.shape}")
    height, width = left.shape[:2]
    focal, baseline = 1.0e3, 1.0
    cameras = rectified_cameras(width, height, focal, baseline)
    try:
        disparities = np.asarray(disparities, dtype=np.float64)
    except (TypeError, ValueError):
        disparities = np.zeros(0)
    if (
        disparities.ndim != 1
        or len(np.unique(disparities)) < 2
        or not np.all(np.isfinite(disparities) & (disparities > 0))
    ):
        raise InputError("disparities must be at least 2 distinct positive finite disparities (pixels)")
    depths = focal * baseline / np.sort(disparities)[::-1]  # near (large disparity) to far
    result = plane_sweep(cameras, [left, right], ref=0, depths=depths, **options)
    return (focal * baseline / result.depth).astype(np.float32)


def fuse_depth_maps(depth_maps: Sequence[DepthMap], images, *, log=None, progress=None, **options) -> FusedPoints:
    """Fuse several reference views' depth maps into one coloured point cloud (geometric consistency).

    A point of one map (with confidence at least ``min_confidence``) is kept when at least ``min_agree`` other maps
    see it at a depth within ``tolerance`` (relative) of their own depth at the pixel it projects to; its colour is
    the median of what its own view and those agreeing views see there (an outline pixel's window can match the
    object's edge while the pixel shows the background). A ``tolerance`` or ``min_confidence`` not given is chosen
    from the maps (:func:`choose_tolerance`, :func:`choose_min_confidence`); an explicit value always wins.

    Args:
        depth_maps: maps of different reference views. images: all scene images (indexed by ``DepthMap.ref``).
        log: called with one line per automatic choice (its value and evidence); None: silent.
        progress: called as ``progress(1)`` after each map is checked against the others (a bar's ``update``).
        options: fields of :class:`FusionOptions` (``min_agree``, ``tolerance``, ``min_confidence``).

    Returns:
        :class:`FusedPoints`: points (N, 3) float64, colours (N, 3) uint8, and the median reprojection distance
        (pixels): each kept point is moved to the depth an agreeing map gives at its projection there and
        projected back into its own view; with ``.normals``, ``.choices`` and ``.notes``. The kept points are merged
        per cell of ``merge_spacing`` (:func:`merge_points`; by default from the data, see :class:`FusionOptions`).
    """
    depth_maps = _check_depth_maps(depth_maps)
    check_callback(log, "log")
    check_callback(progress, "progress")
    fusion = make_options(FusionOptions, options, "fuse_depth_maps")
    fusion.validate(len(depth_maps))
    _check_fusion_images(images, depth_maps)
    min_agree, tolerance, min_confidence = fusion.min_agree, fusion.tolerance, fusion.min_confidence
    notes, chosen = [], []
    if tolerance is None:
        tolerance, evidence = choose_tolerance(depth_maps)
        notes.append(f"fusion tolerance {tolerance:.4g} (relative depth; chosen from {evidence})")
        chosen.append("tolerance")
    if min_confidence is None:
        min_confidence, evidence = choose_min_confidence(depth_maps)
        notes.append(f"fusion min_confidence {min_confidence:.3g} (chosen from {evidence})")
        chosen.append("min_confidence")
    for note in notes:
        if log is not None:
            log(note)
    kept_points, kept_colours, kept_normals, footprints, reprojection = [], [], [], [], []
    disagreement = []  # |depth difference| of every agreeing (point, other map), world units
    if min_confidence > 0:
        depth_maps = [_confident(m, min_confidence) for m in depth_maps]
    for index, source in enumerate(depth_maps):
        X, colours = source.points(images[source.ref])
        if len(X) == 0:
            continue
        v, u = np.nonzero(np.isfinite(source.depth))
        focal = float(min(source.camera.K[0, 0], source.camera.K[1, 1]))
        agree = np.zeros(len(X), np.int64)
        distances = np.full((len(X), len(depth_maps)), np.nan)
        seen_point, seen_colour = [np.arange(len(X))], [colours]  # (point, colour) of its own and agreeing views
        for other_index, match, pixels, depth, theirs, (row, col) in _agreements(X, index, depth_maps, tolerance):
            other = depth_maps[other_index]
            agree += match
            disagreement.append(np.abs(theirs - depth)[match])
            if match.any():
                seen_point.append(np.flatnonzero(match))
                seen_colour.append(np.asarray(images[other.ref])[row[match], col[match]])
                back = other.camera.backproject(pixels[match], theirs[match])  # their depth along our point's ray
                seen, _ = source.camera.project(back)
                distances[match, other_index] = np.linalg.norm(seen - np.stack([u[match], v[match]], 1), axis=1)
        keep = agree >= min_agree
        kept_points.append(X[keep])
        # the median of the colours the agreeing views see there, not the reference pixel's alone: a pixel on the
        # outline whose window matched the object's edge has the edge's depth but the background's colour
        kept_colours.append(grouped_median(np.concatenate(seen_point), np.concatenate(seen_colour), len(X))[keep])
        kept_normals.append(depth_map_normals(source)[v[keep], u[keep]])
        footprints.append(source.depth[v[keep], u[keep]] / focal)
        reprojection.append(np.nanmedian(distances[keep], axis=1) if keep.any() else np.zeros(0))
        if progress is not None:
            progress(1)
    if not kept_points or sum(len(p) for p in kept_points) == 0:
        raise InputError(
            f"no point is consistent across the depth maps (tolerance {tolerance:.4g}, min_confidence "
            f"{min_confidence:.3g}, min_agree {min_agree}): check the depth range and the views"
        )
    distances = np.concatenate(reprojection)
    points, colours, normals = (np.concatenate(kept) for kept in (kept_points, kept_colours, kept_normals))
    spacing = fusion.merge_spacing
    if spacing is None:
        footprint, apart = float(np.median(np.concatenate(footprints))), float(np.median(np.concatenate(disagreement)))
        spacing = max(footprint, apart)
        chosen.append("merge_spacing")
        why = (
            f"the larger of the points' median pixel footprint {footprint:.3g} (depth / focal length) and the maps' "
            f"median depth disagreement {apart:.3g}: points nearer than that are one surface point measured again"
        )
    else:
        why = "given"
    if spacing > 0:
        found = len(points)
        points, colours, normals = merge_points(points, colours, normals, spacing)
        notes.append(f"fusion merged {found} consistent points into {len(points)} in cells of {spacing:.4g} ({why})")
        if log is not None:
            log(notes[-1])
    choices = {
        "tolerance": tolerance,
        "min_confidence": min_confidence,
        "min_agree": int(min_agree),
        "merge_spacing": spacing,
        "chosen": chosen,
    }
    return FusedPoints(points, colours, float(np.median(distances)), choices, notes, normals)


def _agreements(X: np.ndarray, index: int, depth_maps: Sequence[DepthMap], tolerance: float):
    """For each map but ``depth_maps[index]``, what it says of the points ``X`` (N, 3) (those of map ``index``):
    (its index, match (N,) bool: its depth at the nearest pixel to X's projection within ``tolerance`` (relative)
    of X's depth there, pixels (N, 2), X's depths (N,), its depths there (N,) NaN off its image, (rows, cols))."""
    for other_index, other in enumerate(depth_maps):
        if other_index == index:
            continue
        pixels, depth = other.camera.project(X)
        width, height = other.camera.image_size
        col, row = np.floor(pixels[:, 0] + 0.5).astype(np.int64), np.floor(pixels[:, 1] + 0.5).astype(np.int64)
        inside = (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        theirs = np.full(len(X), np.nan)
        theirs[inside] = other.depth[row[inside], col[inside]]
        with np.errstate(invalid="ignore"):
            match = inside & (np.abs(theirs - depth) <= tolerance * depth)
        yield other_index, match, pixels, depth, theirs, (row, col)


def confirmed_pixels(depth_maps: Sequence[DepthMap], tolerance: float, min_agree: int) -> list[np.ndarray]:
    """Per map an (H, W) bool: the pixels whose depth at least ``min_agree`` other maps confirm (within
    ``tolerance``, relative: :func:`fuse_depth_maps`'s test)."""
    confirmed = []
    for index, source in enumerate(depth_maps):
        X, _ = source.points()
        v, u = np.nonzero(np.isfinite(source.depth))
        agree = np.zeros(len(X), np.int64)
        for _, match, *_ in _agreements(X, index, depth_maps, tolerance):
            agree += match
        kept = np.zeros(np.shape(source.depth), bool)
        kept[v[agree >= min_agree], u[agree >= min_agree]] = True
        confirmed.append(kept)
    return confirmed


def depth_map_normals(depth_map) -> np.ndarray:
    """(H, W, 3) float64 unit world normals of the surface a :class:`ibmgpu.stereo.DepthMap` shows, each turned
    towards its camera; NaN where the depth or both neighbours along a pixel axis are missing.

    Along each image axis the tangent is the central difference where the depth changes alike on both sides (the
    larger jump at most ``SMOOTH_JUMPS`` times the smaller plus a pixel's footprint), else the difference to the
    neighbour whose depth is nearer this pixel's (one-sided): a pixel at a depth discontinuity takes the tangent of
    its own side, not the jump.
    """
    camera = depth_map.camera
    depth = np.asarray(depth_map.depth, np.float64)
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width]
    world = camera.backproject(np.stack([u.ravel(), v.ravel()], 1), depth.ravel()).reshape(height, width, 3)
    footprint = depth / float(min(camera.K[0, 0], camera.K[1, 1]))  # a pixel's width on the surface, world units
    tangents = []
    for axis in (1, 0):  # along u, then along v
        forward = np.full_like(world, np.nan)
        backward = np.full_like(world, np.nan)
        jump_forward = np.full(depth.shape, np.inf)
        jump_backward = np.full(depth.shape, np.inf)
        ahead, behind = [slice(None)] * 2, [slice(None)] * 2
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        ahead, behind = tuple(ahead), tuple(behind)
        forward[behind] = world[ahead] - world[behind]
        backward[ahead] = world[ahead] - world[behind]
        with np.errstate(invalid="ignore"):
            jump_forward[behind] = np.abs(depth[ahead] - depth[behind])
            jump_backward[ahead] = np.abs(depth[ahead] - depth[behind])
        jump_forward = np.where(np.isnan(jump_forward), np.inf, jump_forward)
        jump_backward = np.where(np.isnan(jump_backward), np.inf, jump_backward)
        near, far = np.minimum(jump_forward, jump_backward), np.maximum(jump_forward, jump_backward)
        smooth = far <= SMOOTH_JUMPS * near + footprint  # no discontinuity either side: the central difference
        one_sided = np.where((jump_forward <= jump_backward)[..., None], forward, backward)
        tangents.append(np.where(smooth[..., None], forward + backward, one_sided))
    normals = np.cross(tangents[0], tangents[1])
    towards_camera = camera.center - world
    flip = np.sum(normals * towards_camera, axis=-1) < 0
    normals[flip] *= -1
    with np.errstate(invalid="ignore", divide="ignore"):
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[~np.isfinite(normals).all(axis=-1)] = np.nan
    return normals


def _check_depth_maps(depth_maps) -> list[DepthMap]:
    """The maps as a list: at least 2, each a :class:`DepthMap` (its depth sized like its camera's image), each of a
    different reference view (a map fused with itself agrees everywhere)."""
    if isinstance(depth_maps, DepthMap):
        raise InputError("fusion needs a list of depth maps, got one DepthMap")
    if isinstance(depth_maps, str | bytes) or not hasattr(depth_maps, "__iter__"):
        raise InputError(f"depth_maps must be a list of ibmgpu.DepthMap, got {type(depth_maps).__name__}")
    depth_maps = list(depth_maps)
    if len(depth_maps) < 2:
        raise InputError(f"fusion needs the depth maps of at least 2 reference views, got {len(depth_maps)}")
    first_of = {}
    for index, depth_map in enumerate(depth_maps):
        if not isinstance(depth_map, DepthMap):
            raise InputError(
                f"depth map {index} is a {type(depth_map).__name__}, not an ibmgpu.DepthMap (from plane_sweep)"
            )
        ref = depth_map.ref
        if not isinstance(depth_map.camera, Camera) or isinstance(ref, bool) or not isinstance(ref, int | np.integer):
            raise InputError(f"depth map {index} needs a view index ref and a Camera, got ref={ref!r}")
        size = depth_map.camera.image_size
        depth = np.asarray(depth_map.depth)
        if size is None or depth.shape != size[::-1] or np.asarray(depth_map.confidence).shape != depth.shape:
            raise InputError(f"depth map {index} has depths {depth.shape} for a camera of image size {size}")
        if depth_map.ref in first_of:
            raise InputError(
                f"depth maps {first_of[depth_map.ref]} and {index} are both of reference view {depth_map.ref}: a map "
                "agrees with itself everywhere; fuse the maps of different reference views"
            )
        first_of[depth_map.ref] = index
    return depth_maps


def _check_fusion_images(images, depth_maps: Sequence[DepthMap]) -> None:
    """Raise InputError unless ``images[m.ref]`` is each map's (H, W, 3) uint8 RGB image."""
    if isinstance(images, str | bytes) or not (hasattr(images, "__len__") and hasattr(images, "__getitem__")):
        raise InputError(f"images must be the scene's images (a sequence indexed by view), got {type(images).__name__}")
    for depth_map in depth_maps:
        if not 0 <= depth_map.ref < len(images):
            raise InputError(
                f"a depth map is of view {depth_map.ref} but there are {len(images)} images: pass all the scene's "
                "images (indexed by DepthMap.ref)"
            )
        image = as_array(images[depth_map.ref], f"image {depth_map.ref}")
        if image.dtype != np.uint8 or image.shape != (*depth_map.depth.shape, 3):
            raise InputError(
                f"image {depth_map.ref} is {image.dtype} {image.shape}; its depth map needs "
                f"({depth_map.depth.shape[0]}, {depth_map.depth.shape[1]}, 3) uint8 RGB"
            )


def _confident(depth_map: DepthMap, min_confidence: float) -> DepthMap:
    depth = np.where(depth_map.confidence >= min_confidence, depth_map.depth, np.nan).astype(np.float32)
    return DepthMap(depth, depth_map.cost, depth_map.confidence, depth_map.depths, depth_map.ref, depth_map.camera)


def depth_range_of_box(camera: Camera, lo, hi, margin: float = 0.05) -> tuple[float, float]:
    """(near, far) depths of a world box's corners in a camera, widened by ``margin`` of the span."""
    _, depth = camera.project(box_corners(lo, hi))
    if np.any(depth <= 0):
        raise InputError("the box reaches behind the reference camera; give --depth-range explicitly")
    span = depth.max() - depth.min()
    far = depth.max() + margin * span
    return max(depth.min() - margin * span, 2 * far / MAX_DEPTH_RATIO), far  # within the sweep's depth ratio


def write_pfm(path, image: np.ndarray) -> None:
    """Write a float32 (H, W) image as PFM (little-endian, bottom row first), atomically."""
    from .outputs import write_bytes

    data = np.flipud(np.asarray(image, dtype="<f4"))
    write_bytes(path, f"Pf\n{data.shape[1]} {data.shape[0]}\n-1.0\n".encode() + data.tobytes())


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """(H', W', 3) uint8 RGB picture of a depth map (H, W), one pixel per depth, beside its labelled colour scale:
    turbo colours linear in depth over the 1st to 99th percentile of its depths (near red, far blue; beyond clipped
    to the ends), NaN grey (:func:`ibmgpu.render.depth_picture`; H' = max(H, ``LEGEND_MIN_HEIGHT``),
    W' = W + ``LEGEND_WIDTH``)."""
    from .render import depth_picture

    return depth_picture(depth)
