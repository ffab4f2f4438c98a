"""Voxel grids, volumes on them (occupancy, colours, scores) and automatic bounding boxes.

Convention (fixed): ``origin`` is the low corner of the box, voxels are cubes of side ``voxel_size``, arrays are
C-ordered ``[i, j, k]``, and voxel (i, j, k) has centre ``origin + (np.array([i, j, k]) + 0.5) * voxel_size``.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from .camera import Camera, image_rectangle_planes
from .errors import InputError, SceneFormatError
from .memory import check_allocation
from .outputs import write_with

_SMALLEST_NORMAL = float(np.finfo(np.float64).tiny)
# A voxel must span many float64 steps at the box's coordinates (~450 at this share) or its centres and faces round
# onto each other: a box at 1e308 with voxels of 1 has every vertex at 1e308.
_MIN_VOXEL_SHARE = 1e-13


def _real_scalar(value) -> int | float | None:
    """``value`` as a Python int or float when it is one real number (a Python or NumPy scalar, or a 0-d array), else
    None: bools, strings, None and sequences are not numbers here."""
    if isinstance(value, str | bytes):
        return None
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in "iuf":
        return None
    return array.item()


def _whole_number(value) -> int | None:
    """``value`` as an int when it is a finite whole number (``8``, ``np.int32(8)``, ``8.0``), else None."""
    number = _real_scalar(value)
    if number is None or not np.isfinite(number) or number != int(number):
        return None
    return int(number)


def _point(value, name: str) -> np.ndarray:
    """(3,) float64 finite world point, or InputError naming ``name``."""
    try:
        point = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        point = None
    if point is None or point.shape != (3,) or not np.all(np.isfinite(point)):
        raise InputError(f"{name} must be 3 finite numbers (x, y, z in world units), got {value!r}")
    return point


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of cubic voxels.

    Attributes:
        origin: (3,) float64 low corner of the box, world units.
        voxel_size: edge length of a voxel, world units.
        shape: (nx, ny, nz) voxel counts.
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = _point(self.origin, "origin")
        voxel_size = _real_scalar(self.voxel_size)
        if voxel_size is None or not np.isfinite(voxel_size) or voxel_size <= 0:
            raise InputError(f"voxel_size must be a positive finite number (world units), got {self.voxel_size!r}")
        if voxel_size < _SMALLEST_NORMAL:
            raise InputError(
                f"voxel_size {voxel_size!r} is below float64's normal range (subnormal: too few digits for voxel "
                "coordinates); rescale the scene"
            )
        try:
            shape = tuple(_whole_number(n) for n in self.shape)
        except TypeError:  # not a sequence
            shape = ()
        if len(shape) != 3 or any(n is None or n <= 0 for n in shape):
            raise InputError(f"shape must be 3 positive integers (nx, ny, nz), got {self.shape!r}")
        with np.errstate(over="ignore", invalid="ignore"):  # the box and one voxel around it (meshes pad by one)
            hi = origin + np.array(shape, dtype=np.float64) * voxel_size
            finite = np.all(np.isfinite(hi + voxel_size)) and np.all(np.isfinite(origin - voxel_size))
        if not finite:
            raise InputError(
                f"the grid's box from {origin.tolist()} with {shape} voxels of {voxel_size!r} overflows float64; "
                "rescale the scene"
            )
        reach = float(max(np.abs(origin).max(), np.abs(hi).max()))
        if voxel_size < _MIN_VOXEL_SHARE * reach:
            raise InputError(
                f"voxel_size {voxel_size!r} is below float64's resolution at the box's coordinates (up to {reach!r}): "
                "voxels there would collapse onto each other; move the scene nearer the origin or use larger voxels"
            )
        origin.setflags(write=False)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel_size", float(voxel_size))
        object.__setattr__(self, "shape", shape)

    @classmethod
    def from_bbox(cls, lo, hi, resolution: int) -> VoxelGrid:
        """A grid over the box ``[lo, hi]`` with ``resolution`` voxels along its longest side.

        The grid starts at ``lo``; along shorter sides it takes ``ceil(extent / voxel_size)`` voxels, so it covers
        the box (overshooting ``hi`` by less than one voxel).
        """
        lo, hi = _point(lo, "the bbox corner lo"), _point(hi, "the bbox corner hi")
        if np.any(hi <= lo):
            raise InputError(
                f"the bbox needs hi > lo on every axis (corners swapped?), got lo={lo.tolist()} hi={hi.tolist()}"
            )
        voxels = _whole_number(resolution)
        if voxels is None or voxels < 1:
            raise InputError(
                f"resolution must be a positive integer (voxels along the box's longest side), got {resolution!r}"
            )
        with np.errstate(over="ignore"):
            extent = hi - lo
        if not np.all(np.isfinite(extent)):
            raise InputError(f"the bbox {lo.tolist()} - {hi.tolist()} is too large for float64; rescale the scene")
        voxel_size = float(extent.max() / voxels)
        if voxel_size < _SMALLEST_NORMAL:
            raise InputError(
                f"the bbox {lo.tolist()} - {hi.tolist()} is too small for float64 at resolution {voxels} (voxels of "
                f"{voxel_size!r}, below the normal range); rescale the scene"
            )
        shape = tuple(max(1, math.ceil(side / voxel_size - 1e-9)) for side in extent)  # Python ints: no overflow
        return cls(lo, voxel_size, shape)

    @property
    def n_voxels(self) -> int:
        return math.prod(self.shape)

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the box the grid covers, world units."""
        return self.origin.copy(), self.from_index_space(self.shape)

    def padded(self, voxels: int = 1) -> VoxelGrid:
        """The grid grown by ``voxels`` voxels on every side (same voxel size; index i here is i + voxels there)."""
        return VoxelGrid(
            self.origin - voxels * self.voxel_size, self.voxel_size, tuple(n + 2 * voxels for n in self.shape)
        )

    def centers(self) -> np.ndarray:
        """(nx, ny, nz, 3) float64 voxel centres (checked against the memory budget)."""
        check_allocation(self.n_voxels * 3 * 8, f"voxel centres of a {self.shape} grid")
        axes = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_to_world(self, ijk) -> np.ndarray:
        """(N, 3) world centres of (N, 3) voxel indices (fractional indices allowed)."""
        return self.from_index_space(np.asarray(ijk, dtype=np.float64) + 0.5)

    def world_to_index(self, X) -> np.ndarray:
        """(N, 3) int64 index of the voxel holding each world point (may lie outside the grid)."""
        return np.floor(self.to_index_space(X)).astype(np.int64)

    def from_index_space(self, p) -> np.ndarray:
        """(N, 3) world points of (N, 3) *index-space* coordinates, the kernels' frame: voxel (i, j, k) spans
        [i, i + 1] x [j, j + 1] x [k, k + 1] there (its centre at i + 0.5, ...), one unit per voxel."""
        return self.origin + np.asarray(p, dtype=np.float64) * self.voxel_size

    def to_index_space(self, X) -> np.ndarray:
        """(N, 3) index-space coordinates (see :meth:`from_index_space`) of (N, 3) world points."""
        return (np.asarray(X, dtype=np.float64) - self.origin) / self.voxel_size

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, VoxelGrid)
            and self.shape == other.shape
            and self.voxel_size == other.voxel_size
            and np.array_equal(self.origin, other.origin)
        )

    def __hash__(self) -> int:
        return hash((self.shape, self.voxel_size, tuple(self.origin)))


@dataclass
class Volume:
    """A result on a voxel grid.

    Attributes:
        grid: the :class:`VoxelGrid`.
        occupancy: (nx, ny, nz) bool, True = solid.
        colors: (nx, ny, nz, 3) uint8 RGB, or None.
        score: (nx, ny, nz) float32 per-voxel score (e.g. photo-consistency), or None.
    """

    grid: VoxelGrid
    occupancy: np.ndarray
    colors: np.ndarray | None = None
    score: np.ndarray | None = None

    def __post_init__(self):
        shape = self.grid.shape
        self.occupancy = np.asarray(self.occupancy)
        if self.occupancy.shape != shape or self.occupancy.dtype != bool:
            raise InputError(
                f"occupancy must be bool of shape {shape}, got {self.occupancy.dtype} {self.occupancy.shape}"
            )
        if self.colors is not None:
            self.colors = np.asarray(self.colors)
            if self.colors.shape != (*shape, 3) or self.colors.dtype != np.uint8:
                raise InputError(
                    f"colors must be uint8 of shape {(*shape, 3)}, got {self.colors.dtype} {self.colors.shape}"
                )
        if self.score is not None:
            self.score = np.asarray(self.score, dtype=np.float32)
            if self.score.shape != shape:
                raise InputError(f"score must have shape {shape}, got {self.score.shape}")

    @property
    def n_occupied(self) -> int:
        return int(self.occupancy.sum())

    def occupied_bbox(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) world box of the occupied voxels (their outer faces), or None when empty."""
        first, last = np.zeros(3, int), np.zeros(3, int)
        for axis in range(3):  # the occupied slices along each axis (no voxel list: grids have 10^7+ voxels)
            others = tuple(a for a in range(3) if a != axis)
            slices = np.flatnonzero(np.any(self.occupancy, axis=others))
            if len(slices) == 0:
                return None
            first[axis], last[axis] = slices[0], slices[-1]
        return self.grid.from_index_space(first), self.grid.from_index_space(last + 1)

    def _extra_arrays(self) -> dict[str, np.ndarray]:
        """Further named arrays a subclass stores in its ``.npz`` (beside DESIGN.md's; :meth:`load` ignores them)."""
        return {}

    def save(self, path: str | Path) -> None:
        """Write the ``.npz`` of DESIGN.md (``occupancy``, ``origin``, ``voxel_size``, optional ``colors``,
        ``score``), via a temporary file and a rename.

        Raises:
            InputError: ``path`` is a folder or does not end in ``.npz``.
            ibmgpu.outputs.WriteError: (an OSError naming ``path``) it cannot be written: the folder is missing or a
            file, the disk is full, ...
        """
        path = Path(path)
        if path.is_dir():
            raise InputError(f"{path}: is a folder; give the grid a file name such as {path / 'volume.npz'}")
        if path.suffix.lower() != ".npz":
            raise InputError(
                f"{path}: a grid file is an .npz (a zip of arrays, what Volume.load reads); name it "
                f"{path.with_suffix('.npz').name}"
            )
        arrays = {
            "occupancy": self.occupancy,
            "origin": self.grid.origin.astype(np.float64),
            "voxel_size": np.float64(self.grid.voxel_size),
        }
        if self.colors is not None:
            arrays["colors"] = self.colors
        if self.score is not None:
            arrays["score"] = self.score.astype(np.float32)
        arrays.update(self._extra_arrays())

        def write(temporary: Path) -> None:
            with open(temporary, "wb") as f:
                np.savez_compressed(f, **arrays)

        write_with(path, write)  # OSErrors come out as WriteError naming path

    @classmethod
    def load(cls, path: str | Path) -> Volume:
        """Read a grid ``.npz`` (as :meth:`save` writes it; never unpickling anything).

        Raises:
            SceneFormatError: the file is missing, a folder, not an ``.npz`` (a ``.npy``, text, truncated), or a key
                is missing or malformed: ``occupancy`` must be 3-D bool (or integers 0 / 1), ``origin`` 3 finite
                numbers, ``voxel_size`` one positive normal number, the box finite; naming the file and the key.
        """
        path = Path(path)
        head = _grid_file_head(path)
        if head.startswith(b"\x93NUMPY"):
            raise SceneFormatError("a single-array .npy file, not a grid file (.npz, as Volume.save writes)", path)
        if not head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
            raise SceneFormatError("not a grid file (.npz, as Volume.save writes: a zip of .npy arrays)", path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [key for key in ("occupancy", "origin", "voxel_size") if key not in data.files]
                if missing:
                    raise SceneFormatError(f"not an ibmgpu grid file, missing keys {missing}", path)
                arrays = {key: _grid_array(data, key, path) for key in _GRID_KEYS if key in data.files}
        except SceneFormatError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
            raise SceneFormatError(f"not a readable grid file: truncated or corrupt ({error})", path) from None
        occupancy = arrays["occupancy"]
        if occupancy.ndim != 3:
            raise SceneFormatError(f"occupancy must be 3-D, got shape {occupancy.shape}", path)
        if occupancy.dtype != bool:
            if occupancy.dtype.kind not in "iu" or not np.all((occupancy == 0) | (occupancy == 1)):
                raise SceneFormatError(
                    f"occupancy must be bool (or integers 0 and 1), got {occupancy.dtype}"
                    + (" with other values" if occupancy.dtype.kind in "iu" else ""),
                    path,
                )
            occupancy = occupancy.astype(bool)
        voxel_size = arrays["voxel_size"]
        if voxel_size.size != 1 or voxel_size.ndim > 1:
            raise SceneFormatError(f"voxel_size must be one number, got shape {voxel_size.shape}", path)
        try:
            grid = VoxelGrid(arrays["origin"], voxel_size.reshape(()), occupancy.shape)
            return cls(grid, occupancy, arrays.get("colors"), arrays.get("score"))
        except InputError as error:
            raise SceneFormatError(str(error), path) from None

    def enclosed(self) -> np.ndarray:
        """(nx, ny, nz) bool: what the result's surface encloses; the occupancy itself (a voxel colouring's result
        adds the inside behind its shell)."""
        return self.occupancy

    def to_mesh(self, **options):
        """Marching-cubes surface of the occupancy (see :func:`ibmgpu.mesh.occupancy_to_mesh`)."""
        from .mesh import occupancy_to_mesh

        return occupancy_to_mesh(self, **options)


_GRID_KEYS = {  # key -> (dtype kinds it may have, what it must hold)
    "occupancy": ("biu", "bool (or integers 0 and 1)"),
    "origin": ("iuf", "3 numbers"),
    "voxel_size": ("iuf", "one number"),
    "colors": ("u", "uint8 RGB"),
    "score": ("iuf", "numbers"),
}


def _grid_file_head(path: Path) -> bytes:
    """The first bytes of a grid file, or a SceneFormatError: missing, a folder, unreadable."""
    try:
        with open(path, "rb") as f:
            return f.read(8)
    except FileNotFoundError:
        raise SceneFormatError("grid file not found", path) from None
    except IsADirectoryError:
        raise SceneFormatError("is a folder, not a grid file (.npz)", path) from None
    except OSError as error:
        raise SceneFormatError(f"cannot read the grid file ({error.strerror})", path) from None


def _grid_array(data, key: str, path: Path) -> np.ndarray:
    """Array ``key`` of an open grid ``.npz``, refused when its type is not one that key may have."""
    try:
        array = data[key]
    except ValueError as error:
        if "allow_pickle" in str(error):
            raise SceneFormatError(f"{key} is an array of Python objects, which grid files never hold", path) from None
        raise
    kinds, expected = _GRID_KEYS[key]
    if array.dtype.kind not in kinds:
        raise SceneFormatError(f"{key} must be {expected}, got an array of {array.dtype}", path)
    return array


def require_grid(grid, name: str = "grid") -> VoxelGrid:
    """``grid`` when it is a :class:`VoxelGrid`, else an InputError naming the argument ``name`` and the fix."""
    if isinstance(grid, VoxelGrid):
        return grid
    hint = f"; pass {name}=volume.grid for a Volume's grid" if isinstance(grid, Volume) else ""
    raise InputError(
        f"{name} must be an ibmgpu.VoxelGrid, e.g. VoxelGrid.from_bbox(lo, hi, resolution), "
        f"got {type(grid).__name__}{hint}"
    )


def require_volume(volume, name: str) -> Volume:
    """``volume`` when it is a :class:`Volume`, else an InputError naming the argument ``name``."""
    if isinstance(volume, Volume):
        return volume
    raise InputError(
        f"{name} must be an ibmgpu.Volume (e.g. the result of ibmgpu.visual_hull), got {type(volume).__name__}"
    )


def _box_of_halfspaces(planes: np.ndarray, what: str, unbounded_hint: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Exact axis-aligned box of the polyhedron ``{X : a X + d >= 0}`` by six linear programs (``unbounded_hint``:
    the cause to name when it is unbounded, else "pass an explicit bbox")."""
    from scipy.optimize import linprog

    normals = planes[:, :3]
    scale = np.linalg.norm(normals, axis=1, keepdims=True)
    A_ub, b_ub = -normals / scale, planes[:, 3] / scale[:, 0]
    lo, hi = np.empty(3), np.empty(3)
    for axis in range(3):
        for sign, out in ((1.0, lo), (-1.0, hi)):
            cost = np.zeros(3)
            cost[axis] = sign
            result = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * 3, method="highs")
            if result.status == 3:
                raise InputError(
                    f"{what} is unbounded along axis {'xyz'[axis]}"
                    + (f": {unbounded_hint}" if unbounded_hint else "; pass an explicit bbox (--bbox)")
                )
            if result.status != 0:
                raise InputError(f"{what} is empty (the views share no common volume); pass an explicit bbox (--bbox)")
            out[axis] = result.x[axis]
    return lo, hi


def grown_box(lo: np.ndarray, hi: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The box ``[lo, hi]`` grown by ``margin`` (a fraction of its size, 0..10) on each side."""
    if isinstance(margin, bool) or not isinstance(margin, int | float | np.number) or not 0 <= margin <= 10:
        raise InputError(f"margin must be a fraction of the box size in 0..10, got {margin!r}")
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def common_view_box(cameras: Sequence[Camera], *, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Box of the volume every camera sees (the intersection of the view frusta), grown by ``margin`` of its size.

    Raises:
        ValueError: a camera lacks an image size, or the intersection is empty or unbounded.
    """
    if not cameras:
        raise InputError("common_view_box needs at least one camera")
    planes = np.vstack([camera.frustum_planes() for camera in cameras])
    lo, hi = _box_of_halfspaces(planes, "the intersection of the camera frusta")
    return grown_box(lo, hi, margin)


def silhouette_box(cameras: Sequence[Camera], masks, *, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Box of the intersection of the cones through each silhouette's bounding rectangle.

    The result contains the visual hull. A silhouette touching an image border may continue beyond it, so that side
    of the rectangle imposes nothing (objects partly out of view stay whole).

    Args:
        cameras: V cameras with image sizes.
        masks: V masks, each (H, W) bool (a list or a lazy sequence).
        margin: fraction of the box size added on each side.

    Raises:
        ValueError: a mask is empty or of the wrong size, or the cones leave the box unbounded.
    """
    if len(cameras) != len(masks) or not cameras:
        raise InputError(f"silhouette_box: {len(cameras)} cameras but {len(masks)} masks")
    planes, touching_views = [], []
    for view, camera in enumerate(cameras):
        mask = np.asarray(masks[view], dtype=bool)
        if mask.shape != (camera.height, camera.width):
            raise InputError(f"mask {view} has shape {mask.shape}, its camera is {camera.height}x{camera.width}")
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        if len(rows) == 0:
            raise InputError(f"mask {view} is empty: the object is not seen in that view; drop it (--views)")
        u0, u1, v0, v1 = cols[0] - 0.5, cols[-1] + 0.5, rows[0] - 0.5, rows[-1] + 0.5
        sides = image_rectangle_planes(camera, u0, v0, u1, v1)
        touches = [cols[0] == 0, cols[-1] == camera.width - 1, rows[0] == 0, rows[-1] == camera.height - 1]
        planes.extend(plane for plane, touching in zip(sides, touches, strict=True) if not touching)
        planes.append(camera.P[2])  # in front of the camera
        if any(touches):
            touching_views.append(view)
    hint = ""
    if touching_views:
        shown = ", ".join(map(str, touching_views[:8])) + (", ..." if len(touching_views) > 8 else "")
        hint = (
            f"the silhouettes touch the image border in {len(touching_views)} of {len(cameras)} views ({shown}), so "
            "those sides impose nothing and the cones do not close (speckle or noise in the masks?); clean the "
            "masks or give the box (--bbox)"
        )
    lo, hi = _box_of_halfspaces(np.array(planes), "the intersection of the silhouette cones", hint)
    return grown_box(lo, hi, margin)


@dataclass
class ChoicesVolume(Volume):
    """A :class:`Volume` with the automatic choices of the run that made it (each value with its source): :meth:`save`
    writes them into the ``.npz`` too, under the subclass's ``CHOICES_KEY`` (a JSON string, :func:`choices_entry`;
    :meth:`Volume.load` ignores it, :meth:`load_choices` reads it)."""

    choices: dict = field(default_factory=dict)
    CHOICES_KEY: ClassVar[str] = "choices"

    def _extra_arrays(self) -> dict[str, np.ndarray]:
        return {self.CHOICES_KEY: choices_entry(self.choices)} if self.choices else {}

    @classmethod
    def load_choices(cls, path: str | Path) -> dict:
        """The choices a grid ``.npz`` written by this class holds ({} when none)."""
        return stored_choices(path, cls.CHOICES_KEY)


def choices_entry(choices: dict) -> np.ndarray:
    """A run's automatic choices as an ``.npz`` entry: a JSON string (NumPy scalars written as numbers)."""
    import json

    return np.array(json.dumps(choices, default=lambda value: value.item() if hasattr(value, "item") else str(value)))


def stored_choices(path: str | Path, key: str) -> dict:
    """The choices a grid ``.npz`` holds under ``key`` (:func:`choices_entry`; {} when it holds none)."""
    import json

    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data[key])) if key in data.files else {}
