"""A small honest renderer for looking at results: coloured voxels splatted into a camera with a z-buffer.

Each occupied voxel with a colour becomes a square of its projected size, drawn far to near so the nearest wins;
pixels no voxel covers keep the background. Good for checking a model by eye (``--render out.png``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import InputError
from .grid import Volume, require_volume
from .views import as_array, check_flag, check_numbers


def _check_view(volume, camera, background, what: str) -> tuple[Volume, np.ndarray]:
    """The volume, and the background as (3,) uint8, or InputError naming the argument."""
    volume = require_volume(volume, "volume")
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be an ibmgpu.Camera, got {type(camera).__name__}")
    if camera.image_size is None:
        raise InputError(f"{what} needs a camera with an image size")
    colour = np.array(check_numbers(background, "background", 3, "an (r, g, b) colour with values 0..255"))
    if np.any(colour < 0) or np.any(colour > 255):
        raise InputError(f"background must be an (r, g, b) colour with values 0..255, got {background!r}")
    return volume, np.round(colour).astype(np.uint8)


def render_voxels(volume: Volume, camera: Camera, *, background=(255, 255, 255), only_coloured: bool = True):
    """(H, W, 3) uint8 image of the volume's voxels seen by ``camera``.

    Args:
        volume: a :class:`Volume` with ``colors`` (voxels without a colour are grey, or skipped when
            ``only_coloured`` and a ``score`` marks which were coloured).
        camera: a camera with an image size.
    """
    volume, background = _check_view(volume, camera, background, "render_voxels")
    check_flag(only_coloured, "only_coloured")
    width, height = camera.image_size
    image = np.empty((height, width, 3), np.uint8)
    image[:] = background
    occupied = volume.occupancy.copy()
    if only_coloured and volume.score is not None:
        occupied &= np.isfinite(volume.score)
    indices = np.argwhere(occupied)
    if len(indices) == 0:
        return image
    grid = volume.grid
    centres = grid.index_to_world(indices)
    colours = (
        volume.colors[tuple(indices.T)] if volume.colors is not None else np.full((len(indices), 3), 160, np.uint8)
    )
    pixels, depth = camera.project(centres)
    front = depth > 0
    pixels, depth, colours = pixels[front], depth[front], colours[front]
    radius = np.maximum(0.5 * camera.K[0, 0] * grid.voxel_size / depth, 0.5)  # half the projected voxel size
    reach = int(np.ceil(radius.max()))
    flat, depths, splat_colours = [], [], []
    for dv in range(-reach, reach + 1):
        for du in range(-reach, reach + 1):
            inside = (abs(du) <= radius + 0.5) & (abs(dv) <= radius + 0.5)
            u = np.floor(pixels[inside, 0] + du + 0.5).astype(np.int64)
            v = np.floor(pixels[inside, 1] + dv + 0.5).astype(np.int64)
            ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
            flat.append(v[ok] * width + u[ok])
            depths.append(depth[inside][ok])
            splat_colours.append(colours[inside][ok])
    flat, depths, splat_colours = np.concatenate(flat), np.concatenate(depths), np.concatenate(splat_colours)
    order = np.lexsort((-depths, flat))  # per pixel, the nearest splat last
    flat, splat_colours = flat[order], splat_colours[order]
    last = np.r_[flat[1:] != flat[:-1], True]  # the final entry of each pixel's run: its nearest splat
    image.reshape(-1, 3)[flat[last]] = splat_colours[last]
    return image


def render_shaded(volume: Volume, camera: Camera, *, background=(255, 255, 255)) -> np.ndarray:
    """(H, W, 3) uint8 image of the volume's shape: voxels shaded by a headlight (Lambert, normals from the
    gradient of the smoothed occupancy), for results without colours (e.g. a graph cut's solid)."""
    import scipy.ndimage

    volume, _ = _check_view(volume, camera, background, "render_shaded")
    smooth = scipy.ndimage.gaussian_filter(volume.occupancy.astype(np.float32), 1.0)
    gradient = np.stack(np.gradient(smooth), axis=-1)
    index = np.argwhere(volume.occupancy)
    normals = -gradient[tuple(index.T)]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    centres = volume.grid.index_to_world(index)
    towards = camera.center - centres
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    shade = 40 + 215 * np.clip(np.sum(normals * towards, axis=1), 0, 1)
    colors = np.zeros((*volume.grid.shape, 3), np.uint8)
    colors[tuple(index.T)] = shade.astype(np.uint8)[:, None]
    return render_voxels(Volume(volume.grid, volume.occupancy, colors), camera, background=background)


def save_png(image: np.ndarray, path: str | Path) -> None:
    """Write an RGB image as PNG, atomically."""
    import cv2

    from .outputs import write_bytes

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"{path}: renders are written as .png")
    image = as_array(image, "the image")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or 0 in image.shape:
        raise InputError(f"{path}: the image to write must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    write_bytes(path, data.tobytes())
