"""Level-set surface evolution (Faugeras & Keriven 1998): a narrow-band signed distance phi on the voxel grid,
evolved by the gradient flow of a photo-consistency energy, from the visual hull (or any solid inside it, e.g. the
graph cut's) towards the surface where the views agree.

The energy of a solid S is ``E(S) = alpha * integral of rho over the surface of S + integral of rho over S``
(voxel units), with ``rho`` in [0, 1] the graph cut's photo-consistency cost (:func:`ibmgpu.graphcut.
graph_cut_energy`: the mean pairwise NCC of a voxel's tangent patch mapped to 0 where the views agree; computed
once from the hull, the same cost the graph cut minimises). The volume term carves inconsistent matter away at
speed rho (voxels per unit time), and stops where rho vanishes: on the true surface; the area term is Faugeras
& Keriven's weighted minimal surface, ``rho * kappa + grad rho . n``: it smooths (mean-curvature flow weighted
by rho) and pulls the surface into the cost's valley. The surface's normal speed is ``-(alpha (rho kappa + grad
rho . n) + rho)``; phi is stepped explicitly (upwind differences, a CFL-bounded step), kept between the hull and
the graph cut's inner surface (the hull contains the object; the band is where the cost was measured), and
reinitialised to a distance every few steps (Sussman's PDE with Russo & Smereka's fix). The mesh is marching cubes
of phi's zero level (sub-voxel). Kernel contract: :mod:`ibmgpu.kernels.numpy.levelset`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np

from . import backends
from .camera import Camera
from .errors import InputError
from .graphcut import (
    MIN_PROJECTION_IOU,
    GraphCutOptions,
    consistency_cost,
    graph_cut_energy,
    inside_distance,
    projection_agreement,
)
from .grid import ChoicesVolume, Volume, VoxelGrid, require_volume
from .memory import check_allocation
from .photo import otsu_split, projected_masks
from .views import check_callback, check_number

# the explicit step's stability: the hyperbolic terms (carving at speed rho, advection at alpha |grad rho|) move
# the front at most CFL voxels per step; the parabolic (curvature) term needs dt <= 1 / (2 d alpha rho) in d = 3
# dimensions (Osher & Fedkiw, ch. 4)
PARABOLIC_BOUND = 1.0 / 6.0
REDISTANCE_DT = 0.3  # voxels per iteration of the redistancing PDE (Godunov, 3-D: stable below 1 / sqrt(3))
SMOOTHING_WIDTH = 1.0  # voxels: the half-width of the smoothed delta / Heaviside of the logged energy
MAX_STEPS = 5000
LEVELSET_BYTES_PER_VOXEL = 40  # phi, rho, the two bounds, the step's output and the energy's float64 copies
LEVEL_SET_SIGMA = 0.1
LEVEL_SET_STAGES = ("distance", "photo-consistency", "n-links", "evolution")  # what ``progress`` reports


@dataclass(frozen=True)
class LevelSetOptions:
    """The evolution's parameters; None picks from the data (the rules are in each field's note).

    Attributes:
        smoothness: the area (curvature) weight alpha in units of the hull's size (the longest side of its occupied
            box), so it does not depend on the scene's scale or the resolution: against the carving term a bump of
            radius r (same unit) with uniform cost is rounded off while r < 2 * smoothness. Default 0.005 (measured
            on the dented box at 48^3: 0.03 keeps the hull over its dent).
        threshold: the cost rho below which matter is kept (the volume density is ``rho - threshold``; a voxel
            without a score has density 0); None: from the band's scored costs (:func:`cost_threshold`, printed).
        band: half-width of the narrow band (voxels, >= 2: the curvature needs two neighbours each way): phi is
            updated where |phi| < band and kept a distance within band + 1.
        depth: how far below the hull the surface may go (world units); None: the graph cut's inner surface (its
            band, where the cost was measured: :attr:`GraphCutOptions.offset`'s rule).
        steps: explicit steps; None: enough to cross the depth twice at the full carving speed,
            ``ceil(2 * depth_voxels / dt)`` (at most ``MAX_STEPS``).
        cfl: the largest front motion per step (voxels, in (0, 1)); the step dt is the smaller of ``cfl / (max rho +
            alpha * max |grad rho|)`` and ``cfl / (6 alpha max rho)`` (the parabolic bound), from the cost volume.
        reinitialise_every: steps between redistancings: each runs enough iterations of the PDE (0.3 voxels each)
            to carry distances twice as far as the front can move in between, ``ceil(2 * cfl * every / 0.3) + 1``
            (at most ``ceil(band / 0.3)``, the number run once at the start). Default 1: the smoothed energy
            then falls at every step (seen on the dented box); every 5 steps it rose by 10-18 % at each
            redistancing, having fallen by as much over the steps before (the flow steepens / flattens phi near
            the zero level, which the smoothed energy counts).
        log_every: steps between energy log lines.
        graphcut: the cost's parameters (sigma, view and pair angles, patch size, band depth), as for the graph cut;
            sigma ``LEVEL_SET_SIGMA`` by default (the graph cut's 0.5 maps NCC 0.9 to rho 0.025: a valley too wide
            and flat for a local flow to find the surface in).
    """

    smoothness: float = 0.005
    threshold: float | None = None
    band: float = 4.0
    depth: float | None = None
    steps: int | None = None
    cfl: float = 0.5
    reinitialise_every: int = 1
    log_every: int = 10
    graphcut: GraphCutOptions = field(default_factory=lambda: GraphCutOptions(sigma=LEVEL_SET_SIGMA))

    def validate(self, grid: VoxelGrid | None = None) -> None:
        """Raise InputError for a bad field; ``depth`` is checked against the voxel size when ``grid`` is given."""
        check_number(self.smoothness, "smoothness (the area weight, a share of the hull's size)", at_least=0)
        check_number(self.band, "band (the narrow band's half-width)", at_least=2, at_most=64, unit="voxels")
        if self.depth is not None:
            check_number(self.depth, "depth (world units, or None)", above=0)
            if grid is not None and self.depth < grid.voxel_size:
                raise InputError(f"depth must be at least one voxel ({grid.voxel_size:.4g}), got {self.depth}")
        if self.steps is not None:
            check_number(self.steps, "steps", at_least=1, at_most=MAX_STEPS, whole=True)
        check_number(self.cfl, "cfl", above=0, below=1, unit="voxels per step")
        check_number(self.reinitialise_every, "reinitialise_every", at_least=1, whole=True, unit="steps")
        check_number(self.log_every, "log_every", at_least=1, whole=True, unit="steps")
        if not isinstance(self.graphcut, GraphCutOptions):
            raise InputError(f"graphcut must be an ibmgpu.GraphCutOptions, got {type(self.graphcut).__name__}")
        self.graphcut.validate(grid)


@dataclass
class LevelSetResult:
    """The evolved surface.

    Attributes:
        phi: (nx, ny, nz) float32 signed distance to the surface (voxel units, negative inside, within band + 1 of
            it; clamped beyond), on the hull's grid.
        grid: that grid. rho: (nx, ny, nz) float32 photo-consistency cost the flow used.
        energies: (step, energy) every ``log_every`` steps, step 0 the start (voxel units: area in voxel faces).
        dt: the time step used; steps: the steps taken. choices: what a repeat of the run needs (alpha in voxels,
            dt, steps, depth, and where each came from). timings: seconds per stage. notes: the log lines.
    """

    phi: np.ndarray
    grid: VoxelGrid
    rho: np.ndarray
    energies: list[tuple[int, float]]
    dt: float
    steps: int
    choices: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def volume(self) -> LevelSetVolume:
        """The solid phi < 0 as voxels (with the cost as the score and the run's choices)."""
        return LevelSetVolume(self.grid, self.phi < 0, score=self.rho, choices=self.choices)

    def to_mesh(self):
        """Marching cubes of phi's zero level: a sub-voxel ``trimesh.Trimesh`` in world units."""
        from .mesh import scalar_to_mesh

        return scalar_to_mesh(self.phi, self.grid, 0.0, inside="below")


class LevelSetVolume(ChoicesVolume):
    """A :class:`ibmgpu.grid.ChoicesVolume` from the level set: the run's choices (:attr:`LevelSetResult.choices`;
    key ``levelset_choices``, :func:`load_choices` reads them)."""

    CHOICES_KEY: ClassVar[str] = "levelset_choices"


load_choices = LevelSetVolume.load_choices


def signed_distance(occupancy: np.ndarray, *, backend: str = "auto", device: str = "cpu") -> np.ndarray:
    """(nx, ny, nz) float64 signed distance (voxel units, negative inside) to the boundary between a solid's
    voxels and the others, half a voxel from each side's centres (the grid's exterior counts as outside)."""
    inside = inside_distance(occupancy, backend=backend, device=device).astype(np.float64)
    outside = inside_distance(~occupancy, backend=backend, device=device).astype(np.float64)
    return np.where(occupancy, 0.5 - inside, outside - 0.5)


def level_set_energy(phi: np.ndarray, rho: np.ndarray, density: np.ndarray, alpha: float) -> tuple[float, float]:
    """(area term, volume term) of the energy: ``alpha * sum rho delta(phi) |grad phi|`` and ``sum density H(-phi)``,
    with the cosine-smoothed delta and Heaviside of half-width ``SMOOTHING_WIDTH`` voxels."""
    phi, rho = np.asarray(phi, np.float64), np.asarray(rho, np.float64)
    w = SMOOTHING_WIDTH
    near = np.abs(phi) < w
    delta = np.where(near, (1 + np.cos(np.pi * phi / w)) / (2 * w), 0.0)
    inside = np.where(phi <= -w, 1.0, np.where(near, 0.5 * (1 - phi / w - np.sin(np.pi * phi / w) / np.pi), 0.0))
    gradient = np.sqrt(sum(g**2 for g in np.gradient(phi)))
    return alpha * float(np.sum(rho * delta * gradient)), float(np.sum(np.asarray(density, np.float64) * inside))


def cost_threshold(values: np.ndarray) -> tuple[float, str]:
    """The cost above which matter is removed, from the band's scored costs (N,) in [0, 1], and the evidence: the
    costs are a mixture of the true surface's (consistent) and the air's (inconsistent) near it; Otsu's split
    (:func:`ibmgpu.photo.otsu_split`) separates them, and the threshold is the inconsistent class's near edge (its
    mean less one deviation, at least the split), the rule carving uses (:func:`ibmgpu.photo.choose_threshold`):
    removing true surface opens pits the flow deepens, keeping a voxel of air costs one voxel. 0.5 without costs."""
    values = np.asarray(values, np.float64)
    if values.size == 0 or np.ptp(values) == 0:
        return 0.5, "no scored costs on the band: 0.5"
    split = otsu_split(values)
    high = values[values > split]
    threshold = float(min(max(split, high.mean() - high.std()), 1.0)) if high.size else split
    return threshold, (
        f"the band's {values.size} scored costs: Otsu split {split:.3g}, the inconsistent class ({high.size}) "
        f"mean {high.mean() if high.size else float('nan'):.3g} - sd {high.std() if high.size else float('nan'):.3g}"
    )


def dtype_of(backend: str):
    """The float type a backend's level-set kernels compute in."""
    return np.float64 if backend == "numpy" else np.float32


def time_step(rho: np.ndarray, density: np.ndarray, alpha: float, cfl: float) -> float:
    """The CFL-bounded step (see :attr:`LevelSetOptions.cfl`) for a cost volume, a volume density and an area
    weight (voxels)."""
    rho = np.asarray(rho, np.float64)
    steepest = max(float(np.sqrt(sum(g**2 for g in np.gradient(rho))).max()), 0.0)
    highest = max(float(rho.max()), 1e-6)
    dt = cfl / (max(float(np.abs(density).max()), 1e-6) + alpha * steepest)
    if alpha > 0:
        dt = min(dt, cfl * 2 * PARABOLIC_BOUND / (alpha * highest))  # cfl 0.5 -> the parabolic bound itself
    return float(dt)


def redistance(phi: np.ndarray, iterations: int, redistance_step: Callable) -> np.ndarray:
    """``iterations`` redistancing iterations keeping the zero set of ``phi``."""
    start = phi
    for _ in range(iterations):
        phi = redistance_step(phi, start, REDISTANCE_DT)
    return phi


def volumetric_level_set(
    cameras: Sequence[Camera],
    images,
    hull: Volume,
    options: LevelSetOptions | None = None,
    *,
    initial: Volume | None = None,
    backend: str = "auto",
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> LevelSetResult:
    """Evolve a surface from the hull (or ``initial``) by the photo-consistency flow.

    Args:
        cameras, images: V calibrated RGB views (one size). hull: the visual hull (e.g. :func:`visual_hull`); the
            surface never leaves it. options: see :class:`LevelSetOptions` (None: the defaults).
        initial: the starting solid on the hull's grid (e.g. :func:`volumetric_graph_cut`'s volume); None: the hull.
        backend, device: for every kernel (the cost's and the evolution's).
        progress: called with each stage's name (:data:`LEVEL_SET_STAGES`) as it starts, then with
            ``"evolution STEP/STEPS"`` every ``log_every`` steps.
        log: receives the automatic choices and the energy every ``log_every`` steps.

    Raises:
        InputError: bad options, an empty hull or start, a start outside the hull; MemoryBudgetError.
    """
    options = LevelSetOptions() if options is None else options
    if not isinstance(options, LevelSetOptions):
        raise InputError(f"options must be an ibmgpu.LevelSetOptions, got {type(options).__name__}")
    hull = require_volume(hull, "hull")
    options.validate(hull.grid)
    check_callback(progress, "progress")
    check_callback(log, "log")
    if initial is not None:
        initial = require_volume(initial, "initial")
        if initial.grid != hull.grid:
            raise InputError("initial must be on the hull's grid")
        if initial.n_occupied == 0:
            raise InputError("the initial solid is empty: nothing to evolve")
    check_allocation(hull.grid.n_voxels * LEVELSET_BYTES_PER_VOXEL, f"level-set arrays on a {hull.grid.shape} grid")
    notes: list[str] = []

    def say(line: str) -> None:
        notes.append(line)
        if log is not None:
            log(line)

    name = backends.choose_backend(backend, device, "level set")
    # the cost: the graph cut's, on its band below the hull (its distance, photo-consistency and n-link stages)
    energy = graph_cut_energy(cameras, images, hull, options.graphcut, backend=name, device=device, progress=progress)
    timings = dict(energy.timings)
    crop = (slice(1, -1),) * 3
    rho = np.ascontiguousarray(energy.rho[crop], np.float32)
    h = hull.grid.voxel_size
    started = time.perf_counter()
    if progress is not None:
        progress("evolution")
    hull_phi = signed_distance(hull.occupancy, backend=name, device=device)
    depth = (energy.offset if options.depth is None else options.depth) / h
    depth_source = "given" if options.depth is not None else "the graph cut's inner surface"
    lo, hi = hull.occupied_bbox()
    size_voxels = float(np.max(np.subtract(hi, lo))) / h
    alpha = options.smoothness * size_voxels
    # a voxel without a score (no two views saw its patch: rho is the cost of NCC 0) or off the measured band
    # (rho 1) is no evidence either way: its matter neither costs nor pays
    unscored = (rho >= 1) | (rho == consistency_cost(np.zeros(1, np.float32), options.graphcut.sigma)[0])
    if options.threshold is None:
        threshold, threshold_source = cost_threshold(rho[~unscored])
    else:
        threshold, threshold_source = options.threshold, "given"
    density = np.where(unscored, 0.0, rho - threshold).astype(dtype_of(name))
    dt = time_step(rho, density, alpha, options.cfl)
    steps = options.steps if options.steps is not None else min(MAX_STEPS, math.ceil(2 * depth / dt))
    say(
        f"level set: alpha {alpha:.3g} voxels (smoothness {options.smoothness:g} of the hull's {size_voxels:.0f}), "
        f"threshold {threshold:.3g} ({threshold_source}), dt {dt:.3g} (CFL {options.cfl:g}), "
        f"depth {depth:.1f} voxels ({depth_source}), "
        f"{steps} steps{' (to cross the depth twice)' if options.steps is None else ''}, band {options.band:g}"
    )
    step = backends.resolve("levelset_step", name, device)
    redistance_step = backends.resolve("redistance_step", name, device)
    dtype = dtype_of(name)
    lower = hull_phi.astype(dtype)
    upper = (hull_phi + depth).astype(dtype)
    start = hull_phi if initial is None else signed_distance(initial.occupancy, backend=name, device=device)
    limit = options.band + 1
    phi = np.clip(np.clip(start, -limit, limit), lower, upper).astype(dtype)
    iterations = math.ceil(options.band / REDISTANCE_DT)
    phi = np.clip(redistance(phi, iterations, redistance_step), -limit, limit)
    iterations = min(iterations, math.ceil(2 * options.cfl * options.reinitialise_every / REDISTANCE_DT) + 1)
    energies = [(0, sum(level_set_energy(phi, rho, density, alpha)))]
    say(f"  step 0: energy {energies[0][1]:.6g}")
    # the silhouette guard (the graph cut's): the object projects onto the hull's projections, so a surface whose
    # projections stop matching them has flowed away from what the silhouettes show (a convex sphere's true surface
    # scoring above the threshold digs pits); the evolution stops at the last state that held
    sizes = [np.shape(image)[:2] for image in images]
    hull_projections = projected_masks(cameras, hull.occupancy, hull.grid, sizes)
    held, agreement, stopped = phi, 1.0, None
    for index in range(1, steps + 1):
        phi = step(phi, rho, density, lower, upper, alpha, options.band, dt)
        if index % options.reinitialise_every == 0 or index == steps:
            phi = np.clip(redistance(phi, iterations, redistance_step), -limit, limit)
        if index % options.log_every == 0 or index == steps:
            agreement = projection_agreement(cameras, hull_projections, np.asarray(phi) < 0, hull.grid)
            if agreement < MIN_PROJECTION_IOU:
                stopped = (
                    f"stopped at step {index} of {steps}: the surface's projections match the hull's with median IoU "
                    f"{agreement:.3f}, below {MIN_PROJECTION_IOU} (it left what the silhouettes show); the result is "
                    f"step {energies[-1][0]}'s"
                )
                phi = held
                say(stopped)
                break
            held = phi
            area, volume = level_set_energy(phi, rho, density, alpha)
            energies.append((index, area + volume))
            say(f"  step {index}: energy {area + volume:.6g} (area {area:.6g}, volume {volume:.6g})")
            if progress is not None:
                progress(f"evolution {index}/{steps}")
    timings["evolution"] = time.perf_counter() - started
    choices = {
        "alpha_voxels": alpha,
        "smoothness": options.smoothness,
        "threshold": threshold,
        "threshold_source": threshold_source,
        "dt": dt,
        "dt_source": f"CFL {options.cfl:g} of max rho {float(rho.max()):.3g} and the curvature bound",
        "steps": steps,
        "depth_voxels": depth,
        "depth": depth * h,
        "depth_source": depth_source,
        "band": options.band,
        "graphcut": {k: v for k, v in asdict(options.graphcut).items()},
        "steps_run": energies[-1][0],
        "stopped": stopped,
    }
    return LevelSetResult(np.asarray(phi, np.float32), hull.grid, rho, energies, dt, steps, choices, timings, notes)
