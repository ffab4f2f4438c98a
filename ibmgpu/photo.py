"""Photo-consistency reconstruction: voxel colouring (Seitz & Dyer 1997) and space carving (Kutulakos & Seitz 2000).

Both sweep the volume in layers ordered away from the cameras that use them. A layer's voxels gather the pixels of
their footprints that no nearer voxel has explained (per-view occlusion bitmaps), are judged by the spread of those
colours, and the kept ones then mark their footprints as explained. Voxel colouring makes one sweep, away from a
plane that separates all cameras from the volume (the ordering constraint). Space carving sweeps along +x, -x, +y,
-y, +z, -z, each plane using only the cameras behind it, carves inconsistent surface voxels, and repeats the six
passes until one round carves nothing: the photo hull. Kernel contract: :mod:`ibmgpu.kernels.numpy.photo`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from . import backends
from .camera import Camera
from .errors import InputError
from .grid import Volume, VoxelGrid, require_grid
from .memory import check_allocation
from .views import (
    as_array,
    box_corners,
    check_box_is_seen,
    check_callback,
    check_cameras,
    check_choice,
    check_number,
    index_projections,
    make_options,
    stack_images,
    stack_silhouettes,
)

ConsistencyTest = Literal["spread", "noise", "ncc"]


@dataclass(frozen=True)
class ConsistencyOptions:
    """When a voxel's pixels agree.

    Attributes:
        test: "spread": the colour spread (RMS of the per-channel standard deviations of its unoccluded footprint
            pixels, 0..255 levels) is at most ``threshold``; "noise": at most
            ``sqrt(threshold**2 + noise**2 * (1 + 1 / n_views))`` — the image noise of every pixel, plus the
            uncertainty of a mean over few views, is allowed on top of the texture tolerance; "ncc": the mean pairwise
            normalised cross-correlation of the 3 x 3 RGB patches around the voxel's projected centre, over the
            views that see that pixel, is at least ``min_ncc`` (insensitive to gain and offset between views; flat
            patches carry no evidence).
        threshold: levels (0..255). Default 18: on the synthetic textured scenes (noise 0-4 levels, shading on)
            true-surface voxels spread 5-15 levels and voxels off the surface 30-60 (tests/test_photo.py).
        noise: per-pixel image noise, levels (test "noise").
        min_ncc: the correlation a voxel needs under the "ncc" test (-1..1). Default 0.4, from the synthetic dented
            box (16 views, 128 x 96, 32^3): it carves 41 % of the dent and loses 4.5 % of the true voxels (0.2:
            29 % / 3.3 %; 0.6: 59 % / 8 %). The spread test does better on that scene (97 % / 2 %), so it is the
            default; NCC is for views whose gain or exposure differ.
        min_views: a voxel is judged only when at least this many views see part of it; fewer keep it (one view
            cannot contradict itself).
    """

    test: ConsistencyTest = "spread"
    threshold: float = 18.0
    noise: float = 3.0
    min_ncc: float = 0.4
    min_views: int = 2

    def validate(self, n_views: int | None = None) -> None:
        """Raise InputError for a bad field; with ``n_views``, also for fewer than 2 views or ``min_views`` above
        ``n_views`` (no voxel could be judged: the start volume would come back as the photo hull)."""
        check_choice(self.test, "test", ("spread", "noise", "ncc"))
        check_number(self.min_ncc, "min_ncc", at_least=-1, at_most=1)
        check_number(self.threshold, "threshold", above=0, at_most=255, unit="levels")
        check_number(self.noise, "noise", at_least=0, at_most=255, unit="levels")
        check_number(self.min_views, "min_views", at_least=1, whole=True)
        if n_views is not None and n_views < 2:
            raise InputError(f"photo-consistency compares views: it needs at least 2, got {n_views}")
        if n_views is not None and self.min_views > n_views:
            raise InputError(
                f"min_views={self.min_views} is more than the {n_views} views: no voxel would be judged and the "
                f"start volume would come back unchanged; use min_views at most {n_views}"
            )

    def consistent(self, spread: np.ndarray, n_views: np.ndarray, ncc=None, ncc_views=None) -> np.ndarray:
        """(N,) bool: voxels that pass (those seen by fewer than ``min_views`` views always pass)."""
        if self.test == "ncc":
            return (ncc >= self.min_ncc) | (ncc_views < self.min_views)
        if self.test == "spread":
            limit = np.full(spread.shape, self.threshold)
        else:
            limit = np.sqrt(self.threshold**2 + self.noise**2 * (1 + 1 / np.maximum(n_views, 1)))
        return (spread <= limit) | (n_views < self.min_views)


@dataclass
class CarvingReport:
    """What a sweep did: one entry per pass, in order.

    Attributes:
        passes: (round, direction such as "+x", voxels tested, voxels carved) per pass.
    """

    passes: list[tuple[int, str, int, int]] = field(default_factory=list)

    @property
    def rounds(self) -> int:
        return max((entry[0] for entry in self.passes), default=0)

    @property
    def carved(self) -> int:
        return sum(entry[3] for entry in self.passes)

    @property
    def tested(self) -> int:
        return sum(entry[2] for entry in self.passes)


class _Sweeper:
    """The kernels of one backend bound to one run's views, and the layer step both algorithms share (``options``
    validated by the caller)."""

    def __init__(self, cameras, images, grid, options: ConsistencyOptions, backend: str, device: str, masks=None):
        check_box_is_seen(cameras, grid)
        self.options = options
        name = backends.choose_backend(backend, device, "photo-consistency")
        resolve = lambda operation: backends.resolve(operation, name, device)  # noqa: E731
        stack = stack_images(cameras, images)
        background = np.zeros(stack.shape[:3], np.uint8)
        if masks is not None:  # background pixels explain nothing about the object: they never vote
            background[:] = stack_silhouettes(cameras, masks, what="photo-consistency") == 0
        self.views = resolve("upload_photo_views")(index_projections(cameras, grid), stack, background)
        self._reset, self._splat, self._ncc, self._consistency, self._mark = (
            resolve(op) for op in ("reset_occlusion", "splat_layer", "layer_ncc", "layer_consistency", "mark_occlusion")
        )
        self.centres = np.stack([camera.center for camera in cameras])

    def reset(self) -> None:
        self._reset(self.views)

    def layer(self, voxels: np.ndarray, active_views: np.ndarray):
        """Judge one layer's voxels (N, 3) with the active views.

        Returns:
            consistent (N,) bool, colours (N, 3) uint8 (mean over views of the unoccluded pixels), spread (N,)
            float32, n_views (N,) int32.
        """
        self._splat(self.views, voxels, active_views)
        ncc, ncc_views = self._ncc(self.views, voxels, active_views) if self.options.test == "ncc" else (None, None)
        mean, spread, _, n_views = self._consistency(self.views, voxels, active_views)  # clears the splat buffers
        # how many were judged at all (seen by min_views views); the rest pass unjudged
        self.judged = int(np.count_nonzero((n_views if ncc_views is None else ncc_views) >= self.options.min_views))
        colours = np.clip(np.round(mean), 0, 255).astype(np.uint8)
        return self.options.consistent(spread, n_views, ncc, ncc_views), colours, spread, n_views

    def occlude(self, voxels: np.ndarray, active_views: np.ndarray) -> None:
        self._mark(self.views, voxels, active_views)


def separating_direction(cameras: Sequence[Camera], grid: VoxelGrid) -> np.ndarray:
    """A unit direction d with every camera centre below (d . c) every point of the grid's box: the ordering
    constraint of voxel colouring (no scene point inside the cameras' convex hull), found by a linear program.

    Raises:
        ValueError: no such plane exists (cameras surround the volume): use space carving or a subset of views.
    """
    from scipy.optimize import linprog

    corners = box_corners(*grid.bbox)
    centres = np.stack([camera.center for camera in cameras])
    # maximise the margin m: d.corner - b >= m, b - d.centre >= m, |d_i| <= 1
    n_rows = len(corners) + len(centres)
    A = np.zeros((n_rows, 5))
    A[: len(corners), :3], A[: len(corners), 3], A[: len(corners), 4] = -corners, 1.0, 1.0
    A[len(corners) :, :3], A[len(corners) :, 3], A[len(corners) :, 4] = centres, -1.0, 1.0
    result = linprog(
        [0, 0, 0, 0, -1],
        A_ub=A,
        b_ub=np.zeros(n_rows),
        bounds=[(-1, 1)] * 3 + [(None, None), (None, 1)],
        method="highs",
    )
    if result.status != 0 or result.x[4] <= 1e-9 * np.abs(corners).max():
        raise InputError(
            "the cameras violate the ordering constraint of voxel colouring: no plane separates all camera centres "
            "from the box (cameras surround the volume); use space carving, or a subset of views on one side "
            "(--views)"
        )
    direction = result.x[:3]
    return direction / np.linalg.norm(direction)


def voxel_coloring(
    cameras: Sequence[Camera],
    images,
    grid: VoxelGrid,
    *,
    masks=None,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    **consistency,
) -> Volume:
    """Voxel colouring (Seitz & Dyer 1997): one sweep in layers of increasing distance from the cameras.

    Args:
        cameras, images: V views (one image size; cameras must satisfy the ordering constraint).
        grid: the volume. masks: optional silhouettes; voxels outside their visual hull are never coloured
            (a black background is photo-consistent too).
        progress: optional ``progress(layer, n_layers)``.
        consistency: fields of :class:`ConsistencyOptions` (test, threshold, noise, min_views).

    Returns:
        A :class:`Volume` of the coloured voxels (occupancy) and their colours.
    """
    cameras, grid = check_cameras(cameras, "voxel colouring"), require_grid(grid)
    options = make_options(ConsistencyOptions, consistency, "voxel_coloring")
    options.validate(len(cameras))
    check_callback(progress, "progress")
    direction = separating_direction(cameras, grid)
    candidates = _initial_occupancy(cameras, masks, grid, backend, device)
    sweeper = _Sweeper(cameras, images, grid, options, backend, device, masks)
    sweeper.reset()
    flat, layers = sweep_layers(candidates, direction)
    occupancy = np.zeros(grid.shape, bool)
    colors = np.zeros((*grid.shape, 3), np.uint8)
    score = np.full(grid.shape, np.nan, np.float32)
    all_views = np.ones(len(cameras), np.uint8)
    for index, members in enumerate(layers):
        if progress is not None:
            progress(index, len(layers))
        layer = flat[members]
        voxels = np.stack(np.unravel_index(layer, grid.shape), axis=1).astype(np.int32)
        consistent, layer_colors, spread, n_views = sweeper.layer(voxels, all_views)
        coloured = consistent & (n_views >= 1)  # a voxel no view sees stays empty (it is hidden, not coloured)
        kept = layer[coloured]
        occupancy.reshape(-1)[kept] = True
        colors.reshape(-1, 3)[kept] = layer_colors[coloured]
        score.reshape(-1)[kept] = spread[coloured]
        sweeper.occlude(voxels[coloured], all_views)
    return Volume(grid, occupancy, colors, score)


def sweep_layers(candidates: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, list[slice]]:
    """The candidates' C-order flat indices sorted into layers one voxel thick along ``direction`` (unit), nearest
    the cameras first, and each layer's slice of them. A voxel's layer is ``floor(index . direction - minimum)``:
    centres and voxel size cancel, so slices of an axis-aligned sweep are exact integers (no rounding merges two)."""
    flat = np.flatnonzero(candidates)
    if len(flat) == 0:
        return flat, []
    nx, ny, nz = candidates.shape
    slab = np.arange(ny)[:, None] * float(direction[1]) + np.arange(nz)[None, :] * float(direction[2])
    # index . direction of the candidates in C order, one i-slab at a time (no (N, 3) index array)
    position = np.concatenate([(i * float(direction[0]) + slab)[candidates[i]] for i in range(nx)])
    layer = np.floor(position - position.min() + 1e-9)
    # a stable sort keeps C order within a layer; on 16-bit keys NumPy's stable sort is a radix sort
    layer = layer.astype(np.int16 if layer.max() < 2**15 else np.int32)
    order = np.argsort(layer, kind="stable")
    flat, layer = flat[order], layer[order]
    bounds = [0, *(np.flatnonzero(np.diff(layer)) + 1), len(flat)]
    return flat, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


SWEEPS = ("+x", "-x", "+y", "-y", "+z", "-z")
# space carving from a hull (masks or initial) that removes more than this share of it has collapsed: refused
MAX_CARVED_SHARE = 0.95


def _initial_occupancy(cameras, masks, grid, backend, device) -> np.ndarray:
    if masks is None:
        check_allocation(grid.n_voxels, f"occupancy of {grid.shape} voxels")
        return np.ones(grid.shape, bool)
    from .visual_hull import visual_hull

    return visual_hull(cameras, masks, grid, backend=backend, device=device, octree=True).occupancy


def slice_surface(occupancy: np.ndarray, axis: int, index: int) -> np.ndarray:
    """(N, 3) int32 voxels of slice ``index`` along ``axis`` that are occupied and have an empty 6-neighbour (or lie
    on the grid's border)."""
    current = np.take(occupancy, index, axis=axis)
    if not current.any():
        return np.zeros((0, 3), np.int32)
    n = occupancy.shape[axis]
    exposed = np.ones_like(current) if index == 0 else ~np.take(occupancy, index - 1, axis=axis)
    if index < n - 1:
        exposed |= ~np.take(occupancy, index + 1, axis=axis)
    else:
        exposed[:] = True
    padded = np.pad(current, 1, constant_values=False)
    exposed |= ~padded[:-2, 1:-1] | ~padded[2:, 1:-1] | ~padded[1:-1, :-2] | ~padded[1:-1, 2:]
    cells = np.argwhere(current & exposed)
    return np.insert(cells, axis, index, axis=1).astype(np.int32)


def space_carving(
    cameras: Sequence[Camera],
    images,
    grid: VoxelGrid,
    *,
    masks=None,
    initial: Volume | np.ndarray | None = None,
    backend: str = "auto",
    device: str = "cpu",
    max_rounds: int = 20,
    progress: Callable[[int, str, int, int], None] | None = None,
    **consistency,
) -> tuple[Volume, CarvingReport]:
    """Space carving (Kutulakos & Seitz 2000) by multi-pass plane sweeps, to the photo hull.

    Args:
        cameras, images: V views (one image size). grid: the volume.
        masks: silhouettes; when given (and ``initial`` is not), carving starts from their visual hull.
        initial: a starting :class:`Volume` or (nx, ny, nz) bool occupancy (default: the hull, else the full box).
        max_rounds: stop after this many rounds of six passes even if the last one still carved.
        progress: optional ``progress(round, direction, tested, carved)`` after each pass.
        consistency: fields of :class:`ConsistencyOptions`.

    Returns:
        (photo hull :class:`Volume` with colours, :class:`CarvingReport`).

    Raises:
        InputError: bad options; carving that removed every voxel; a run that judged no voxel (no sweep saw one
        from ``min_views`` views behind its plane); carving from a hull (``masks`` or ``initial``) that removed
        more than :data:`MAX_CARVED_SHARE` of it (the threshold is too strict).
    """
    cameras, grid = check_cameras(cameras, "space carving"), require_grid(grid)
    options = make_options(ConsistencyOptions, consistency, "space_carving")
    options.validate(len(cameras))
    check_number(max_rounds, "max_rounds", at_least=1, whole=True)
    check_callback(progress, "progress")
    if initial is None:
        occupancy = _initial_occupancy(cameras, masks, grid, backend, device)
    else:
        occupancy = _initial_volume(initial, grid)
    sweeper = _Sweeper(cameras, images, grid, options, backend, device, masks)
    record = _ColourRecord(grid)
    report = CarvingReport()
    start = int(np.count_nonzero(occupancy))
    judged_in_all = 0
    for round_index in range(1, max_rounds + 1):
        carved_this_round = 0
        for direction in SWEEPS:
            tested, carved, judged = _carving_pass(sweeper, occupancy, record, grid, direction)
            judged_in_all += judged
            report.passes.append((round_index, direction, tested, carved))
            carved_this_round += carved
            if progress is not None:
                progress(round_index, direction, tested, carved)
        if carved_this_round == 0:
            break
    if not occupancy.any():
        raise InputError(
            "space carving removed every voxel: the threshold is too strict for these images (raise "
            "threshold) or the cameras do not agree with the images"
        )
    if report.tested and judged_in_all == 0:
        raise InputError(
            f"space carving judged none of the {report.tested} voxels it tested: no sweep saw one from "
            f"min_views={options.min_views} views in its half-space (cameras behind the sweep plane), so the start "
            "volume would come back unchanged; lower --min-views (min_views), or add views"
        )
    left = int(np.count_nonzero(occupancy))
    if (masks is not None or initial is not None) and left < (1 - MAX_CARVED_SHARE) * start:
        raise InputError(
            f"space carving removed {1 - left / start:.1%} of the {start} starting voxels ({left} left), more than "
            f"{MAX_CARVED_SHARE:.0%}: the threshold is too strict for these images: raise --threshold (threshold, "
            f"now {options.threshold:g})"
        )
    return Volume(grid, occupancy, record.colors, record.score), report


def _initial_volume(initial, grid: VoxelGrid) -> np.ndarray:
    """(nx, ny, nz) bool copy of a starting Volume's (on ``grid``) or occupancy array's voxels, not empty."""
    if isinstance(initial, Volume):
        other = initial.grid
        if (
            other.shape != grid.shape
            or other.voxel_size != grid.voxel_size
            or not np.allclose(other.origin, grid.origin)
        ):
            raise InputError("initial is a Volume on another grid than grid: pass grid=initial.grid")
        initial = initial.occupancy
    occupancy = as_array(initial, "initial")
    if occupancy.dtype.kind not in "biu":
        raise InputError(f"initial must be a Volume or an (nx, ny, nz) bool occupancy, got {occupancy.dtype}")
    if occupancy.shape != grid.shape:
        raise InputError(f"initial occupancy has shape {occupancy.shape}, the grid {grid.shape}")
    if not occupancy.any():
        raise InputError("initial occupancy is empty: there is nothing to carve")
    return occupancy != 0


class _ColourRecord:
    """Per voxel, the colour and spread of the test that saw it from the most views (ties: the latest)."""

    def __init__(self, grid: VoxelGrid):
        self.colors = np.zeros((*grid.shape, 3), np.uint8)
        self.score = np.full(grid.shape, np.nan, np.float32)
        self.views = np.zeros(grid.shape, np.int32)

    def update(self, voxels, colors, spread, n_views) -> None:
        index = tuple(voxels.T)
        better = (n_views > 0) & (n_views >= self.views[index])
        chosen = tuple(voxels[better].T)
        self.colors[chosen], self.score[chosen], self.views[chosen] = colors[better], spread[better], n_views[better]


def _carving_pass(
    sweeper: _Sweeper, occupancy: np.ndarray, record: _ColourRecord, grid: VoxelGrid, direction: str
) -> tuple[int, int]:
    """One plane sweep; updates ``occupancy`` and ``record`` in place; returns (voxels tested, voxels carved, voxels
    judged: seen by ``min_views`` active views)."""
    axis = "xyz".index(direction[1])
    forward = direction[0] == "+"
    n = grid.shape[axis]
    indices = range(n) if forward else range(n - 1, -1, -1)
    sweeper.reset()
    tested = carved = judged = 0
    for index in indices:
        # cameras behind the sweep plane: below this slice's near face when sweeping forward, above its far face
        near_face = grid.from_index_space(np.full(3, index if forward else index + 1))[axis]
        behind = sweeper.centres[:, axis] < near_face if forward else sweeper.centres[:, axis] > near_face
        active = behind.astype(np.uint8)
        surface = slice_surface(occupancy, axis, index)
        if len(surface) and active.any():
            consistent, layer_colors, spread, n_views = sweeper.layer(surface, active)
            tested += len(surface)
            judged += sweeper.judged
            bad = surface[~consistent]
            carved += len(bad)
            occupancy[tuple(bad.T)] = False
            record.update(surface[consistent], layer_colors[consistent], spread[consistent], n_views[consistent])
        if active.any():
            remaining = np.argwhere(np.take(occupancy, index, axis=axis))
            if len(remaining):
                sweeper.occlude(np.insert(remaining, axis, index, axis=1).astype(np.int32), active)
    return tested, carved, judged
