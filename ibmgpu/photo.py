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
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from . import backends
from .camera import Camera
from .errors import InputError
from .grid import Volume, VoxelGrid, choices_entry, require_grid, stored_choices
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
        threshold: levels (0..255). Default None: chosen from the images by :func:`choose_threshold` (a fixed
            default cannot serve: the spread of true-surface voxels depends on texture contrast, voxel footprint
            and noise; 18 levels carved nearly everything on 64^3 textured scenes that needed 24-36).
        noise: per-pixel image noise, levels (test "noise").
        min_ncc: the correlation a voxel needs under the "ncc" test (-1..1). Default None: chosen from the images by
            :func:`choose_threshold` (the same rule, mirrored: low correlation is the inconsistent class). On the
            synthetic dented box (16 views, 128 x 96, 32^3) 0.4 carves 41 % of the dent and loses 4.5 % of the true
            voxels (0.2: 29 % / 3.3 %; 0.6: 59 % / 8 %). The spread test does better on that scene (97 % / 2 %), so
            it is the default; NCC is for views whose gain or exposure differ.
        min_views: a voxel is judged only when at least this many views see part of it; fewer keep it (one view
            cannot contradict itself).
    """

    test: ConsistencyTest = "spread"
    threshold: float | None = None
    noise: float = 3.0
    min_ncc: float | None = None
    min_views: int = 2

    def validate(self, n_views: int | None = None) -> None:
        """Raise InputError for a bad field; with ``n_views``, also for fewer than 2 views or ``min_views`` above
        ``n_views`` (no voxel could be judged: the start volume would come back as the photo hull)."""
        check_choice(self.test, "test", ("spread", "noise", "ncc"))
        if self.min_ncc is not None:
            check_number(self.min_ncc, "min_ncc", at_least=-1, at_most=1)
        if self.threshold is not None:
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

    def statistic(self, spread: np.ndarray, n_views: np.ndarray, ncc=None) -> np.ndarray:
        """(N,) the value the test compares with its bound: the NCC ("ncc"), the spread ("spread"), or the spread
        less the noise allowance, ``sqrt(max(spread**2 - noise**2 * (1 + 1 / n_views), 0))`` ("noise"), so that
        ``statistic <= threshold`` is the test's decision."""
        if self.test == "ncc":
            return np.asarray(ncc, np.float64)
        if self.test == "spread":
            return np.asarray(spread, np.float64)
        allowance = self.noise**2 * (1 + 1 / np.maximum(n_views, 1))
        return np.sqrt(np.maximum(np.asarray(spread, np.float64) ** 2 - allowance, 0.0))

    def consistent(self, spread: np.ndarray, n_views: np.ndarray, ncc=None, ncc_views=None) -> np.ndarray:
        """(N,) bool: voxels that pass (those seen by fewer than ``min_views`` views always pass); needs the bound
        (``threshold`` or ``min_ncc``) set."""
        value = self.statistic(spread, n_views, ncc)
        if self.test == "ncc":
            return (value >= self.min_ncc) | (ncc_views < self.min_views)
        return (value <= self.threshold) | (n_views < self.min_views)

    @property
    def bound(self) -> float | None:
        """The test's bound: ``min_ncc`` for "ncc", else ``threshold`` (None: to be chosen from the data)."""
        return self.min_ncc if self.test == "ncc" else self.threshold

    def with_bound(self, value: float) -> ConsistencyOptions:
        return replace(self, **{"min_ncc" if self.test == "ncc" else "threshold": float(value)})


@dataclass
class CarvingReport:
    """What a run did: one entry per pass, in order, and the consistency bound it used.

    Attributes:
        passes: (round, direction such as "+x", voxels tested, voxels carved) per pass (space carving).
        test: the consistency test. bound: its bound (``threshold`` in levels, or ``min_ncc``), the one the
            returned result used. bound_source: "given", or the evidence of :func:`choose_threshold`.
        notes: the log lines: the bound chosen and each back-off of the collapse guard.
    """

    passes: list[tuple[int, str, int, int]] = field(default_factory=list)
    test: str = "spread"
    bound: float | None = None
    bound_source: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def choices(self) -> dict:
        """What a repeat of the run needs (the ``.npz`` metadata): the test, its bound (``threshold`` in levels, or
        ``min_ncc``), where the bound came from ("given", or the rule's evidence) and the guard's notes."""
        name = "min_ncc" if self.test == "ncc" else "threshold"
        return {"test": self.test, name: self.bound, f"{name}_source": self.bound_source, "notes": list(self.notes)}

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
        judged_views = n_views if ncc_views is None else ncc_views
        self.judged = int(np.count_nonzero(judged_views >= self.options.min_views))
        # the test's statistic and the views behind it, for the threshold rule (choose_threshold)
        self.statistic, self.statistic_views = self.options.statistic(spread, n_views, ncc), judged_views
        colours = np.clip(np.round(mean), 0, 255).astype(np.uint8)
        if self.options.bound is None:  # judging only (the start volume's statistics): nothing fails
            return np.ones(len(voxels), bool), colours, spread, n_views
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
        A :class:`PhotoVolume` of the coloured voxels (occupancy) and their colours; its ``report`` holds the bound
        used (given, or from :func:`choose_threshold`) and the collapse guard's notes (no passes).

    Raises:
        InputError: bad options; a collapse (:func:`space_carving`'s guard, silhouettes only: the result is a
            shell) with a given bound, or with the automatic one after :data:`MAX_BACK_OFFS` back-offs.
    """
    cameras, grid = check_cameras(cameras, "voxel colouring"), require_grid(grid)
    options = make_options(ConsistencyOptions, consistency, "voxel_coloring")
    options.validate(len(cameras))
    check_callback(progress, "progress")
    direction = separating_direction(cameras, grid)
    candidates = _initial_occupancy(cameras, masks, grid, backend, device)
    sweeper = _Sweeper(cameras, images, grid, options, backend, device, masks)
    report, given = _bound_report(options, sweeper, candidates, grid)
    options = options.with_bound(report.bound)
    mask_stack = None if masks is None else stack_silhouettes(cameras, masks, what="voxel colouring") != 0
    start_iou = None if masks is None else float(silhouette_iou(cameras, mask_stack, candidates, grid).mean())
    flat, layers = sweep_layers(candidates, direction)

    def colour(options: ConsistencyOptions):
        sweeper.options = options
        volume = _colour_sweep(sweeper, flat, layers, grid, len(cameras), progress)
        # the colouring is a shell: the share of the start it keeps says nothing, its silhouettes do
        return volume, _collapse(volume.occupancy, candidates, start_iou, cameras, mask_stack, grid, False, given)

    volume, _ = _guarded(colour, options, given, report, "voxel colouring", _advice(options))
    return PhotoVolume(grid, volume.occupancy, volume.colors, volume.score, report=report, hidden=volume.hidden)


def _bound_report(options: ConsistencyOptions, sweeper: _Sweeper, start: np.ndarray, grid: VoxelGrid):
    """(report with the bound and its source, whether the user gave it): the given bound, or
    :func:`choose_threshold` on the start volume's surface."""
    report = CarvingReport(test=options.test)
    given = options.bound is not None
    if given:
        report.bound, report.bound_source = float(options.bound), "given"
    else:
        report.bound, report.bound_source = choose_threshold(_start_statistic(sweeper, start, grid), options.test)
    unit = "" if options.test == "ncc" else " levels"
    name = "min_ncc" if options.test == "ncc" else "threshold"
    report.notes.append(f"{name} {report.bound:.3g}{unit}, from {report.bound_source}")
    return report, given


def _colour_sweep(sweeper: _Sweeper, flat, layers, grid: VoxelGrid, n_views: int, progress) -> Volume:
    """Voxel colouring's one sweep over the candidates' layers (:func:`sweep_layers`) with ``sweeper.options``."""
    sweeper.reset()
    occupancy = np.zeros(grid.shape, bool)
    hidden = np.zeros(grid.shape, bool)
    colors = np.zeros((*grid.shape, 3), np.uint8)
    score = np.full(grid.shape, np.nan, np.float32)
    all_views = np.ones(n_views, np.uint8)
    for index, members in enumerate(layers):
        if progress is not None:
            progress(index, len(layers))
        layer = flat[members]
        voxels = np.stack(np.unravel_index(layer, grid.shape), axis=1).astype(np.int32)
        consistent, layer_colors, spread, n_views_seen = sweeper.layer(voxels, all_views)
        coloured = consistent & (n_views_seen >= 1)  # a voxel no view sees stays empty (it is hidden, not coloured)
        kept = layer[coloured]
        occupancy.reshape(-1)[kept] = True
        colors.reshape(-1, 3)[kept] = layer_colors[coloured]
        score.reshape(-1)[kept] = spread[coloured]
        hidden.reshape(-1)[layer[n_views_seen == 0]] = True
        sweeper.occlude(voxels[coloured], all_views)
    volume = Volume(grid, occupancy, colors, score)
    volume.hidden = hidden
    return volume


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
# space carving from a hull (masks or initial) that removes more than this share of it has collapsed (the guard)
MAX_CARVED_SHARE = 0.95


# the threshold rule needs this many judged start-surface voxels; with fewer the distribution says nothing
MIN_SAMPLES = 50
# the fallback bounds when too few voxels are judged (the old fixed defaults)
FALLBACK_BOUND = {"spread": 18.0, "noise": 18.0, "ncc": 0.4}
# a result whose projections cover the masks with a mean IoU below this share of the start volume's has collapsed
# (a fair result, dinoSparseRing at 40^3 with threshold 45 among real shadows, keeps 0.82 of it; one voxel ~0): a
# given bound then raises
MIN_SILHOUETTE_IOU_SHARE = 0.7
# an automatic bound must keep this share, else it is relaxed: the object projects onto its silhouettes, so a result
# below it has carved matter they show. Measured at 64^3: the synthetic scenes' carving and colouring keep
# 0.999-1.09 of the hull's; the Middlebury rings' hand-picked threshold 60 keeps 0.973 (temple) and 0.955 (dino),
# while the automatic bounds stopped at 0.905 (47.2) and 0.913 (54.1) under the collapse bound alone
AUTOMATIC_SILHOUETTE_IOU_SHARE = 0.95
# an automatic bound that collapses is relaxed by this factor (NCC: 1 - min_ncc shrinks by it) at most this often
BACK_OFF_FACTOR, MAX_BACK_OFFS = 1.25, 4


def otsu_split(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold (1979) of ``values`` (N,): the cut of a ``bins``-bin histogram that maximises the
    between-class variance."""
    counts, edges = np.histogram(values, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    weight = np.cumsum(counts)[:-1].astype(np.float64)
    total = weight[-1] + counts[-1]
    mass = np.cumsum(counts * centres)[:-1]
    mean_low = mass / np.maximum(weight, 1)
    mean_high = (mass[-1] + counts[-1] * centres[-1] - mass) / np.maximum(total - weight, 1)
    between = weight * (total - weight) * (mean_low - mean_high) ** 2
    return float(edges[1:-1][int(np.argmax(between))])


def choose_threshold(statistic: np.ndarray, test: str) -> tuple[float, str]:
    """The consistency bound from the start volume's surface, and the evidence as one line.

    ``statistic`` (N,) holds, for every surface voxel of the start volume that ``min_views`` views judged (in the
    six sweeps of carving, without carving), the test's statistic (:meth:`ConsistencyOptions.statistic`). That
    surface is a mixture: where the hull touches the object (rims, convex parts: the majority) the voxels are
    consistent; over concavities the silhouettes cannot show they are empty and inconsistent. Otsu's split
    (Otsu 1979) separates the two classes; the bound is then placed at the *lower* edge of the inconsistent
    class, its mean minus one standard deviation (never inside the consistent class: at least the split), because
    the two errors cost differently: a true-surface voxel carved by mistake opens a hole that the next passes
    widen into the solid (the collapse of issue 15), while an empty voxel kept by mistake costs one voxel. On
    the textured test scenes (tests/test_photo_defaults.py) this lands where the hand-found optimum lay
    (24-28 levels for a full-contrast scene with noise 3, 8-12 for 40 % contrast), where the old fixed 18
    collapsed the first and kept the concavity of the second. For "ncc" the same rule is mirrored (low
    correlation is the inconsistent class): the upper edge of the low class, its mean plus one deviation, at most
    the split. With fewer than :data:`MIN_SAMPLES` judged voxels the fallback :data:`FALLBACK_BOUND` is used.

    Returns:
        (bound, evidence): levels for "spread" / "noise", a correlation for "ncc".
    """
    values = np.asarray(statistic, np.float64)
    values = values[np.isfinite(values)]
    if len(values) < MIN_SAMPLES or np.ptp(values) == 0:
        bound = FALLBACK_BOUND[test]
        return bound, f"the fallback: {len(values)} start-surface voxels judged (the rule needs {MIN_SAMPLES})"
    split = otsu_split(values)
    if test == "ncc":
        low = values[values < split]
        bound = float(np.clip(min(split, low.mean() + low.std()), -1.0, 1.0))
        return bound, (
            f"the NCC of {len(values)} start-surface voxels: Otsu split {split:.3f}, the low-correlation class "
            f"({len(low)} voxels) mean {low.mean():.3f} + sd {low.std():.3f}"
        )
    high = values[values > split]
    bound = float(np.clip(max(split, high.mean() - high.std()), 1e-3, 255.0))
    name = "colour spreads" if test == "spread" else "colour spreads less the noise allowance"
    return bound, (
        f"the {name} of {len(values)} start-surface voxels: Otsu split {split:.1f}, the inconsistent class "
        f"({len(high)} voxels, {len(high) / len(values):.0%}) mean {high.mean():.1f} - sd {high.std():.1f}"
    )


def _start_statistic(sweeper: _Sweeper, occupancy: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(N,) the test's statistic of the start volume's surface voxels judged by ``min_views`` views (six sweeps
    with carving's visibility, nothing carved; each voxel from the sweep that saw it from the most views)."""
    record = _ColourRecord(grid)
    options, sweeper.options = sweeper.options, replace(sweeper.options, threshold=None, min_ncc=None)
    try:
        for direction in SWEEPS:
            _carving_pass(sweeper, occupancy, record, grid, direction, carve=False)
    finally:
        sweeper.options = options
    judged = occupancy & (record.views >= options.min_views)
    return record.score[judged]


def projected_masks(
    cameras: Sequence[Camera], occupancy: np.ndarray, grid: VoxelGrid, sizes: Sequence[tuple[int, int]]
) -> list[np.ndarray]:
    """Each view's (H, W) bool projection of the volume (the union of its surface voxels' footprints, as the
    kernels round them); ``sizes``: (height, width) per view."""
    from .kernels.numpy.photo import footprints

    surface = occupancy & ~_eroded(occupancy)
    voxels = np.argwhere(surface).astype(np.int32)
    Q = index_projections(cameras, grid)
    projections = []
    for view, (height, width) in enumerate(sizes):
        r0, c0, r1, c1, valid = footprints(Q[view], voxels, height, width)
        cover = np.zeros((height + 1, width + 1), np.int32)  # rectangles painted by a 2-D difference array
        for rows, cols, sign in ((r0, c0, 1), (r0, c1 + 1, -1), (r1 + 1, c0, -1), (r1 + 1, c1 + 1, 1)):
            np.add.at(cover, (rows[valid], cols[valid]), sign)
        projections.append(np.cumsum(np.cumsum(cover, axis=0), axis=1)[:height, :width] > 0)
    return projections


def silhouette_iou(cameras: Sequence[Camera], masks: np.ndarray, occupancy: np.ndarray, grid: VoxelGrid):
    """(V,) IoU of each mask (H, W) with the volume's projection (:func:`projected_masks`)."""
    result = np.zeros(len(cameras))
    projections = projected_masks(cameras, occupancy, grid, [mask.shape for mask in masks])
    for view, (mask, projected) in enumerate(zip(masks, projections, strict=True)):
        union = np.count_nonzero(projected | mask)
        result[view] = np.count_nonzero(projected & mask) / union if union else 1.0
    return result


def _eroded(occupancy: np.ndarray) -> np.ndarray:
    from scipy.ndimage import binary_erosion

    return binary_erosion(occupancy, border_value=0)


def _collapse(occupancy, start, start_iou, cameras, masks, grid, share_guard: bool, given: bool) -> str | None:
    """Why ``occupancy`` (from ``start``) is a collapse, or None: it keeps fewer than 8 voxels; it removed more
    than :data:`MAX_CARVED_SHARE` of a hull start (``share_guard``); its silhouettes' mean IoU with the masks fell
    below :data:`MIN_SILHOUETTE_IOU_SHARE` (a ``given`` bound) or :data:`AUTOMATIC_SILHOUETTE_IOU_SHARE` (an
    automatic one) of the start's (``start_iou``, with masks)."""
    left, total = int(np.count_nonzero(occupancy)), int(np.count_nonzero(start))
    if left < 8:
        return f"{left} voxels left of the {total} starting voxels"
    if share_guard and left < (1 - MAX_CARVED_SHARE) * total:
        return (
            f"removed {1 - left / total:.1%} of the {total} starting voxels ({left} left), more than "
            f"{MAX_CARVED_SHARE:.0%}"
        )
    if masks is not None and start_iou is not None:
        iou = float(silhouette_iou(cameras, masks, occupancy, grid).mean())
        share = MIN_SILHOUETTE_IOU_SHARE if given else AUTOMATIC_SILHOUETTE_IOU_SHARE
        if iou < share * start_iou:
            return (
                f"its projections match the masks with mean IoU {iou:.3f}, below {share:.0%} of the start volume's "
                f"{start_iou:.3f}"
            )
    return None


def _relaxed(options: ConsistencyOptions) -> ConsistencyOptions:
    """The bound one back-off step looser: threshold times :data:`BACK_OFF_FACTOR`, or 1 - min_ncc divided by it."""
    if options.test == "ncc":
        return options.with_bound(1 - (1 - options.min_ncc) * BACK_OFF_FACTOR)
    return options.with_bound(min(options.threshold * BACK_OFF_FACTOR, 255.0))


def _advice(options: ConsistencyOptions) -> str:
    if options.test == "ncc":
        return "lower --min-ncc (min_ncc), or leave it out to choose it from the images"
    return "raise --threshold (threshold), or leave it out to choose it from the images"


def _describe(options: ConsistencyOptions) -> str:
    return f"min_ncc {options.min_ncc:.3f}" if options.test == "ncc" else f"threshold {options.threshold:.1f} levels"


def _guarded(run, options: ConsistencyOptions, given: bool, report: CarvingReport, what: str, advice: str):
    """``run(options)`` -> (result, reason or None), with the collapse guard: a collapsed result of an automatic
    bound is redone with the bound relaxed (:func:`_relaxed`, at most :data:`MAX_BACK_OFFS` times, each noted in
    ``report``); a collapse of a given bound, or of the last relaxed one, raises InputError with ``advice``."""
    for attempt in range(MAX_BACK_OFFS + 1):
        result, reason = run(options)
        report.bound = options.bound
        if reason is None:
            return result, options
        if given or attempt == MAX_BACK_OFFS:
            source = "given" if given else f"chosen from the data and relaxed {attempt} times"
            raise InputError(
                f"{what} collapsed: {reason}, with {_describe(options)} ({source}); the images do not agree at this "
                f"bound: {advice}"
            )
        looser = _relaxed(options)
        report.notes.append(
            f"{what} with {_describe(options)} collapsed ({reason}): backing off to {_describe(looser)}"
        )
        options = looser
    raise AssertionError("unreachable")


@dataclass
class PhotoVolume(Volume):
    """A :class:`Volume` from voxel colouring or space carving, with the run's :class:`CarvingReport` (the bound
    used and where it came from). :meth:`save` writes the report's choices into the same ``.npz`` (key
    ``photo_choices``: a JSON string; :meth:`Volume.load` ignores it), in its one atomic write."""

    report: CarvingReport | None = None
    hidden: np.ndarray | None = None  # voxel colouring: candidates no view saw past the coloured ones (the inside)

    def enclosed(self) -> np.ndarray:
        """The occupancy plus, for voxel colouring, the start volume's voxels that no view sees past the coloured
        ones (the inside behind the coloured shell: its surface, not the shell's two walls)."""
        return self.occupancy if self.hidden is None else self.occupancy | self.hidden

    def _extra_arrays(self) -> dict[str, np.ndarray]:
        return {} if self.report is None else {"photo_choices": choices_entry(self.report.choices)}


def load_choices(path) -> dict:
    """The photo-consistency choices stored in a grid ``.npz`` by :meth:`PhotoVolume.save` ({} when none)."""
    return stored_choices(path, "photo_choices")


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

    The bound (``threshold``, or ``min_ncc`` for the "ncc" test) is the user's when given, else chosen from the
    images by :func:`choose_threshold`; ``report.notes`` says which, with the evidence.

    Collapse guard: a result that keeps fewer than 8 voxels, removes more than :data:`MAX_CARVED_SHARE` of a hull
    start (``masks`` or ``initial``), or whose projections match the masks with a mean IoU below a share of the
    start volume's (:func:`silhouette_iou`) is never returned: with the automatic bound (share
    :data:`AUTOMATIC_SILHOUETTE_IOU_SHARE`) the carving is redone with the bound relaxed by :data:`BACK_OFF_FACTOR`
    (noted in the report, at most :data:`MAX_BACK_OFFS` times); with a given bound (share
    :data:`MIN_SILHOUETTE_IOU_SHARE`, a collapse) it raises.

    Returns:
        (photo hull :class:`PhotoVolume` with colours, :class:`CarvingReport`: the passes of the run returned, the
        bound used and where it came from).

    Raises:
        InputError: bad options; a run that judged no voxel (no sweep saw one from ``min_views`` views behind its
        plane); a collapse (above) with a given bound, or with the automatic one after every back-off.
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
    report, given = _bound_report(options, sweeper, occupancy, grid)
    options = options.with_bound(report.bound)
    mask_stack = None if masks is None else stack_silhouettes(cameras, masks, what="space carving") != 0
    start_iou = None if masks is None else float(silhouette_iou(cameras, mask_stack, occupancy, grid).mean())
    hull_start = masks is not None or initial is not None

    def carve(options: ConsistencyOptions):
        sweeper.options = options
        carved, record = occupancy.copy(), _ColourRecord(grid)
        del report.passes[:]
        judged_in_all = 0
        for round_index in range(1, max_rounds + 1):
            carved_this_round = 0
            for direction in SWEEPS:
                tested, removed, judged = _carving_pass(sweeper, carved, record, grid, direction)
                judged_in_all += judged
                report.passes.append((round_index, direction, tested, removed))
                carved_this_round += removed
                if progress is not None:
                    progress(round_index, direction, tested, removed)
            if carved_this_round == 0:
                break
        if report.tested and judged_in_all == 0:
            raise InputError(
                f"space carving judged none of the {report.tested} voxels it tested: no sweep saw one from "
                f"min_views={options.min_views} views in its half-space (cameras behind the sweep plane), so the "
                "start volume would come back unchanged; lower --min-views (min_views), or add views"
            )
        reason = _collapse(carved, occupancy, start_iou, cameras, mask_stack, grid, hull_start, given)
        return (carved, record), reason

    (carved, record), _ = _guarded(carve, options, given, report, "space carving", _advice(options))
    return PhotoVolume(grid, carved, record.colors, record.score, report=report), report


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
    sweeper: _Sweeper,
    occupancy: np.ndarray,
    record: _ColourRecord,
    grid: VoxelGrid,
    direction: str,
    carve: bool = True,
) -> tuple[int, int, int]:
    """One plane sweep; updates ``occupancy`` (unless ``carve`` is False: then it only judges) and ``record`` in
    place; returns (voxels tested, voxels carved or that would be, voxels judged: seen by ``min_views`` active
    views)."""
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
            if carve:
                occupancy[tuple(bad.T)] = False
                record.update(surface[consistent], layer_colors[consistent], spread[consistent], n_views[consistent])
            else:  # the record keeps the test's statistic of each voxel (from the sweep that saw it most)
                record.update(surface, layer_colors, sweeper.statistic, sweeper.statistic_views)
        if active.any():
            remaining = np.argwhere(np.take(occupancy, index, axis=axis))
            if len(remaining):
                sweeper.occlude(np.insert(remaining, axis, index, axis=1).astype(np.int32), active)
    return tested, carved, judged
