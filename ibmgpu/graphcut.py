"""Volumetric graph cut (Vogiatzis, Torr & Cipolla 2005): the surface as a minimum cut between the visual hull and
an inner surface, weighted by photo-consistency, with a ballooning term.

The energy of a solid S inside the hull is ``E(S) = integral of rho over the surface of S - lambda * volume(S)``.
On the grid: the band is the hull voxels within ``offset`` of the hull surface (a Euclidean distance transform);
voxels outside the hull are tied to the source (outside), the hull voxels deeper than the band to the sink
(inside). Each 6-connected edge touching the band costs ``4/3 pi h^2 rho`` at its midpoint when it separates
inside from outside, and each band voxel left outside costs ``lambda h^3``. ``rho = 1 - exp(-tan^2(pi/4 (C - 1))
/ sigma^2)`` maps the mean pairwise NCC ``C`` of a voxel's tangent patch in the views that see it (visibility from
the hull: views within ``max_angle`` of the hull normal) to [0, 1]: 0 where the views agree. The minimum cut is
PyMaxflow's Boykov-Kolmogorov max-flow on the band's graph. Kernel contract: :mod:`ibmgpu.kernels.numpy.graphcut`.
An offset or balloon left None is chosen from the photo-consistency profile along the hull's inward normals
(:func:`choose_band`, the rule in its docstring); the choices and their evidence are logged and saved with the result
(:class:`GraphCutVolume`, ``.npz`` key ``graphcut_choices``).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from . import backends
from .camera import Camera
from .errors import InputError
from .grid import ChoicesVolume, Volume, VoxelGrid, require_volume
from .kernels.contract import GRAPHCUT_PATCH_RADIUS, neighbour_slices
from .memory import check_allocation
from .photo import projected_masks
from .views import (
    check_box_is_seen,
    check_callback,
    check_cameras,
    check_number,
    grey_image,
    index_projections,
    stack_images,
)

# bytes per voxel of the padded grid (distance, rho, three weights, masks) and per band voxel (PyMaxflow's node
# and its six half-edges, ids, capacities): the budget check before anything is allocated
GRID_BYTES_PER_VOXEL = 32
GRAPH_BYTES_PER_BAND_VOXEL = 240
# at sigma 1e-3 rho is already a step (0.46 at NCC 0.999, 1 below 0.995); smaller only nears 0 / 0 (sigma^2 = 0)
MIN_SIGMA = 1e-3
# beyond this rho is 0 for every NCC above -1 + 1e-6 (tan^2 / sigma^2 underflows): only an overflow would follow
MAX_SIGMA = 100.0
# below this share of band voxels with a photo-consistency score the cut is balloon against area alone: refused
MIN_SCORED_SHARE = 0.05
# the rule for an offset / balloon left to the data (see :func:`choose_band`)
SEARCH_SHARE = 0.9  # the photo-consistency profile is read down to this share of the hull's deepest voxel depth
PEAK_QUANTILE = 0.99  # of the confident columns' peak depths: the deepest true surface the band must hold
BAND_MARGIN = 2.0  # voxels below that depth (the peak's voxel rounding and the patch's blur), plus:
BAND_MARGIN_SHARE = 0.25  # of that depth (a concavity's deepest point is a small share of its columns)
CONFIDENT_RHO = 0.5  # a column's peak counts when its cost is below this (the views agree more than not)
BALLOON_SHARE = 0.2  # of the largest balloon that still lets a concave column give up its hull cap (median)
THIN_RADIUS = 2.0  # voxels: the thinnest part (radius) the balloon keeps against its surface's cost
CAPPED_BALLOON = 50.0  # the balloon's floor when the band reaches the core (the old default)
PEAK_TOLERANCE = 0.05  # a column's peak: its shallowest step within this cost of its best
GRAPH_CUT_STAGES = ("distance", "photo-consistency", "n-links", "max-flow")  # what ``progress`` reports
# the collapse guard: a cut's projections must match the hull's (median IoU over the views; the temple's old
# defaults 0.90, a band to its core 0.67), else an automatic balloon is raised by this factor, at most so often
MIN_PROJECTION_IOU = 0.85
BALLOON_RAISE = 2.0
MAX_BALLOON_RAISES = 4


@dataclass(frozen=True)
class GraphCutOptions:
    """Energy parameters.

    Attributes:
        offset: depth of the inner surface below the hull surface (world units; at least one voxel); None: from
            the data, deep enough to hold the deepest true surface the photo-consistency profile along the hull's
            inward normals shows (:func:`choose_band`; the old fixed rule was a quarter of the deepest voxel).
        balloon: lambda >= 0, the reward per unit volume, with lengths measured in units of the hull's size (the
            longest side of its occupied box), so it does not depend on the scene's scale or the resolution:
            against the area term a blob of radius r (same unit) with rho ~ 1 survives when r > 2 / lambda;
            0 gives the minimal surface. None: from the data (:func:`choose_band`): a share of the largest
            lambda that still lets the concave columns be carved, at least what keeps a part two voxels thin.
            (The old fixed default, 50, keeps the thin parts of the Middlebury rings.)
        sigma: sharpness of the NCC -> rho map (smaller: only near-perfect agreement is cheap); in
            [``MIN_SIGMA``, ``MAX_SIGMA``].
        max_angle_deg: a view sees a voxel when the direction to it is within this angle of the hull normal.
        max_pair_angle_deg: a voxel's score correlates its most frontal view with the views within this angle of
            it (as seen from the voxel): wide baselines do not correlate.
        patch_voxels: the correlation patch spans at least this many voxels (and at least 5 pixels).
        connectivity: 6 (the paper's) or 26 neighbours per voxel, the edges weighted by the Cauchy-Crofton formula
            (:func:`neighbourhood`): less metrication (blockiness) for 4.3x the edges.
    """

    offset: float | None = None
    balloon: float | None = None
    sigma: float = 0.5
    max_angle_deg: float = 60.0
    max_pair_angle_deg: float = 40.0
    patch_voxels: float = 2.0
    connectivity: int = 6

    def validate(self, grid: VoxelGrid | None = None) -> None:
        """Raise InputError for a bad field; ``offset`` is checked against the voxel size when ``grid`` is given."""
        if self.offset is not None:
            check_number(self.offset, "offset (a depth, world units, or None)", above=0)
            if grid is not None and self.offset < grid.voxel_size:
                raise InputError(f"offset must be at least one voxel ({grid.voxel_size:.4g}), got {self.offset}")
        if self.balloon is not None:
            check_number(self.balloon, "the ballooning term lambda", at_least=0)
        check_number(self.sigma, "sigma", at_least=MIN_SIGMA, at_most=MAX_SIGMA)
        check_number(self.max_angle_deg, "max_angle_deg", above=0, below=90, unit="degrees")
        check_number(self.max_pair_angle_deg, "max_pair_angle_deg", above=0, below=180, unit="degrees")
        connectivity = self.connectivity
        if (
            isinstance(connectivity, bool)
            or not isinstance(connectivity, int | np.integer)
            or connectivity not in (6, 26)
        ):
            raise InputError(f"connectivity must be 6 or 26, got {self.connectivity!r}")
        check_number(self.patch_voxels, "patch_voxels", at_least=0, unit="voxels")

    def kernel_arguments(self) -> tuple[float, float, float]:
        """(cos_max_angle, cos_pair_angle, min_spacing) of the ``photo_consistency`` kernels."""
        return (
            float(np.cos(np.radians(self.max_angle_deg))),
            float(np.cos(np.radians(self.max_pair_angle_deg))),
            self.patch_voxels / (2 * GRAPHCUT_PATCH_RADIUS),
        )


def view_arguments(cameras: Sequence[Camera], stack: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, ...]:
    """(Q, grey, centres, pixel_size) of the ``photo_consistency`` kernels on ``grid``: index projections (V, 3, 4),
    grey images (V, H, W), camera centres (V, 3) and one pixel at unit depth (V,), both in index units."""
    centres = grid.to_index_space(np.stack([camera.center for camera in cameras]))
    pixel_size = np.array([1.0 / (np.sqrt(camera.K[0, 0] * camera.K[1, 1]) * grid.voxel_size) for camera in cameras])
    grey = np.stack([grey_image(camera, stack[view], view) for view, camera in enumerate(cameras)])
    return index_projections(cameras, grid), grey, centres, pixel_size


@dataclass
class GraphCutResult:
    """The cut and the energy it minimised.

    Attributes:
        volume: the solid (sink side of the cut), on the hull's grid. flow: the max-flow value; cut_value: the
        energy of the returned solid recomputed from the weights (equal to the flow up to rounding).
        energy: the :class:`GraphCutEnergy` (on the padded grid). timings: seconds per stage, setup and solve.
        notes: the log lines: the band depth and balloon with their sources, and the warning when the cut is the
        hull unchanged.
    """

    volume: Volume
    flow: float
    cut_value: float
    energy_terms: GraphCutEnergy
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def band(self) -> np.ndarray:
        """(nx, ny, nz) bool: the free voxels, on the hull's grid."""
        return self.energy_terms.band[1:-1, 1:-1, 1:-1]

    @property
    def rho(self) -> np.ndarray:
        """(nx, ny, nz) float32 photo-consistency cost (1 off the band's neighbourhood), on the hull's grid."""
        return self.energy_terms.rho[1:-1, 1:-1, 1:-1]

    @property
    def offset(self) -> float:
        """The inner surface's depth used (world units)."""
        return self.energy_terms.offset

    @property
    def choices(self) -> dict:
        """What a repeat of the run needs (the ``.npz`` metadata): ``offset`` (world units), ``offset_voxels``,
        ``balloon`` and each one's source ("given", or the rule's evidence), and the notes."""
        return self.volume.choices

    def energy(self, occupancy: np.ndarray) -> float:
        """The energy of any solid (nx, ny, nz) bool whose band-free part matches the cut's (outside the hull
        empty, the inner part full): what the minimum cut minimised."""
        terms = self.energy_terms
        return cut_energy(np.pad(occupancy, 1), terms.weights, terms.offsets, terms.band, terms.balloon_per_voxel)


def inside_distance(occupancy: np.ndarray, *, backend: str = "auto", device: str = "cpu") -> np.ndarray:
    """(nx, ny, nz) float32 Euclidean distance (voxel units) from each occupied voxel's centre to the nearest
    unoccupied one's (0 outside); the grid's exterior counts as unoccupied."""
    name = backends.choose_backend(backend, device, "distance transform")
    distance_pass = backends.resolve("distance_pass", name, device)
    squared = np.zeros(tuple(n + 2 for n in occupancy.shape), np.float32)  # padded: the exterior is empty
    squared[1:-1, 1:-1, 1:-1][occupancy] = np.inf
    for axis in range(3):
        squared = distance_pass(squared, axis)
    return np.sqrt(squared[1:-1, 1:-1, 1:-1])


def consistency_cost(score: np.ndarray, sigma: float) -> np.ndarray:
    """rho in [0, 1] of mean NCC scores in [-1, 1]: 0 at perfect agreement, 1 at anticorrelation."""
    angle = np.pi / 4 * (np.clip(score.astype(np.float64), -1, 1) - 1)
    with np.errstate(over="ignore"):
        return (1 - np.exp(-(np.tan(np.maximum(angle, -np.pi / 2 + 1e-9)) ** 2) / sigma**2)).astype(np.float32)


@functools.cache
def neighbourhood(connectivity: int) -> tuple[np.ndarray, np.ndarray]:
    """Edge directions and their area weights for 6- or 26-connectivity.

    Returns offsets (K, 3) int32, one per edge direction (K = 3 or 13: half the neighbours), and per-direction
    factors (K,) float64 in units of h^2: by the Cauchy-Crofton formula (Boykov & Kolmogorov 2003) an edge of
    direction e_k stands for the lines within its share ``d_omega_k`` of the directions (the solid angle nearest to
    +-e_k, halved; sum 2 pi), so a cut surface's area is measured by weights ``2 d_omega_k / |e_k|``; for
    6-connectivity that is ``4/3 pi``, Vogiatzis et al.'s weight.
    """
    if connectivity not in (6, 26):
        raise InputError(f"connectivity must be 6 or 26, got {connectivity!r}")
    steps = [np.array(o) for o in np.ndindex(3, 3, 3)]
    offsets = [o - 1 for o in steps if (o - 1).any()]
    if connectivity == 6:
        offsets = [o for o in offsets if np.abs(o).sum() == 1]
    half = np.array([o for o in offsets if tuple(o) > (0, 0, 0)], np.int32)  # one of each +-pair
    directions = np.concatenate([half, -half]).astype(np.float64)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # the sphere's directions by nearest edge direction: a Fibonacci lattice, fine enough for 4 digits
    n = 400_000
    z = 1 - (2 * np.arange(n) + 1) / n
    phi = np.arange(n) * np.pi * (3 - np.sqrt(5))
    sphere = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    nearest = np.argmax(sphere @ directions.T, axis=1) % len(half)
    solid_angle = np.bincount(nearest, minlength=len(half)) / n * 2 * np.pi
    kind = np.abs(half).sum(axis=1)  # axis, face diagonal, body diagonal: equal by symmetry, so averaged
    solid_angle = np.array([solid_angle[kind == c].mean() for c in kind])
    return half, 2 * solid_angle / np.linalg.norm(half, axis=1)


def cut_energy(
    inside: np.ndarray, weights: np.ndarray, offsets: np.ndarray, band: np.ndarray, balloon_per_voxel: float
) -> float:
    """Energy of a solid: the weights (K, ...) of the edges (directions ``offsets`` (K, 3)) that touch the band
    and separate inside from outside, plus ``balloon_per_voxel`` per band voxel left outside."""
    energy = 0.0
    for k, offset in enumerate(offsets):
        here, there = neighbour_slices(inside.shape, offset)
        cut = (inside[here] != inside[there]) & (band[here] | band[there])
        energy += float(weights[k][here][cut].astype(np.float64).sum())
    return energy + balloon_per_voxel * float(np.count_nonzero(band & ~inside))


def minimum_cut(energy: GraphCutEnergy) -> tuple[np.ndarray, float]:
    """The minimum cut of the band's graph (PyMaxflow's Boykov-Kolmogorov max-flow): the solid (padded grid,
    bool: the sink's side) and the flow."""
    import maxflow

    band, inner = energy.band, energy.inner
    n_band = int(np.count_nonzero(band))
    ids = np.full(band.shape, -1, np.int64)
    ids[band] = np.arange(n_band)
    source_caps = np.zeros(n_band)
    sink_caps = np.full(n_band, energy.balloon_per_voxel)
    graph = maxflow.Graph[float](n_band, len(energy.offsets) * n_band)
    graph.add_nodes(n_band)
    outside = ~(band | inner)
    for k, offset in enumerate(energy.offsets):
        here, there = neighbour_slices(band.shape, offset)
        w = energy.weights[k][here].astype(np.float64)
        a_band, b_band = band[here], band[there]
        a_ids, b_ids = ids[here], ids[there]
        both = a_band & b_band
        graph.add_edges(a_ids[both], b_ids[both], w[both], w[both])
        # an edge to a fixed voxel becomes a terminal link of the free one: cut when their labels differ
        for free, free_ids, fixed in ((a_band, a_ids, there), (b_band, b_ids, here)):
            to_outside = free & outside[fixed]
            np.add.at(source_caps, free_ids[to_outside], w[to_outside])
            to_inner = free & inner[fixed]
            np.add.at(sink_caps, free_ids[to_inner], w[to_inner])
    graph.add_grid_tedges(np.arange(n_band), source_caps, sink_caps)
    flow = graph.maxflow()
    inside = inner.copy()
    inside[band] = graph.get_grid_segments(np.arange(n_band))  # True: the sink's side
    return inside, float(flow)


@dataclass
class GraphCutEnergy:
    """The graph's weights, on the hull's grid padded by one empty voxel all round (so the grid's exterior is
    outside and every band voxel has its six edges).

    Attributes:
        band: (nx + 2, ny + 2, nz + 2) bool, the free voxels; inner: the hull voxels deeper than the band (tied to
        the inside). rho: float32 photo-consistency cost (1 off the band's neighbourhood). weights: (K, ...)
        float32 n-link weights, the edge from each voxel to its neighbour at ``offsets[k]`` ((K, 3), see
        :func:`neighbourhood`). balloon_per_voxel: lambda h^3 / size.
        offset: the inner surface's depth used (world units). timings: seconds per setup stage. choices: the
        offset and balloon used and where each came from ("given" or the rule's evidence, :func:`choose_band`).
    """

    band: np.ndarray
    inner: np.ndarray
    rho: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    balloon_per_voxel: float
    offset: float
    timings: dict[str, float] = field(default_factory=dict)
    choices: dict = field(default_factory=dict)


class _Stages:
    """Times named stages and reports each one as it starts."""

    def __init__(self, progress: Callable[[str], None] | None, timings: dict[str, float]):
        self.progress, self.timings = progress, timings

    def __call__(self, label: str):
        if self.progress is not None:
            self.progress(label)
        self.label, self.started = label, time.perf_counter()
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        # a stage entered twice (the profile's scores, then the band's rest) counts its time once, summed
        self.timings[self.label] = self.timings.get(self.label, 0.0) + time.perf_counter() - self.started


@dataclass(frozen=True)
class BandChoice:
    """The band depth and balloon :func:`choose_band` read from the data.

    Attributes:
        offset_voxels: the inner surface's depth (voxels). balloon: lambda (scale-free, as
        :attr:`GraphCutOptions.balloon`). offset_source, balloon_source: the evidence, in words.
        peak_depths: (C,) float32 depth (voxels) of the best photo-consistency along each confident column.
    """

    offset_voxels: float
    balloon: float
    offset_source: str
    balloon_source: str
    peak_depths: np.ndarray


def inward_columns(occupancy: np.ndarray, distance: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The hull's inward-normal columns: (C, T) int64 flat voxel indices of the steps ``t = 0, 1, .. T - 1`` voxels
    from each surface voxel (distance < 1.5) along minus the distance gradient, and (C, T) bool, the steps still
    in the hull and no deeper than ``depth`` (voxels; a column ends at its first step that is not)."""
    surface = np.argwhere(occupancy & (distance < 1.5))
    gradient = np.stack([g[tuple(surface.T)] for g in np.gradient(distance.astype(np.float64))], axis=1)
    length = np.linalg.norm(gradient, axis=1)
    keep = length > 1e-6
    surface, inward = surface[keep], gradient[keep] / length[keep, None]
    steps = np.arange(int(np.ceil(depth)) + 1, dtype=np.float64)
    points = surface[:, None, :] + 0.5 + inward[:, None, :] * steps[None, :, None]
    voxels = np.clip(np.floor(points).astype(np.int64), 0, np.array(occupancy.shape) - 1)
    flat = np.ravel_multi_index(tuple(np.moveaxis(voxels, -1, 0)), occupancy.shape)
    inside = occupancy.ravel()[flat] & (distance.ravel()[flat] <= depth)
    return flat, np.logical_and.accumulate(inside, axis=1)


def choose_band(
    scores: np.ndarray,
    occupancy: np.ndarray,
    distance: np.ndarray,
    options: GraphCutOptions,
    *,
    deepest: float,
    size_voxels: float,
) -> BandChoice:
    """The band depth and balloon from the photo-consistency profile along the hull's inward normals.

    The rule. Every surface voxel of the hull starts a column along its inward normal (:func:`inward_columns`),
    read down to ``SEARCH_SHARE`` of the hull's deepest voxel; along a column the true surface is where the views
    agree best, so a column's *peak* is its shallowest step within ``PEAK_TOLERANCE`` of its least cost rho (the
    shallowest, since rho stays low a few voxels off a surface), and the column is *confident* when that least
    cost is below ``CONFIDENT_RHO``. Band depth: the ``PEAK_QUANTILE`` quantile D of the confident peaks'
    depths (distance-transform depth, voxels) plus ``BAND_MARGIN + BAND_MARGIN_SHARE * D`` voxels, at most the
    deepest voxel less one. A quantile, not a share of the hull, because a concavity is a small share of the
    hull's columns (2-9 % in the tests' scenes) and no fixed share of the depth fits every scene.
    Balloon: a column of cross-section h^2 whose peak lies d voxels deep gives up the hull's cap (cost ~2 pi
    rho_cap h^2: the Crofton measure of a unit area, averaged over directions) for its floor (2 pi rho_peak h^2)
    at the price of d voxels of balloon, lambda h^3 / size each: it is carved only while ``lambda < 2 pi
    (rho_cap - rho_peak) size / (d h)``. The balloon is ``BALLOON_SHARE`` of the median of that bound over the
    confident columns that peak deeper than ``1 + BAND_MARGIN`` voxels with a costlier cap (when none does: the
    bound at depth D with contrast 1 - the peaks' median cost). The share is small because the column model
    ignores the concavity's walls and rim and the hull's own overshoot of flat faces, which a smaller balloon also
    lets the cut shave (measured: lambda 3-6 carves the tests' dimples, 12 keeps most of them). It is at least
    ``4 pi rho_s size / THIN_RADIUS`` (rho_s the peaks' median cost): a cylinder of that radius (voxels) whose
    surface costs rho_s pays more balloon than area when cut away, so thin parts survive.

    Args:
        scores: (nx, ny, nz) float32 NCC scores (NaN where not computed), on the padded grid. occupancy: the
            hull, bool, same shape. distance: its inside distance (voxels). options: sigma maps scores to rho.
        deepest: the hull's deepest voxel (voxels). size_voxels: the hull's size (longest side) in voxels.
    """
    search = max(SEARCH_SHARE * deepest, 1.0)
    flat, inside = inward_columns(occupancy, distance, search)
    column_rho = consistency_cost(np.nan_to_num(scores.ravel()[flat], nan=-1.0), options.sigma)
    column_rho = np.where(inside, column_rho, np.inf)
    least = column_rho.min(axis=1)
    peak = np.argmax(column_rho <= least[:, None] + PEAK_TOLERANCE, axis=1)  # the shallowest near-best step
    rows = np.arange(len(flat))
    peak_rho, cap_rho = column_rho[rows, peak], column_rho[:, 0]
    peak_depth = distance.ravel()[flat[rows, peak]]
    confident = least < CONFIDENT_RHO
    n_columns, n_confident = len(flat), int(np.count_nonzero(confident))
    ceiling = max(deepest - 1.0, 1.0)
    if n_confident == 0:
        depth = 1.0
        offset = min(max(0.25 * deepest, 1.0), ceiling)
        offset_source = (
            f"no column of the hull's {n_columns} has a photo-consistent step (rho < {CONFIDENT_RHO:g}): a quarter "
            "of the hull's deepest voxel"
        )
    else:
        depth = max(float(np.quantile(peak_depth[confident], PEAK_QUANTILE)), 1.0)
        margin = BAND_MARGIN + BAND_MARGIN_SHARE * depth
        offset = min(depth + margin, ceiling)
        offset_source = (
            f"the {PEAK_QUANTILE:.0%} quantile ({depth:.1f} voxels) of the depths of best photo-consistency along "
            f"{n_confident} of the hull's {n_columns} inward normals, plus {margin:.1f} ({BAND_MARGIN:g} + "
            f"{BAND_MARGIN_SHARE:g} of it)"
            + (f", capped at the deepest voxel less one ({ceiling:.1f})" if offset < depth + margin else "")
        )
    deep = confident & (peak_depth > 1.0 + BAND_MARGIN) & (cap_rho > peak_rho)
    if np.count_nonzero(deep) > 0:
        bounds = 2 * np.pi * (cap_rho[deep] - peak_rho[deep]) * size_voxels / peak_depth[deep]
        bound = float(np.median(bounds))
        bound_source = (
            f"the median bound over the {int(deep.sum())} columns whose best step lies deeper than the margin"
        )
    else:
        contrast = max(1.0 - (float(np.median(peak_rho[confident])) if n_confident else 0.0), 0.05)
        bound = 2 * np.pi * contrast * size_voxels / depth
        bound_source = f"no column peaks deeper than the margin: the bound at the band's depth, contrast {contrast:.2f}"
    surface_rho = float(np.median(peak_rho[confident])) if n_confident else 1.0
    thin = 4 * np.pi * surface_rho * size_voxels / THIN_RADIUS
    balloon = max(BALLOON_SHARE * bound, thin)
    capped = n_confident > 0 and offset < depth + margin
    if capped and balloon < CAPPED_BALLOON:
        # the band reaches the hull's core: no inner surface anchors the cut and the balloon alone holds its parts
        # (measured on the Middlebury rings: 13 keeps 2-17 % of the hull, 50 their thin parts)
        balloon = CAPPED_BALLOON
        thin_note = f"; the band is capped, so at least {CAPPED_BALLOON:g}"
    else:
        thin_note = ""
    balloon_source = (
        f"{BALLOON_SHARE:g} x {bound:.3g} ({bound_source}), at least {thin:.3g} (a part {THIN_RADIUS:g} voxels thin "
        f"with the surface's median cost {surface_rho:.3f} survives){thin_note}"
    )
    return BandChoice(float(offset), float(balloon), offset_source, balloon_source, peak_depth[confident])


def graph_cut_energy(
    cameras: Sequence[Camera],
    images,
    hull: Volume,
    options: GraphCutOptions,
    *,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
) -> GraphCutEnergy:
    """The energy's setup: the band from the hull's distance transform, rho per voxel, the n-link weights.

    Raises:
        ValueError: bad options, an empty hull, an offset as thick as the hull; MemoryBudgetError.
    """
    cameras, hull = check_cameras(cameras, "the graph cut"), require_volume(hull, "hull")
    if not isinstance(options, GraphCutOptions):
        raise InputError(f"options must be an ibmgpu.GraphCutOptions, got {type(options).__name__}")
    options.validate(hull.grid)
    check_callback(progress, "progress")
    if hull.n_occupied == 0:
        raise InputError("the visual hull is empty: nothing to cut")
    stack = stack_images(cameras, images, what="the graph cut")
    check_box_is_seen(cameras, hull.grid)
    h = hull.grid.voxel_size
    grid = hull.grid.padded(1)  # the exterior is outside and every band voxel has its six edges
    check_allocation(
        grid.n_voxels * GRID_BYTES_PER_VOXEL, f"graph-cut energy arrays on a {'x'.join(map(str, hull.grid.shape))} grid"
    )
    occupancy = np.pad(hull.occupancy, 1)
    name = backends.choose_backend(backend, device, "graph-cut setup")
    timings: dict[str, float] = {}
    stage = _Stages(progress, timings)

    with stage("distance"):
        distance = inside_distance(occupancy, backend=name, device=device)
    deepest = float(distance.max())
    lo, hi = hull.occupied_bbox()
    size = float(np.max(np.subtract(hi, lo)))  # lengths in units of the hull's size: lambda is scale-free
    kernel = backends.resolve("photo_consistency", name, device)
    views = view_arguments(cameras, stack, grid)
    scores = np.full(grid.shape, np.nan, np.float32)  # the NCC score where computed
    used_views = np.zeros(grid.shape, np.int32)

    def score_voxels(mask: np.ndarray) -> None:
        todo = mask & np.isnan(scores)
        if todo.any():
            check_allocation(int(np.count_nonzero(todo)) * 16, f"photo-consistency of {int(todo.sum())} voxels")
            score, used = kernel(*views, distance, _voxel_list(todo), *options.kernel_arguments())
            scores[todo], used_views[todo] = score, used

    choice = None
    if options.offset is None or options.balloon is None:
        with stage("photo-consistency"):
            search = max(SEARCH_SHARE * deepest, 1.0)
            score_voxels(_dilate(occupancy & (distance <= search)))
            choice = choose_band(scores, occupancy, distance, options, deepest=deepest, size_voxels=size / h)
    offset = choice.offset_voxels if options.offset is None else options.offset / h
    balloon = choice.balloon if options.balloon is None else float(options.balloon)
    if deepest <= offset:
        raise InputError(
            f"the offset ({offset * h:.4g}, {offset:.1f} voxels) is as thick as the hull "
            f"(its deepest voxel is {deepest * h:.4g} below the surface): nothing would stay inside"
        )
    band = occupancy & (distance <= offset)
    n_band = int(np.count_nonzero(band))
    check_allocation(n_band * GRAPH_BYTES_PER_BAND_VOXEL, f"graph of {n_band} band voxels")

    with stage("photo-consistency"):
        near_band = _dilate(band)
        score_voxels(near_band)
        _check_evidence(used_views[band], cameras, hull, options)
        rho = np.ones(grid.shape, np.float32)
        rho[near_band] = consistency_cost(scores[near_band], options.sigma)

    with stage("n-links"):
        offsets, factors = neighbourhood(options.connectivity)
        weights = backends.resolve("edge_weights", name, device)(rho, offsets, factors * h**2)
    # E = sum rho dA - (lambda / size) dV
    balloon_per_voxel = balloon / size * h**3
    choices = {
        "offset": offset * h,
        "offset_voxels": offset,
        "offset_source": "given" if options.offset is not None else choice.offset_source,
        "balloon": balloon,
        "balloon_source": "given" if options.balloon is not None else choice.balloon_source,
    }
    return GraphCutEnergy(
        band, occupancy & ~band, rho, weights, offsets, balloon_per_voxel, offset * h, timings, choices
    )


class GraphCutVolume(ChoicesVolume):
    """A :class:`ibmgpu.grid.ChoicesVolume` from the graph cut: the run's offset and balloon, each with its source
    (key ``graphcut_choices``; :func:`load_choices` reads them)."""

    CHOICES_KEY: ClassVar[str] = "graphcut_choices"


load_choices = GraphCutVolume.load_choices


def volumetric_graph_cut(
    cameras: Sequence[Camera],
    images,
    hull: Volume,
    options: GraphCutOptions,
    *,
    log: Callable[[str], None] | None = None,
    **setup,
) -> GraphCutResult:
    """The minimum-energy solid between the hull and its inner offset surface: :func:`graph_cut_energy`, then
    :func:`minimum_cut`.

    Args:
        cameras, images: V calibrated RGB views (one size). hull: the visual hull (e.g. :func:`visual_hull`).
        options: see :class:`GraphCutOptions`; an offset or balloon left None is chosen from the data
            (:func:`choose_band`). log: receives the choices (``band depth 7.5 voxels, from ...``) and a warning
            (starting "warning:") when the cut returns the hull unchanged; the same lines are in ``result.notes``
            and the choices in ``result.volume.choices`` (saved with the ``.npz``).
        setup: ``backend``, ``device`` and ``progress`` (called with each stage's name,
            :data:`GRAPH_CUT_STAGES`, as it starts), as for :func:`graph_cut_energy`.

    Raises:
        ValueError: bad options, an empty hull, an offset as thick as the hull; MemoryBudgetError.
    """
    energy = graph_cut_energy(cameras, images, hull, options, **setup)
    timings = dict(energy.timings)
    with _Stages(setup.get("progress"), timings)("max-flow"):
        inside, flow = minimum_cut(energy)
    crop = (slice(1, -1),) * 3
    choices, h = dict(energy.choices), hull.grid.voxel_size
    notes = [
        f"band depth {choices['offset_voxels']:.1f} voxels ({choices['offset']:.4g}), from {choices['offset_source']}",
        f"balloon {choices['balloon']:.3g}, from {choices['balloon_source']}",
    ]
    # the collapse guard: the object projects onto its silhouettes, and so does the hull; a cut whose projections
    # lost part of the hull's has cut away what the silhouettes show is there (a band that reaches the core with
    # nothing inside to anchor it: Middlebury's temple, 0.67). An automatic balloon is raised until it holds.
    sizes = [np.shape(image)[:2] for image in images]
    hull_projections = projected_masks(cameras, hull.occupancy, hull.grid, sizes)
    for attempt in range(MAX_BALLOON_RAISES + 1):
        agreement = projection_agreement(cameras, hull_projections, inside[crop], hull.grid)
        if agreement >= MIN_PROJECTION_IOU:
            break
        lost = (
            f"the cut's projections match the hull's with median IoU {agreement:.3f}, below {MIN_PROJECTION_IOU}: "
            "it removed parts the silhouettes show"
        )
        if options.balloon is not None or attempt == MAX_BALLOON_RAISES:
            notes.append(f"warning: {lost}; a larger --lambda keeps them")
            break
        energy = replace(energy, balloon_per_voxel=energy.balloon_per_voxel * BALLOON_RAISE)
        choices["balloon"] *= BALLOON_RAISE
        choices["balloon_source"] += f", raised x{BALLOON_RAISE:g} by the collapse guard"
        notes.append(f"{lost}; balloon raised to {choices['balloon']:.3g}")
        with _Stages(setup.get("progress"), timings)("max-flow"):
            inside, flow = minimum_cut(energy)
    choices["projection_iou"] = round(float(agreement), 4)
    cut_value = cut_energy(inside, energy.weights, energy.offsets, energy.band, energy.balloon_per_voxel)
    occupancy = inside[crop]
    if np.array_equal(occupancy, hull.occupancy):
        notes.append(
            f"warning: the graph cut returned the visual hull unchanged (band {choices['offset'] / h:.1f} voxels, "
            f"balloon {choices['balloon']:.3g}): no concavity was found; a smaller --lambda or a deeper --offset "
            "lets the photo-consistency carve"
        )
    choices["notes"] = notes
    if log is not None:
        for note in notes:
            log(note)
    volume = GraphCutVolume(hull.grid, occupancy, score=energy.rho[crop], choices=choices)
    return GraphCutResult(volume, flow, cut_value, energy, timings, notes)


def projection_agreement(cameras, hull_projections, occupancy: np.ndarray, grid: VoxelGrid) -> float:
    """Median over the views of the IoU of the solid's projection with the hull's (1 for an empty pair)."""
    projections = projected_masks(cameras, occupancy, grid, [p.shape for p in hull_projections])
    ious = []
    for ours, hull in zip(projections, hull_projections, strict=True):
        union = np.count_nonzero(ours | hull)
        ious.append(np.count_nonzero(ours & hull) / union if union else 1.0)
    return float(np.median(ious))


def neighbour_angles(cameras: Sequence[Camera], target: np.ndarray) -> np.ndarray:
    """Each view's angle (degrees) to its nearest other view, as seen from ``target`` (a world point)."""
    directions = np.stack([np.asarray(camera.center, np.float64) - target for camera in cameras])
    directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-300)
    cosines = np.clip(directions @ directions.T, -1.0, 1.0)
    np.fill_diagonal(cosines, -1.0)
    return np.degrees(np.arccos(cosines.max(axis=1)))


def _check_evidence(used: np.ndarray, cameras: Sequence[Camera], hull: Volume, options: GraphCutOptions) -> None:
    """InputError when (almost) no band voxel got a photo-consistency score (``used``: partner views per band
    voxel): every rho would be the "no score" cost and the cut only the balloon against the area."""
    if used.size == 0:
        return
    share = float(np.count_nonzero(used > 0)) / used.size
    if share >= MIN_SCORED_SHARE:
        return
    lo, hi = hull.occupied_bbox()
    angles = neighbour_angles(cameras, (np.asarray(lo, np.float64) + np.asarray(hi, np.float64)) / 2)
    closest = float(np.median(angles)) if len(angles) > 1 else float("nan")
    if closest > options.max_pair_angle_deg:
        cause = (
            f"the views are too far apart for the pair angle: neighbouring views are about {closest:.0f} degrees "
            f"apart as seen from the hull, over max_pair_angle_deg {options.max_pair_angle_deg:g}; raise "
            f"--pair-angle (max_pair_angle_deg) above {closest:.0f}"
        )
    else:
        cause = (
            "no two views see the band's patches within the pair and view angles (or the images are flat there); "
            f"raise --pair-angle (max_pair_angle_deg, now {options.max_pair_angle_deg:g}) or max_angle_deg "
            f"(now {options.max_angle_deg:g}), or add views"
        )
    raise InputError(
        f"only {share:.1%} of the graph cut's {used.size} band voxels got a photo-consistency score, so the cut "
        f"would be the balloon against the area alone: {cause}"
    )


def _dilate(mask: np.ndarray) -> np.ndarray:
    """The mask and its 26-neighbours (every voxel an edge of the band can reach): the 3 x 3 x 3 cube as three
    one-axis dilations."""
    grown = mask
    for axis in range(3):
        here, there = neighbour_slices(mask.shape, np.eye(3, dtype=int)[axis])
        step = grown.copy()
        step[here] |= grown[there]
        step[there] |= grown[here]
        grown = step
    return grown


def _voxel_list(mask: np.ndarray) -> np.ndarray:
    """(N, 3) int32 indices of a mask's voxels (C order)."""
    indices = np.nonzero(mask)
    voxels = np.empty((len(indices[0]), 3), np.int32)
    for axis in range(3):
        voxels[:, axis] = indices[axis]
    return voxels
