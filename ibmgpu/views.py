"""The views of a reconstruction as the kernels take them, checked once for every family (visual hull,
photo-consistency, graph cut, stereo): cameras, silhouettes and images validated against each other and stacked,
the projections of voxel index space, and what the cameras see of a box.

Every function raises :class:`~ibmgpu.errors.InputError` naming the view and the fix; the kernels trust what comes
out of here.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import sys
from collections.abc import Sequence

import numpy as np

from .camera import Camera, stack_projections
from .errors import InputError
from .grid import VoxelGrid
from .io.images import to_grey
from .memory import check_allocation


def real_number(value) -> int | float | None:
    """``value`` as a Python int or float when it is one real number (Python or NumPy scalar, or a 0-d array of
    numbers), else None: bools, strings, None and sequences are not numbers here."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iuf":
        value = value.item()
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        return None
    return int(value) if isinstance(value, numbers.Integral) else float(value)


def _finite(number: int | float) -> bool:
    return isinstance(number, int) or math.isfinite(number)  # Python ints are finite, however large


def _interval(at_least, above, at_most, below) -> str:
    """The text of a range, for messages: " in [0, 1)", " >= 1", " < 5" or ""."""
    low, high = (at_least if above is None else above), (at_most if below is None else below)
    if low is not None and high is not None:
        return f" in {'[' if above is None else '('}{low:g}, {high:g}{']' if below is None else ')'}"
    if low is not None:
        return f" {'>=' if above is None else '>'} {low:g}"
    if high is not None:
        return f" {'<=' if below is None else '<'} {high:g}"
    return ""


def check_number(
    value,
    name: str,
    *,
    at_least: float | None = None,
    above: float | None = None,
    at_most: float | None = None,
    below: float | None = None,
    whole: bool = False,
    unit: str = "",
) -> int | float:
    """``value`` when it is a finite real number (a whole one of an integer type when ``whole``) within the bounds,
    else InputError ``"{name} must be [a number] in [lo, hi) {unit}, got {value!r}"``.

    Bools, strings, None, NaN and sequences are refused whatever the bounds: an option that takes a number never
    takes ``True`` or ``"5"``.
    """
    number = real_number(value)
    integral = isinstance(number, int)
    good = number is not None and (integral or not whole) and _finite(number)
    if good:
        good = (
            (at_least is None or number >= at_least)
            and (above is None or number > above)
            and (at_most is None or number <= at_most)
            and (below is None or number < below)
        )
    if good:
        return number
    kind = "a whole number" if whole else ""
    if number is None or not _finite(number):
        kind = kind or ("a number" if number is None else "a finite number")
    condition = " ".join(part for part in (kind, _interval(at_least, above, at_most, below).strip(), unit) if part)
    raise InputError(f"{name} must be {condition}, got {value!r}")


def check_numbers(value, name: str, count: int, meaning: str) -> tuple[float, ...]:
    """``value`` as ``count`` finite floats (a tuple, list or 1-d array of numbers), else InputError
    ``"{name} must be {meaning}, got {value!r}"`` (``meaning``: "(near, far): 2 positive depths")."""
    if isinstance(value, str | bytes) or not hasattr(value, "__len__") or len(value) != count:
        raise InputError(f"{name} must be {meaning}, got {value!r}")
    numbers_ = [real_number(v) for v in value]
    if any(n is None or not (_finite(n) and abs(n) <= sys.float_info.max) for n in numbers_):
        raise InputError(f"{name} must be {meaning} (finite numbers), got {value!r}")
    return tuple(float(n) for n in numbers_)


def check_flag(value, name: str) -> bool:
    """``value`` when it is True or False (Python or NumPy bool), else InputError: ``"no"`` and ``0`` are not
    switches."""
    if not isinstance(value, bool | np.bool_):
        raise InputError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_choice(value, name: str, choices: Sequence[str]) -> str:
    """``value`` when it is one of the strings ``choices``, else InputError listing them."""
    if not isinstance(value, str) or value not in choices:
        raise InputError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_callback(value, name: str) -> None:
    """Raise InputError unless ``value`` is None or callable."""
    if value is not None and not callable(value):
        raise InputError(f"{name} must be a function (or None), got {type(value).__name__} {value!r}")


def as_array(value, name: str) -> np.ndarray:
    """``np.asarray(value)``, or InputError naming ``name`` when it is no array (ragged nested lists)."""
    try:
        return np.asarray(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} is not an array (got {type(value).__name__})") from None


def as_points(points, name: str = "points") -> np.ndarray:
    """(N, 3) contiguous float64 world points, or InputError naming ``name`` (not numbers, or another shape)."""
    try:
        points = np.ascontiguousarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be an (N, 3) array of numbers, got {type(points).__name__}") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {points.shape}")
    return points


# what every image-based pass says of an image that is not 8-bit
EIGHT_BIT = (
    "takes 8-bit (uint8) images; convert it to 8 bits first (e.g. 16-bit: image >> 8; float 0..1: "
    "np.clip(image * 255, 0, 255).astype(np.uint8))"
)


def make_options(options_class, options: dict, what: str):
    """``options_class(**options)``, or InputError naming the unknown keyword and the fields there are (a typo
    is bad input, not a TypeError)."""
    fields = [field.name for field in dataclasses.fields(options_class)]
    unknown = [name for name in options if name not in fields]
    if unknown:
        raise InputError(f"{what} has no option {unknown[0]!r}; its options are {', '.join(fields)}")
    return options_class(**options)


def check_cameras(cameras, what: str, *, sized: bool = True) -> list[Camera]:
    """The cameras as a list: at least one, each a :class:`Camera`, each with its image size when ``sized``.

    Args:
        cameras: a sequence of V cameras. what: the computation that needs them, for messages ("the visual hull").
    """
    if isinstance(cameras, Camera):
        raise InputError(f"{what} needs a list of cameras, got one Camera: pass [camera]")
    try:
        cameras = list(cameras)
    except TypeError:
        raise InputError(f"{what} needs a sequence of ibmgpu.Camera, got {type(cameras).__name__}") from None
    if not cameras:
        raise InputError(f"{what} needs at least one view, got no cameras")
    for view, camera in enumerate(cameras):
        if not isinstance(camera, Camera):
            raise InputError(f"camera {view} is a {type(camera).__name__}, not an ibmgpu.Camera (Camera(K, R, t))")
        if sized and camera.image_size is None:
            raise InputError(
                f"camera {view} has no image size: {what} needs it; build the camera with width= and height="
            )
    return cameras


def common_image_size(cameras: Sequence[Camera], what: str) -> tuple[int, int]:
    """(width, height) shared by all the (sized) cameras, or InputError listing the sizes found."""
    sizes = {camera.image_size for camera in cameras}
    if len(sizes) > 1:
        raise InputError(f"{what} needs one image size for all views, got {sorted(sizes)}; resize the images")
    return sizes.pop()


def check_per_view(items, name: str, n_views: int) -> None:
    """Raise InputError unless ``items`` (named ``name``: "images", "masks") is a sequence (list, lazy sequence or
    stacked array) of one entry per view."""
    if isinstance(items, str | bytes) or not (hasattr(items, "__len__") and hasattr(items, "__getitem__")):
        raise InputError(f"{name} must be a sequence of one array per camera, got {type(items).__name__}")
    if len(items) != n_views:
        raise InputError(f"{n_views} cameras but {len(items)} {name}")


def stack_silhouettes(cameras, masks, *, what: str = "the visual hull") -> np.ndarray:
    """Validate masks against their cameras and stack them.

    Args:
        cameras: V sized cameras of one image size. masks: V (H, W) arrays (bool or numbers), non-zero = object.

    Returns:
        (V, H, W) uint8, 1 = object.

    Raises:
        InputError: counts differ, a mask has the wrong size or type, is empty or is all object, or the views
            differ in size.
    """
    cameras = check_cameras(cameras, what)
    check_per_view(masks, "masks", len(cameras))
    width, height = common_image_size(cameras, what)
    check_allocation(len(cameras) * height * width, "silhouette stack")
    stack = np.empty((len(cameras), height, width), np.uint8)
    for view in range(len(cameras)):
        mask = as_array(masks[view], f"mask {view}")
        if mask.shape != (height, width):
            raise InputError(
                f"mask {view} has shape {mask.shape} (rows, columns), but its camera's image has ({height}, {width}): "
                f"{width}x{height} pixels"
            )
        if mask.dtype.kind not in "biuf":
            raise InputError(f"mask {view} is {mask.dtype}: masks are bool or numbers (non-zero = object)")
        stack[view] = mask != 0
        area = int(np.count_nonzero(stack[view]))
        if area == 0:
            raise InputError(
                f"mask {view} is empty: the object is not seen there; fix the silhouettes or drop the view (--views)"
            )
        if area == mask.size:
            raise InputError(
                f"mask {view} is all object (no zero pixel), so it constrains nothing: a mask marks the background "
                "with 0 and the object with any other value (a mask file that is white or opaque everywhere, or a "
                "silhouette level that takes the backdrop for object, covers the whole frame); fix the masks or drop "
                "the view (--views)"
            )
    return stack


def stack_images(cameras, images, *, what: str = "photo-consistency") -> np.ndarray:
    """Validate RGB images against their cameras and stack them.

    Args:
        cameras: V sized cameras of one image size. images: V (H, W, 3) uint8 RGB.

    Returns:
        (V, H, W, 3) uint8.
    """
    cameras = check_cameras(cameras, what)
    check_per_view(images, "images", len(cameras))
    width, height = common_image_size(cameras, what)
    check_allocation(len(cameras) * height * width * 4, "image stack and occlusion maps")
    stack = np.empty((len(cameras), height, width, 3), np.uint8)
    for view in range(len(cameras)):
        image = as_array(images[view], f"image {view}")
        if image.dtype != np.uint8:
            raise InputError(f"image {view} is {image.dtype} {image.shape}: {what} {EIGHT_BIT}")
        if image.shape != (height, width, 3):
            raise InputError(
                f"image {view} is {image.dtype} {image.shape}; its camera needs ({height}, {width}, 3) uint8 RGB"
            )
        stack[view] = image
    return stack


def grey_image(camera: Camera, image, view: int, what: str = "the plane sweep") -> np.ndarray:
    """(H, W) float32 grey levels 0..255 of view ``view``'s 8-bit RGB (H, W, 3) or grey (H, W) image, checked against
    its camera's image size when the camera has one. Other types (uint16, float) are refused, as by
    :func:`stack_images`: their scale (0..65535, 0..1) would silently change the costs."""
    image = as_array(image, f"image {view}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or 0 in image.shape:
        raise InputError(f"image {view} is {image.dtype} {image.shape}: images are (H, W, 3) RGB or (H, W) grey")
    if image.dtype != np.uint8:
        raise InputError(f"image {view} is {image.dtype} {image.shape}: {what} {EIGHT_BIT}")
    if camera.image_size is not None and image.shape[:2] != camera.image_size[::-1]:
        width, height = camera.image_size
        raise InputError(f"image {view} is {image.shape[1]}x{image.shape[0]}, its camera {width}x{height}")
    return to_grey(image)


def index_projections(cameras: Sequence[Camera], grid: VoxelGrid) -> np.ndarray:
    """(V, 3, 4) float64 ``Q = P @ T``: projections of the grid's index space (:meth:`VoxelGrid.from_index_space`:
    voxel (i, j, k) has its centre at (i + 0.5, j + 0.5, k + 0.5)); the third row stays the depth."""
    T = np.eye(4)
    T[:3, :3] *= grid.voxel_size
    T[:3, 3] = grid.origin
    return stack_projections(cameras) @ T


def box_corners(lo, hi) -> np.ndarray:
    """(8, 3) float64 corners of the box ``[lo, hi]``, x slowest: (lo lo lo), (lo lo hi), ..., (hi hi hi)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def check_box_is_seen(cameras: Sequence[Camera], grid: VoxelGrid) -> None:
    """Raise InputError when no camera's view frustum meets the grid's box."""
    lo, hi = grid.bbox
    corners = box_corners(lo, hi)
    for camera in cameras:
        planes = camera.frustum_planes()
        if not np.any(np.all(corners @ planes[:, :3].T + planes[:, 3] < 0, axis=0)):
            return  # no frustum plane separates the box from this camera's view
    raise InputError(f"no camera sees the box {lo.tolist()} - {hi.tolist()}: check --bbox and the cameras")
