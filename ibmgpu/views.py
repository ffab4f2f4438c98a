"""The views of a reconstruction as the kernels take them, checked once for every family (visual hull,
photo-consistency, graph cut, stereo): cameras, silhouettes and images validated against each other and stacked,
the projections of voxel index space, and what the cameras see of a box.

Every function raises :class:`~ibmgpu.errors.InputError` naming the view and the fix; the kernels trust what comes
out of here.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .camera import Camera, stack_projections
from .errors import InputError
from .grid import VoxelGrid
from .io.images import to_grey
from .memory import check_allocation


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
        mask = np.asarray(masks[view])
        if mask.shape != (height, width):
            raise InputError(f"mask {view} has shape {mask.shape}, but its camera's image is {height}x{width}")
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
                f"mask {view} is all object: it constrains nothing, which usually means a wrong "
                "silhouette threshold; fix the silhouettes or drop the view (--views)"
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
        image = np.asarray(images[view])
        if image.shape != (height, width, 3) or image.dtype != np.uint8:
            raise InputError(
                f"image {view} is {image.dtype} {image.shape}; its camera needs ({height}, {width}, 3) uint8 RGB"
            )
        stack[view] = image
    return stack


def grey_image(camera: Camera, image, view: int) -> np.ndarray:
    """(H, W) float32 grey levels (0..255 for 8-bit input) of view ``view``'s RGB (H, W, 3) or grey (H, W) image,
    checked against its camera's image size when the camera has one."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or image.dtype.kind not in "biuf":
        raise InputError(f"image {view} is {image.dtype} {image.shape}: images are (H, W, 3) RGB or (H, W) grey")
    if image.dtype.kind == "f" and not np.all(np.isfinite(image)):
        raise InputError(f"image {view} contains NaN or infinity")
    if camera.image_size is not None and image.shape[:2] != camera.image_size[::-1]:
        width, height = camera.image_size
        raise InputError(f"image {view} is {image.shape[1]}x{image.shape[0]}, its camera {width}x{height}")
    if image.dtype not in (np.uint8, np.uint16, np.float32):  # the types the colour conversion takes
        image = image.astype(np.float32)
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
