"""Grids larger than memory: tiles, zarr stores and Dask runs (issue 19's first slice: the visual hull).

A grid is cut into blocks (:class:`Tiling`, the block side from the memory budget); each block runs the existing
hull kernel with only the views whose frustum meets the block, through the whole grid's projections with the
block's corner as the kernel's index offset. The hull needs no halo: a voxel's answer depends on its centre (or
footprint) alone, and it is computed with the same float32 operations as in the whole grid's hull, so the tiled
occupancy equals :func:`ibmgpu.visual_hull.visual_hull` on the whole grid exactly, on every backend (tested).

Storage: a zarr 3 group (``store`` path, ``*.zarr``) with ``occupancy`` as uint8 bytes (0/1; zarr's default zstd
compresses a hull's runs to well under a bit a voxel on disk, and bytes need no bit packing across tile borders),
in chunks that divide the tile (:func:`store_chunks`: at most :data:`CHUNK_SIDE` a side, since zarr holds
several copies of a chunk while it encodes it), so no chunk straddles two tiles; ``origin`` and ``voxel_size`` as in
the ``.npz``; ``done`` one byte per tile, written after its chunks (a rerun skips the tiles marked done). The
group's attributes hold the grid, the tiling, the hull options, a digest of the inputs and the ibmgpu version; a
store written for anything else is refused with what differs.

Dask: with a ``distributed.Client`` each task computes one tile (``retries`` for tasks that fail; tiles of a worker
that dies are recomputed elsewhere by the scheduler). Masks given as files (a scene's ``masks``, a
:class:`ibmgpu.io.images.LazyImages`) travel as paths: each worker decodes the masks its tile needs from shared
storage. Masks given as arrays are scattered once to every worker (``client.scatter(broadcast=True)``).

Marching cubes by blocks (:func:`block_mesh`): each block meshes its own cells (one voxel layer of overlap) and the
vertices are welded by their global edge, so the mesh equals the whole grid's (no cracks, no duplicates).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import __version__, backends
from .camera import Camera
from .errors import InputError, MemoryBudgetError
from .grid import Volume, VoxelGrid, require_grid
from .memory import check_allocation, format_bytes, memory_budget
from .views import (
    box_corners,
    check_callback,
    check_cameras,
    common_image_size,
    index_projections,
    make_options,
    stack_silhouettes,
)
from .visual_hull import HullOptions, summed_area_tables

STORE_FORMAT = "ibmgpu-tiles/2"  # 2: chunks divide the tile (1: one chunk a tile)
HULL_BYTES_PER_VOXEL = 2  # the kernel's uint8 occupancy and its bool view / the chunk copied into the result
# a block by its octree: the bool block painted in place (1 byte) and slack for the cells of a level
OCTREE_BYTES_PER_VOXEL = 2
# zarr chunks: a tile is written chunk by chunk, each at most CHUNK_SIDE voxels a side (a divisor of the tile's side,
# so no chunk straddles two tiles); zarr 3 holds ~5 copies of a chunk while it encodes it (measured: an 803^3
# uint8 chunk peaked at 2.6 GB traced), so chunks are kept small and the default tile side a multiple of TILE_ROUND
CHUNK_SIDE = 256
ZARR_CHUNK_COPIES = 5
TILE_ROUND = 64
MIN_CHUNK = 32  # voxels a side: a smaller divisor of the tile's side gives way to the whole side
MIN_TILE = 16  # voxels a side: below this, per-tile overheads (view culling, task, chunk) outweigh the work
MANY_TILES = 4096  # a given tile that cuts the grid into more blocks than this is warned about
TILES_PER_WORKER = 4  # on a cluster the default tile is cut until every worker has at least this many
CULL_MARGIN = 2  # pixels of slack around the image when a block is culled (footprint rounding in conservative mode)
MESH_LEVEL = 0.5 - 1e-3  # as ibmgpu.mesh.occupancy_to_mesh: ambiguous faces resolve as connected
MESH_PAD = -1.0  # the value outside the grid, as ibmgpu.mesh pads an occupancy (min - 1): same border vertices
SCHEDULER_TIMEOUT_S = 10  # seconds to reach a --scheduler before giving up
TASK_RETRIES = 2  # re-runs of a tile task that raised (a worker that dies is handled by the scheduler)


@dataclass(frozen=True)
class Tiling:
    """Blocks of ``tile`` voxels a side covering a grid of ``shape`` (the last block of an axis may be shorter).

    Attributes:
        shape: (nx, ny, nz) the grid's voxel counts. tile: (tx, ty, tz) the block size in voxels.
    """

    shape: tuple[int, int, int]
    tile: tuple[int, int, int]

    @property
    def counts(self) -> tuple[int, int, int]:
        """Blocks along each axis."""
        return tuple(-(-n // t) for n, t in zip(self.shape, self.tile, strict=True))

    def __len__(self) -> int:
        return math.prod(self.counts)

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        """Block indices (a, b, c), x slowest."""
        return iter(np.ndindex(*self.counts))

    def bounds(self, block) -> tuple[np.ndarray, np.ndarray]:
        """Voxel index range [start, stop) (3,) int64 of a block."""
        start = np.asarray(block, np.int64) * self.tile
        return start, np.minimum(start + self.tile, self.shape)

    def slices(self, block) -> tuple[slice, slice, slice]:
        start, stop = self.bounds(block)
        return tuple(slice(int(a), int(b)) for a, b in zip(start, stop, strict=True))

    def sub_grid(self, grid: VoxelGrid, block) -> VoxelGrid:
        """The block as a grid of its own (origin at its low corner, the grid's voxel size)."""
        start, stop = self.bounds(block)
        return VoxelGrid(grid.origin + start * grid.voxel_size, grid.voxel_size, tuple(int(n) for n in stop - start))


def hull_tile_side(
    grid: VoxelGrid, image_size: tuple[int, int], n_views: int, *, conservative: bool, budget: int | None = None,
    octree: bool = False, store: bool = False,
) -> int:  # fmt: skip
    """The largest cubic block side whose hull fits ``budget`` bytes (default: the memory budget) beside the views'
    silhouettes (and summed-area tables in conservative mode and for an octree) and, with a ``store``, zarr's copies
    of the chunk it writes; at least :data:`MIN_TILE` and at most the grid's longest side; above
    :data:`CHUNK_SIDE` a multiple of :data:`TILE_ROUND` (whole chunks).

    Raises:
        MemoryBudgetError: not even a block of ``MIN_TILE`` fits beside the views.
    """
    budget = memory_budget() if budget is None else int(budget)
    width, height = image_size
    views_bytes = n_views * (width * height) * (5 if conservative or octree else 1)
    per_voxel = OCTREE_BYTES_PER_VOXEL if octree else HULL_BYTES_PER_VOXEL

    def need(side: int) -> int:
        chunk = ZARR_CHUNK_COPIES * min(side, CHUNK_SIDE) ** 3 if store else 0
        return views_bytes + per_voxel * side**3 + chunk

    side = max(1, int(math.floor(max(budget - views_bytes, 0) / per_voxel) ** (1 / 3)) + 1)
    while side > 1 and need(side) > budget:
        side -= 1
    if side > CHUNK_SIDE:  # whole chunks of CHUNK_SIDE or a divisor near it
        side -= side % TILE_ROUND
    if side < MIN_TILE or need(side) > budget:
        raise MemoryBudgetError(
            f"a hull block of {MIN_TILE}^3 voxels beside {n_views} views of {width}x{height} needs about "
            f"{format_bytes(need(MIN_TILE))}, over the memory budget of {format_bytes(budget)}; use fewer or smaller "
            "views, or raise the budget (memory_budget=, IBMGPU_MEMORY_BUDGET)"
        )
    longest = max(grid.shape)
    if side > CHUNK_SIDE and longest > CHUNK_SIDE:  # whole chunks: a tile may run past the grid's end
        return min(side, -(-longest // TILE_ROUND) * TILE_ROUND)
    return min(side, longest)


def store_chunks(tile: tuple[int, int, int]) -> tuple[int, int, int]:
    """The zarr chunk of a tile: per axis the largest divisor of the tile's side up to :data:`CHUNK_SIDE`, or the
    whole side when that divisor is under :data:`MIN_CHUNK` (a side such as 257 or 379: a chunk of one or a few
    voxels would make millions of files; the default tile sides are multiples of :data:`TILE_ROUND`)."""
    chunks = []
    for t in tile:
        divisor = max(d for d in range(1, min(t, CHUNK_SIDE) + 1) if t % d == 0)
        chunks.append(divisor if divisor >= min(t, MIN_CHUNK) else t)
    return tuple(chunks)


def chunk_slices(tiling: Tiling, block) -> Iterator[tuple[tuple[slice, ...], tuple[slice, ...]]]:
    """(in the grid, in the block) slices of each store chunk of a block, x slowest."""
    start, stop = tiling.bounds(block)
    chunk = store_chunks(tiling.tile)
    for corner in np.ndindex(*(-(-int(b - a) // c) for a, b, c in zip(start, stop, chunk, strict=True))):
        low = [int(a) + i * c for a, i, c in zip(start, corner, chunk, strict=True)]
        high = [min(lo + c, int(b)) for lo, c, b in zip(low, chunk, stop, strict=True)]
        yield (
            tuple(slice(lo, hi) for lo, hi in zip(low, high, strict=True)),
            tuple(slice(lo - int(a), hi - int(a)) for lo, hi, a in zip(low, high, start, strict=True)),
        )


def check_tile(tile, name: str = "tile") -> tuple[int, int, int]:
    """A block size given as one int or three, checked (each at least 1)."""
    values = (tile,) * 3 if isinstance(tile, int | np.integer) and not isinstance(tile, bool) else tile
    try:
        values = tuple(int(v) for v in values)
        ok = len(values) == 3 and all(v >= 1 for v in values) and not isinstance(tile, bool)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name} must be a positive integer (voxels a side) or three of them, got {tile!r}")
    return values


# --- views per tile ----------------------------------------------------------------------------------------------


def sees_box(camera: Camera, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether ``camera`` can see any of the box [lo, hi]: False when a frustum plane separates them or the box's
    corners project wholly off the image (with ``CULL_MARGIN`` pixels of slack); True when the box reaches behind
    the camera (its corners' projections then bound nothing)."""
    corners = box_corners(lo, hi)
    planes = camera.frustum_planes()
    if np.any(np.all(corners @ planes[:, :3].T + planes[:, 3] < 0, axis=0)):
        return False
    width, height = camera.image_size
    h = corners @ camera.P[:, :3].T + camera.P[:, 3]
    if not np.all(h[:, 2] > 0):
        return True
    u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
    return bool(
        u.max() + CULL_MARGIN >= 0 and u.min() - CULL_MARGIN < width and v.max() + CULL_MARGIN >= 0
        and v.min() - CULL_MARGIN < height
    )  # fmt: skip


def _mask_of(masks, view: int, camera: Camera) -> np.ndarray:
    """Mask ``view`` as (H, W) uint8 0/1, checked against its camera's image (a file decoded here, on the worker)."""
    mask = np.asarray(masks[view])
    width, height = camera.image_size
    if mask.shape != (height, width) or mask.dtype.kind not in "biuf":
        where = getattr(masks, "paths", None)
        name = f"mask {view}" + (f" ({where[view]})" if where is not None else "")
        raise InputError(f"{name} is {mask.dtype} {mask.shape}, but its camera's image is {height}x{width}")
    return (mask != 0).view(np.uint8) if mask.dtype == bool else (mask != 0).astype(np.uint8)


def hull_block(
    cameras: Sequence[Camera], masks, grid: VoxelGrid, tiling: Tiling, block, options: HullOptions, backend: str,
    device: str = "cpu", octree: bool = False,
) -> tuple[np.ndarray, int]:  # fmt: skip
    """Occupancy of one block, (tx, ty, tz) uint8 0/1, and the number of views it used (``octree``: by the block's
    own octree, :func:`ibmgpu.visual_hull.visual_hull_octree` with its ``region``; the same voxels).

    The views whose frustum misses the block are dropped (with ``outside='keep'`` they say nothing there; with
    ``'carve'`` they carve the whole block, which is then empty without running the kernel). The others project
    the block's voxels with the whole grid's projections and the block's corner as the kernel's index offset, so
    every voxel is computed as in the whole grid's hull, float32 rounding included: the same bits on every
    backend (a block's own projections shifted the rounding: 4 voxels of 8.5 M differed at 256^3 in Taichi).
    """
    start, _ = tiling.bounds(block)
    lo, hi = tiling.sub_grid(grid, block).bbox
    used = []
    for view, camera in enumerate(cameras):
        if sees_box(camera, lo, hi):
            used.append(view)
        elif options.outside == "carve":
            return np.zeros(tiling.sub_grid(grid, block).shape, np.uint8), 0
    shape = tiling.sub_grid(grid, block).shape
    if len(used) < options.min_views:
        return np.zeros(shape, np.uint8), len(used)
    stack = np.stack([_mask_of(masks, view, cameras[view]) for view in used])
    if octree:
        from .visual_hull import visual_hull_octree

        hull = visual_hull_octree(
            [cameras[v] for v in used], list(stack), grid, region=(tuple(int(o) for o in start), shape),
            backend=backend, device=device, **asdict(options),
        )  # fmt: skip
        return hull.to_dense().view(np.uint8), len(used)  # 0/1 bytes, no copy
    order = np.argsort(stack.reshape(len(stack), -1).mean(axis=1), kind="stable")  # early exit: smallest first
    stack = np.ascontiguousarray(stack[order])
    Q = index_projections([cameras[used[v]] for v in order], grid)
    counts = summed_area_tables(stack) if options.conservative else np.zeros((1, 1, 1), np.int32)
    upload = backends.resolve("upload_hull_views", backend, device)
    dense = backends.resolve("hull_dense", backend, device)
    occupancy = dense(upload(Q, stack, counts), shape, conservative=options.conservative,
                      offset=tuple(int(o) for o in start), **options.kernel_arguments())  # fmt: skip
    return np.ascontiguousarray(occupancy, np.uint8), len(used)


# --- the zarr store ---------------------------------------------------------------------------------------------


def _zarr():
    try:
        import zarr
    except ImportError:
        raise InputError(
            "zarr stores need the zarr package: pip install 'ibmgpu[distributed]' (or pip install zarr)"
        ) from None
    return zarr


def store_attributes(grid: VoxelGrid, tiling: Tiling, options: HullOptions, inputs: str) -> dict:
    """What a store is for: compared key by key when a store is reopened."""
    return {
        "format": STORE_FORMAT,
        "ibmgpu_version": __version__,
        "grid": {"origin": grid.origin.tolist(), "voxel_size": grid.voxel_size, "shape": list(grid.shape)},
        "tiling": {"tile": list(tiling.tile), "counts": list(tiling.counts)},
        "operation": "visual_hull",
        "options": {"conservative": options.conservative, "outside": options.outside, "min_views": options.min_views},
        "inputs": inputs,
    }


def _differences(found: dict, wanted: dict, prefix: str = "") -> list[str]:
    out = []
    for key in wanted:
        a, b = found.get(key), wanted[key]
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: stored {a!r}, this run {b!r}")
    return out


def open_store(path: str | Path, attributes: dict, tiling: Tiling):
    """The store at ``path`` (created when missing) as a zarr group with ``occupancy``, ``done``, ``origin`` and
    ``voxel_size``.

    Raises:
        InputError: ``path`` is not a ``.zarr`` folder, or holds a store written for another grid, tiling, options,
            inputs or ibmgpu version (the message lists what differs; remove it or write elsewhere).
    """
    zarr = _zarr()
    path = Path(path)
    if path.suffix.lower() != ".zarr":
        raise InputError(f"{path}: a tiled store is a .zarr folder; name it {path.with_suffix('.zarr').name}")
    if path.exists():
        try:
            group = zarr.open_group(str(path), mode="r+")
        except Exception as error:  # not a zarr group at all
            raise InputError(
                f"{path}: exists and is not a zarr store ({error}); remove it or write elsewhere"
            ) from None
        differ = _differences(dict(group.attrs), attributes)
        if differ:
            raise InputError(
                f"{path}: the store was written by another run; "
                + "; ".join(differ)
                + ". Remove it, or write to another path"
            )
        return group
    grid = attributes["grid"]
    group = zarr.open_group(str(path), mode="w-", attributes=attributes)
    group.create_array(
        "occupancy", shape=tuple(grid["shape"]), chunks=store_chunks(tiling.tile), dtype="uint8", fill_value=0
    )
    group.create_array("done", shape=tiling.counts, chunks=(1, 1, 1), dtype="uint8", fill_value=0)
    group.create_array("origin", data=np.array(grid["origin"], np.float64))
    group.create_array("voxel_size", data=np.array(grid["voxel_size"], np.float64))
    return group


def stored_tiles(group) -> np.ndarray:
    """(n, 3) block indices marked done in a store."""
    return np.argwhere(group["done"][...] != 0)


def load_store(path: str | Path) -> Volume:
    """The occupancy of a complete store as a :class:`Volume` (checked against the budget).

    Raises:
        InputError: the store misses tiles (the run was interrupted: rerun it to finish).
    """
    group = _zarr().open_group(str(path), mode="r")
    done = group["done"][...]
    if not done.all():
        raise InputError(f"{path}: {int((done == 0).sum())} of {done.size} tiles are missing; rerun to complete it")
    grid = VoxelGrid(**{k: group.attrs["grid"][k] for k in ("origin", "voxel_size", "shape")})
    check_allocation(grid.n_voxels, f"occupancy of {grid.shape} voxels from {path}")
    stored = group["occupancy"]
    occupancy = np.empty(grid.shape, bool)
    for corner in np.ndindex(*(-(-n // c) for n, c in zip(grid.shape, stored.chunks, strict=True))):
        region = tuple(
            slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(corner, stored.chunks, grid.shape, strict=True)
        )
        occupancy[region] = stored[region] != 0  # chunk by chunk: one byte a voxel in all, not three
    return Volume(grid, occupancy)


# --- the tiled hull ---------------------------------------------------------------------------------------------


def inputs_digest(cameras: Sequence[Camera], masks) -> str:
    """SHA-256 of the cameras and the masks (a mask file's bytes, or an array's 0/1 content)."""
    digest = hashlib.sha256()
    for camera in cameras:
        digest.update(np.ascontiguousarray(camera.P).tobytes())
        digest.update(np.array(camera.image_size, np.int64).tobytes())
    paths = getattr(masks, "paths", None)
    for view in range(len(cameras)):
        if paths is not None:
            digest.update(Path(paths[view]).read_bytes())
        else:
            digest.update(np.packbits(np.asarray(masks[view]) != 0).tobytes())
    return digest.hexdigest()


@dataclass
class TiledHull:
    """What :func:`tiled_visual_hull` did.

    Attributes:
        result: the hull as a :class:`Volume`, or the store's path when the grid does not fit the budget.
        tiling: the blocks. computed: blocks computed by this run (the others were found in the store).
        views_per_tile: mean views used per computed block (after culling). seconds: wall time.
    """

    result: Volume | Path
    tiling: Tiling
    computed: int
    views_per_tile: float
    seconds: float


def _compute_tile(cameras, masks, grid, tiling, block, options, backend, device, store, octree=False):
    """One task: the block's occupancy written to the store (then its done marker), or returned packed as bits."""
    occupancy, n_views = hull_block(cameras, masks, grid, tiling, block, options, backend, device, octree)
    if store is None:
        return block, np.packbits(occupancy), n_views
    group = _zarr().open_group(str(store), mode="r+")
    for in_grid, in_block in chunk_slices(tiling, block):  # one chunk at a time: zarr copies a chunk ~5 times
        group["occupancy"][in_grid] = occupancy[in_block]
    group["done"][tuple(slice(b, b + 1) for b in block)] = 1  # after the chunk: a half-written tile is redone
    return block, None, n_views


def tiled_visual_hull(
    cameras: Sequence[Camera],
    masks,
    grid: VoxelGrid,
    *,
    store: str | Path | None = None,
    client=None,
    memory_budget: int | None = None,
    tile=None,
    octree: bool = False,
    backend: str = "auto",
    device: str = "cpu",
    log: Callable[[str], None] | None = None,
    **hull_options,
) -> TiledHull:
    """The visual hull computed block by block, in this process or on a Dask cluster; the occupancy equals
    :func:`ibmgpu.visual_hull.visual_hull`'s on the whole grid.

    Args:
        cameras: V sized cameras of one image size. masks: V (H, W) arrays (non-zero = object), or a sequence of
            files with ``paths`` (:class:`ibmgpu.io.images.LazyImages`, e.g. ``scene.masks``), which workers decode
            themselves from shared storage.
        grid: the whole grid. store: a ``.zarr`` folder written tile by tile (a rerun skips stored tiles); None keeps
            the result in memory. client: a ``distributed.Client`` (None: this process).
        memory_budget: bytes per process (default: :func:`ibmgpu.memory.memory_budget`); sets the default tile.
        tile: block side in voxels (one int or three); default from the budget (:func:`hull_tile_side`), cut on a
            cluster until each worker has :data:`TILES_PER_WORKER` blocks.
        octree: each block by its own octree (the same voxels; far less work where blocks are large).
        backend, device: as for the hull. log: receives the choices made (tile, blocks, skipped). hull_options:
            fields of :class:`ibmgpu.visual_hull.HullOptions`.

    Returns:
        A :class:`TiledHull`; its ``result`` is a :class:`Volume` when the grid fits the budget, else the store path.

    Raises:
        InputError: bad cameras, masks, options, tile or store (one of another run). MemoryBudgetError: no store and
            the grid does not fit the budget.
    """
    started = time.perf_counter()
    cameras, grid = check_cameras(cameras, "the visual hull"), require_grid(grid)
    options = make_options(HullOptions, hull_options, "tiled_visual_hull")
    options.validate(len(cameras))
    if memory_budget is not None and (
        isinstance(memory_budget, bool) or not isinstance(memory_budget, int | np.integer) or memory_budget < 1
    ):
        raise InputError(f"memory_budget must be a positive number of bytes (e.g. 2**31), got {memory_budget!r}")
    budget = int(memory_budget) if memory_budget is not None else _default_budget()
    width, height = common_image_size(cameras, "the visual hull")
    lazy = getattr(masks, "paths", None) is not None
    if not lazy:
        masks = stack_silhouettes(cameras, masks)  # checked once here; the workers get the checked stack
    elif len(masks) != len(cameras):
        raise InputError(f"got {len(masks)} masks for {len(cameras)} cameras: one mask per view")
    say = log or (lambda message: None)
    side = None
    if tile is None:
        side = hull_tile_side(
            grid, (width, height), len(cameras), conservative=options.conservative, budget=budget, octree=octree,
            store=store is not None,
        )  # fmt: skip
    tiling = _tiling(grid, tile, side, client, budget, say, "tiles")
    fits = grid.n_voxels * HULL_BYTES_PER_VOXEL <= budget
    if store is None and not fits:
        check_allocation(grid.n_voxels * HULL_BYTES_PER_VOXEL, f"tiled hull of {grid.shape} voxels held in memory",
                         budget, advice="write it to a zarr store (store=..., --out X.zarr)")  # fmt: skip
    name = backends.choose_backend(backend, device, "visual_hull")
    group, todo = None, list(tiling)
    store = Path(store).absolute() if store is not None else None  # workers may run elsewhere (shared storage)
    if store is not None:
        group = open_store(store, store_attributes(grid, tiling, options, inputs_digest(cameras, masks)), tiling)
        done = {tuple(b) for b in stored_tiles(group).tolist()}
        todo = [b for b in todo if b not in done]
        if done:
            say(f"store {store}: {len(done)} of {len(tiling)} tiles already stored, skipped")
    occupancy = np.zeros(grid.shape, bool) if store is None else None
    used = []

    def place(block, packed, n_views):
        used.append(n_views)
        if packed is not None:
            part = occupancy[tiling.slices(block)]
            part[...] = np.unpackbits(packed, count=part.size).reshape(part.shape).view(bool)

    arguments = (grid, tiling)
    if client is None:
        for block in todo:
            place(*_compute_tile(cameras, masks, *arguments, block, options, name, device, store, octree))
    else:
        from distributed import as_completed

        shared = masks if lazy else client.scatter(masks, broadcast=True)
        token = hashlib.sha256(repr((time.time_ns(), id(masks))).encode()).hexdigest()[:10]
        futures = [
            client.submit(_compute_tile, cameras, shared, *arguments, block, options, name, device, store, octree,
                          key=f"hull-tile-{'-'.join(map(str, block))}-{token}", retries=TASK_RETRIES, pure=False)
            for block in todo
        ]  # fmt: skip
        for future in as_completed(futures):
            place(*future.result())
            future.release()
    views_per_tile = float(np.mean(used)) if used else 0.0
    if store is None:
        result = Volume(grid, occupancy)
    elif fits:
        result = load_store(store)
    else:
        result = Path(store)
    return TiledHull(result, tiling, len(todo), views_per_tile, time.perf_counter() - started)


# --- TSDF fusion by tiles ----------------------------------------------------------------------------------------


@dataclass
class TiledTSDF:
    """What :func:`tiled_tsdf` did: ``result`` the :class:`ibmgpu.tsdf.TSDFResult` on the whole grid, ``tiling``
    the blocks, ``views_per_tile`` the mean depth maps integrated per block (after culling), ``seconds`` wall."""

    result: object
    tiling: Tiling
    views_per_tile: float
    seconds: float


def _tsdf_tile(depth_maps, grid: VoxelGrid, tiling: Tiling, block, choices: dict, backend: str, device: str):
    """One task: the block's (tsdf, weight) from the depth maps whose camera sees it (the others add nothing)."""
    from .tsdf import integrate_depth_maps

    start, stop = tiling.bounds(block)
    shape = tuple(int(n) for n in stop - start)
    sub = tiling.sub_grid(grid, block)
    lo, hi = sub.origin, sub.origin + np.array(shape) * sub.voxel_size
    seen = [m for m in depth_maps if sees_box(m.camera, lo, hi)]
    if not seen:
        return block, np.ones(shape, np.float32), np.zeros(shape, np.float32), 0
    part = (tuple(int(a) for a in start), shape)
    tsdf, weight = integrate_depth_maps(seen, grid, choices, block=part, backend=backend, device=device)
    return block, tsdf, weight, len(seen)


def tiled_tsdf(
    depth_maps: Sequence,
    grid: VoxelGrid,
    options=None,
    *,
    hull: Volume | None = None,
    client=None,
    tile=None,
    memory_budget: int | None = None,
    backend: str = "auto",
    device: str = "cpu",
    log: Callable[[str], None] | None = None,
) -> TiledTSDF:
    """:func:`ibmgpu.tsdf.fuse_tsdf` block by block, in this process or on a Dask cluster (one task per block; the
    depth maps are scattered once to every worker): the choices (truncation, measured weight) are made once from
    all maps, each block integrates the maps whose camera sees it,
    through the whole grid's projections with the block's corner as the kernel's index offset (the integration is
    voxel by voxel: no halo), and the blocks are stitched; the unmeasured voxels are then decided on the whole grid
    (the hull's closing looks for the nearest measured voxel, across blocks). Equal to the whole grid's fusion
    exactly (the same float32 operations per voxel; a culled view would not have touched the block).

    Args:
        depth_maps, grid, options, hull, backend, device: as for :func:`ibmgpu.tsdf.fuse_tsdf`. client: a
            ``distributed.Client`` (None: this process). tile: block side in voxels (one int or three); default
            the largest cube whose fusion fits ``memory_budget`` (default :func:`ibmgpu.memory.memory_budget`)
            beside the maps, cut on a cluster until each worker has :data:`TILES_PER_WORKER` blocks.
        log: receives the choices (tiles, truncation, weights).
    """
    from .tsdf import (
        TSDF_BYTES_PER_VOXEL,
        TSDFOptions,
        TSDFResult,
        checked_inputs,
        confirmed_depths,
        decided,
        fusion_choices,
    )

    started = time.perf_counter()
    grid = require_grid(grid)
    options = TSDFOptions() if options is None else options
    if not isinstance(options, TSDFOptions):
        raise InputError(f"options must be an ibmgpu.TSDFOptions, got {type(options).__name__}")
    options.validate()
    check_callback(log, "log")
    depth_maps, hull = checked_inputs(depth_maps, grid, hull, "tiled_tsdf")
    budget = int(memory_budget) if memory_budget is not None else _default_budget()
    say = log or (lambda message: None)
    depth_maps, confirmation_choices, confirmation = confirmed_depths(depth_maps, options)
    side = None
    if tile is None:
        maps_bytes = sum(3 * np.asarray(m.depth).nbytes for m in depth_maps)  # depth, weights, one launch's copy
        voxels = max(0, budget - maps_bytes) // TSDF_BYTES_PER_VOXEL
        if voxels < MIN_TILE**3:
            raise MemoryBudgetError(
                f"a TSDF block of {MIN_TILE}^3 voxels beside {len(depth_maps)} depth maps needs about "
                f"{format_bytes(maps_bytes + TSDF_BYTES_PER_VOXEL * MIN_TILE**3)}, over the memory budget of "
                f"{format_bytes(budget)}; use fewer or smaller maps, or raise the budget"
            )
        side = max(MIN_TILE, min(int(round(voxels ** (1 / 3))), max(grid.shape)))
    tiling = _tiling(grid, tile, side, client, budget, say, "tsdf tiles")
    check_allocation(grid.n_voxels * TSDF_BYTES_PER_VOXEL, f"the stitched TSDF of {grid.shape} voxels", budget)
    choices = fusion_choices(depth_maps, grid, options, hull is not None) | confirmation_choices
    notes = [
        f"tsdf: truncation {choices['truncation']:.4g} ({choices['truncation_source']}); measured from weight "
        f"{choices['min_weight']:.3g} ({choices['min_weight_source']}); {len(tiling)} tiles",
        *([confirmation] if confirmation else []),
    ]
    for line in notes:
        say(line)
    name = backends.choose_backend(backend, device, "tsdf")
    tsdf, weight, used = np.ones(grid.shape, np.float32), np.zeros(grid.shape, np.float32), []

    def place(block, part_tsdf, part_weight, n_views):
        tsdf[tiling.slices(block)], weight[tiling.slices(block)] = part_tsdf, part_weight
        used.append(n_views)

    if client is None:
        for block in tiling:
            place(*_tsdf_tile(depth_maps, grid, tiling, block, choices, name, device))
    else:
        from distributed import as_completed

        shared = client.scatter(depth_maps, broadcast=True)
        futures = [
            client.submit(_tsdf_tile, shared, grid, tiling, block, choices, name, device, retries=TASK_RETRIES)
            for block in tiling
        ]
        for future in as_completed(futures):
            place(*future.result())
            future.release()
    inside = None if hull is None else hull.occupancy
    tsdf, measured = decided(tsdf, weight, choices["min_weight"], inside)
    seconds = time.perf_counter() - started
    result = TSDFResult(tsdf, weight, grid, measured, inside, choices, {"integration": seconds}, notes)
    return TiledTSDF(result, tiling, float(np.mean(used)), seconds)


def _tiling(grid: VoxelGrid, tile, side: int | None, client, budget: int, say, what: str) -> Tiling:
    """The blocks: of ``tile`` when given, else cubes of ``side`` (from the budget), cut on a cluster until every
    worker has :data:`TILES_PER_WORKER` of them; the choice said through ``say``."""
    if tile is not None:
        tiling = Tiling(grid.shape, check_tile(tile))
        say(f"{what}: {'x'.join(map(str, tiling.tile))} voxels ({len(tiling)} tiles)")
        if len(tiling) > MANY_TILES:
            say(
                f"warning: {len(tiling)} tiles: each costs a task, its view culling and a store chunk, which outweigh "
                f"blocks this small; leave the tile to the budget or use a side of {MIN_TILE} or more"
            )
        return tiling
    workers = len(client.scheduler_info().get("workers", {})) if client is not None else 1
    while side > MIN_TILE and len(Tiling(grid.shape, (side,) * 3)) < TILES_PER_WORKER * workers:
        side = max(MIN_TILE, side * 3 // 4)
        if side > CHUNK_SIDE:
            side -= side % TILE_ROUND  # whole chunks
    tiling = Tiling(grid.shape, (side,) * 3)
    say(f"{what}: {side}^3 voxels from the budget of {format_bytes(budget)} ({len(tiling)} tiles)")
    return tiling


def _default_budget() -> int:
    return memory_budget()


# --- clusters ---------------------------------------------------------------------------------------------------


def connect(scheduler: str | None = None, workers: int | None = None, *, timeout: float = SCHEDULER_TIMEOUT_S):
    """A ``distributed.Client``: to the scheduler at ``scheduler`` (``tcp://HOST:PORT``), or to a new LocalCluster of
    ``workers`` single-threaded worker processes. Close it (and its cluster) when done.

    Raises:
        InputError: the scheduler cannot be reached within ``timeout`` seconds, or dask is not installed.
    """
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("distributed runs need dask: pip install 'ibmgpu[distributed]'") from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as error:
            raise InputError(
                f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s ({type(error).__name__}: "
                f"{error}); start one (dask scheduler) and its workers, or run locally with --workers N"
            ) from None
    cores = os.cpu_count() or 1
    if workers is not None and workers > cores:
        raise InputError(
            f"--workers {workers}: a local cluster of more worker processes than this machine's {cores} cores only "
            f"adds start-up and memory; use at most {cores}, or a --scheduler with workers on other machines"
        )
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    client.close_cluster = True  # read by close(): the cluster is ours
    return client


def close(client) -> None:
    """Close a client from :func:`connect` (and the LocalCluster it started)."""
    cluster = client.cluster if getattr(client, "close_cluster", False) else None
    client.close()
    if cluster is not None:
        cluster.close()


# --- marching cubes by blocks -----------------------------------------------------------------------------------


def block_mesh(occupancy, grid: VoxelGrid, tile=None):
    """Marching-cubes surface (:data:`MESH_LEVEL`, as :func:`ibmgpu.mesh.occupancy_to_mesh` unsmoothed) of an
    occupancy read block by block: a (nx, ny, nz) array or a zarr array (only one block of it in memory at a time).

    The grid is padded by one voxel of :data:`MESH_PAD` (the surface closes at the border); block b meshes the cells
    whose low corner lies in it, reading one voxel layer beyond, so the blocks' cells partition the grid's; each
    vertex sits on one grid edge and the blocks' vertices are welded by that edge's global index (twice the padded index
    coordinates, rounded), so a mesh of the whole grid has no cracks and no duplicated vertices.

    Returns:
        A ``trimesh.Trimesh`` in world units (vertices ordered by edge index).
    """
    import trimesh
    from skimage.measure import marching_cubes

    grid = require_grid(grid)
    if tuple(occupancy.shape) != grid.shape:
        raise InputError(f"occupancy has shape {tuple(occupancy.shape)}, the grid {grid.shape}")
    chunks = getattr(occupancy, "chunks", None)
    tiling = Tiling(tuple(n + 1 for n in grid.shape), check_tile(tile if tile is not None else chunks or 64))
    n = np.array(grid.shape)
    keys, points, faces, offset = [], [], [], 0
    span = 2 * (n + 2) + 1  # edge coordinates are 0 .. 2 (n + 1)
    for block in tiling:
        start, stop = tiling.bounds(block)  # cells, padded index: cell c spans padded voxels c and c + 1
        lo, hi = np.maximum(start - 1, 0), np.minimum(stop, n)  # the grid's voxels (padded index p = voxel p - 1)
        values = np.full(tuple(stop - start + 1), MESH_PAD, np.float32)
        if np.all(hi > lo):
            part = np.asarray(occupancy[tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))])
            at = lo + 1 - start
            values[tuple(slice(int(a), int(a + s)) for a, s in zip(at, part.shape, strict=True))] = part != 0
        if not values.min() < MESH_LEVEL < values.max():
            continue
        vertices, triangles, _, _ = marching_cubes(
            values, MESH_LEVEL, gradient_direction="ascent", allow_degenerate=False
        )
        points.append(vertices.astype(np.float64) + start)
        edge = np.rint(2 * points[-1]).astype(np.int64)  # within 1e-3 of the edge's midpoint
        keys.append((edge[:, 0] * span[1] + edge[:, 1]) * span[2] + edge[:, 2])
        faces.append(triangles.astype(np.int64) + offset)
        offset += len(vertices)
    if not keys:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    _, first, inverse = np.unique(np.concatenate(keys), return_index=True, return_inverse=True)
    vertices = grid.index_to_world(np.concatenate(points)[first] - 1.0)  # padded index -> voxel index -> world
    return trimesh.Trimesh(vertices, inverse[np.concatenate(faces)], process=False)


# --- the hull verb's tiled path ---------------------------------------------------------------------------------


def scene_tiled_hull(
    scene, *, resolution: int, silhouettes, views=None, bbox=None, execution=None, store=None, client=None,
    tile=None, **hull_options,
) -> tuple[TiledHull, VoxelGrid]:  # fmt: skip
    """:func:`ibmgpu.pipelines.scene_hull`'s views, silhouettes, box and grid, then :func:`tiled_visual_hull`.
    On a cluster a scene's own mask files (silhouettes from masks/) go to the workers as paths; computed silhouettes
    as arrays."""
    from .pipelines import DEFAULT_EXECUTION, reconstruction_box, scene_silhouettes, select_views

    execution = execution or DEFAULT_EXECUTION
    scene = select_views(scene, views, for_silhouettes=True, log=execution.log)
    masks, method = scene_silhouettes(scene, silhouettes, progress=execution.progress, log=execution.log)
    lo, hi = reconstruction_box(scene.cameras, masks, bbox, log=execution.log)
    grid = VoxelGrid.from_bbox(lo, hi, resolution)
    execution.log(f"{len(scene)} views, box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}, grid {grid.shape}")
    on_files = client is not None and method == "masks" and getattr(scene.masks, "paths", None) is not None
    files = scene.masks if on_files else None  # in this process the masks decoded above serve every tile
    run = tiled_visual_hull(
        scene.cameras, files if files is not None else masks, grid, store=store, client=client, tile=tile,
        backend=execution.backend, device=execution.device, log=execution.log, **hull_options,
    )  # fmt: skip
    return run, grid


def hull_verb(args, scene) -> int:
    """``ibmgpu hull`` on the tiled path (``--out X.zarr``, ``--tile``, ``--workers`` or ``--scheduler``): the hull
    by tiles (on a Dask cluster with ``--workers``/``--scheduler``), written to the store or, when ``--out`` is a
    ``.npz`` or mesh, assembled in memory; a mesh is marched by blocks (from the store with ``--mesh``)."""
    from .cli import VOLUME_SUFFIXES, check_output, hull_arguments, hull_options
    from .mesh import MESH_SUFFIXES, save_mesh
    from .outputs import check_outputs

    if args.texture or args.render:
        raise InputError("--texture and --render are not available on the tiled path (--out .zarr, --tile, "
                         "--workers, --scheduler); mesh the store with --mesh instead")  # fmt: skip
    if args.workers is not None and args.scheduler is not None:
        raise InputError("give --workers N (a local cluster) or --scheduler tcp://HOST:PORT, not both")
    out = Path(args.out)
    store = out if out.suffix.lower() == ".zarr" else None
    if store is None:
        out = check_output(out, (*VOLUME_SUFFIXES, ".zarr"))
    elif not out.parent.is_dir():
        raise InputError(f"--out {out}: the folder {out.parent} does not exist; create it or choose another place")
    mesh_out = check_output(args.mesh, MESH_SUFFIXES, "--mesh") if args.mesh else None
    if mesh_out is not None and store is None:
        raise InputError("--mesh goes with a .zarr --out (the mesh of the store); with a mesh --out, drop --mesh")
    from .pipelines import scene_files

    check_outputs({"--out": out if store is None else None, "--mesh": mesh_out}, scene_files(scene))
    client = connect(args.scheduler, args.workers) if (args.scheduler or args.workers) else None
    try:
        arguments = hull_arguments(args, scene)
        run, grid = scene_tiled_hull(
            scene, store=store, client=client, tile=args.tile, octree=args.octree, **arguments, **hull_options(args)
        )
    finally:
        if client is not None:
            close(client)
    where = f"on {args.scheduler or f'{args.workers} local workers'}" if client is not None else "in this process"
    print(
        f"hull: {len(run.tiling)} tiles of {'x'.join(map(str, run.tiling.tile))} voxels {where}"
        f"{' (an octree each)' if args.octree else ''}, {run.computed} "
        f"computed ({run.views_per_tile:.1f} views a tile after culling) in {run.seconds:.3f} s"
    )
    if store is not None:
        print(f"wrote {store} (zarr: occupancy as uint8 bytes in chunks that divide the tile)")
        if mesh_out is not None:
            occupancy = _zarr().open_group(str(store), mode="r")["occupancy"]
            mesh = block_mesh(occupancy, grid)
            save_mesh(mesh, mesh_out)
            print(f"wrote {mesh_out} ({len(mesh.faces)} faces, marched by blocks of {occupancy.chunks} voxels)")
        return 0
    volume = run.result if isinstance(run.result, Volume) else load_store(run.result)
    if out.suffix.lower() in MESH_SUFFIXES:
        mesh = block_mesh(volume.occupancy, grid, tile=run.tiling.tile)
        save_mesh(mesh, out)
        print(f"wrote {out} ({len(mesh.faces)} faces, marched by blocks of {run.tiling.tile} voxels, no colours)")
    else:
        volume.save(out)
        print(f"wrote {out} ({volume.n_occupied} voxels)")
    return 0
