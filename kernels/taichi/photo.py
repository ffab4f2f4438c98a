"""Photo-consistency kernels (Taichi): colour statistics of unoccluded voxel footprints, occlusion marking.

Contract: ``ibmgpu.kernels.numpy.photo``. Per-view colour sums are integers (exact); the statistics across views
are float32.
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..contract import NO_OWNER, PHOTO_FLAT, PHOTO_PATCH_RADIUS, PHOTO_PATCH_SIDE, PHOTO_PATCH_VALUES
from ._common import pixel_index, project, projected_bounds, to_device

rect4 = ti.types.vector(4, ti.i32)


@ti.func
def clipped_footprint(Q: ti.template(), view: ti.i32, voxel: ti.math.vec3, height: ti.i32, width: ti.i32) -> rect4:
    """(r0, c0, r1, c1): the voxel's footprint clipped to the image; r0 > r1 when behind or off the image."""
    bounds = projected_bounds(Q, view, voxel, 1.0)
    r0 = ti.max(pixel_index(bounds[3], height), 0)
    r1 = ti.min(pixel_index(bounds[4], height), height - 1)
    c0 = ti.max(pixel_index(bounds[1], width), 0)
    c1 = ti.min(pixel_index(bounds[2], width), width - 1)
    if bounds[0] < 8 or c0 > c1:
        r0, r1 = 1, 0
    return rect4(r0, c0, r1, c1)


@ti.kernel
def layer_consistency_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=3),
    images: ti.types.ndarray(dtype=ti.u8, ndim=4),
    occlusion: ti.types.ndarray(dtype=ti.u8, ndim=3),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    owner: ti.types.ndarray(dtype=ti.i32, ndim=3),
    rects: ti.types.ndarray(dtype=ti.i32, ndim=3),
    active_views: ti.types.ndarray(dtype=ti.u8, ndim=1),
    mean: ti.types.ndarray(dtype=ti.f32, ndim=2),
    spread: ti.types.ndarray(dtype=ti.f32, ndim=1),
    n_pixels: ti.types.ndarray(dtype=ti.i32, ndim=1),
    n_views: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    for n in range(rects.shape[0]):
        # sums over views of the per-view mean colours, shifted by the first view's (no float32 cancellation when
        # the views agree: the spread of identical colours stays 0)
        shift = ti.math.vec3(0.0)
        total = ti.math.vec3(0.0)
        total_sq = ti.math.vec3(0.0)
        count, views_used = 0, 0
        for view in range(Q.shape[0]):
            if active_views[view] != 0:
                rect = rect4(rects[n, view, 0], rects[n, view, 1], rects[n, view, 2], rects[n, view, 3])
                view_sum = ti.math.ivec3(0)
                view_count = 0
                for r, c in ti.ndrange((rect[0], rect[2] + 1), (rect[1], rect[3] + 1)):
                    if occlusion[view, r, c] == 0 and owner[view, r, c] == n:
                        owner[view, r, c] = NO_OWNER  # read once: leave the buffers clean for the next layer
                        depth[view, r, c] = ti.math.inf
                        view_sum += ti.math.ivec3(images[view, r, c, 0], images[view, r, c, 1], images[view, r, c, 2])
                        view_count += 1
                if view_count > 0:
                    view_mean = ti.cast(view_sum, ti.f32) / view_count
                    if views_used == 0:
                        shift = view_mean
                    total += view_mean - shift
                    total_sq += (view_mean - shift) * (view_mean - shift)
                    count += view_count
                    views_used += 1
        safe = ti.cast(ti.max(views_used, 1), ti.f32)
        m = total / safe
        variance = ti.max(total_sq / safe - m * m, 0.0)
        m += shift
        for channel in ti.static(range(3)):
            mean[n, channel] = m[channel]
        spread[n] = ti.sqrt((variance[0] + variance[1] + variance[2]) / 3.0)
        n_pixels[n] = count
        n_views[n] = views_used


@ti.func
def centre_depth(Q: ti.template(), view: ti.i32, voxel: ti.math.vec3) -> ti.f32:
    c = voxel + 0.5
    return Q[view, 2, 0] * c[0] + Q[view, 2, 1] * c[1] + Q[view, 2, 2] * c[2] + Q[view, 2, 3]


@ti.kernel
def splat_depth_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=3),
    occlusion: ti.types.ndarray(dtype=ti.u8, ndim=3),
    voxels: ti.types.ndarray(dtype=ti.i32, ndim=2),
    active_views: ti.types.ndarray(dtype=ti.u8, ndim=1),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    rects: ti.types.ndarray(dtype=ti.i32, ndim=3),
    zs: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    """Nearest depth per pixel; each (voxel, view) footprint and depth are kept so the later passes of the layer
    use exactly these values (recomputing them in another kernel could round differently)."""
    height, width = occlusion.shape[1], occlusion.shape[2]
    for n, view in ti.ndrange(voxels.shape[0], Q.shape[0]):
        rect = rect4(1, 0, 0, -1)  # empty unless the view sees the voxel
        z = ti.math.inf
        if active_views[view] != 0:
            voxel = ti.math.vec3(voxels[n, 0], voxels[n, 1], voxels[n, 2])
            rect = clipped_footprint(Q, view, voxel, height, width)
            z = centre_depth(Q, view, voxel)
            for r, c in ti.ndrange((rect[0], rect[2] + 1), (rect[1], rect[3] + 1)):
                if occlusion[view, r, c] == 0:
                    ti.atomic_min(depth[view, r, c], z)
        for corner in ti.static(range(4)):
            rects[n, view, corner] = rect[corner]
        zs[n, view] = z


@ti.kernel
def splat_owner_kernel(
    occlusion: ti.types.ndarray(dtype=ti.u8, ndim=3),
    rects: ti.types.ndarray(dtype=ti.i32, ndim=3),
    zs: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    owner: ti.types.ndarray(dtype=ti.i32, ndim=3),
):
    for n, view in ti.ndrange(rects.shape[0], rects.shape[1]):
        z = zs[n, view]
        for r, c in ti.ndrange((rects[n, view, 0], rects[n, view, 2] + 1), (rects[n, view, 1], rects[n, view, 3] + 1)):
            if occlusion[view, r, c] == 0 and depth[view, r, c] == z:
                ti.atomic_max(owner[view, r, c], n)  # ties: the highest index, as in the reference


patch_vector = ti.types.vector(PHOTO_PATCH_VALUES, ti.f32)  # RGB, pixel by pixel


@ti.kernel
def layer_ncc_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=3),
    images: ti.types.ndarray(dtype=ti.u8, ndim=4),
    occlusion: ti.types.ndarray(dtype=ti.u8, ndim=3),
    owner: ti.types.ndarray(dtype=ti.i32, ndim=3),
    voxels: ti.types.ndarray(dtype=ti.i32, ndim=2),
    active_views: ti.types.ndarray(dtype=ti.u8, ndim=1),
    ncc: ti.types.ndarray(dtype=ti.f32, ndim=1),
    n_views: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    height, width = ti.cast(images.shape[1], ti.f32), ti.cast(images.shape[2], ti.f32)
    for n in range(voxels.shape[0]):
        total = patch_vector(0.0)
        used = 0
        X = ti.math.vec3(voxels[n, 0] + 0.5, voxels[n, 1] + 0.5, voxels[n, 2] + 0.5)
        for view in range(Q.shape[0]):
            if active_views[view] != 0:
                p = project(Q, view, X)
                u_inside = p[0] >= PHOTO_PATCH_RADIUS - 0.5 and p[0] < width - PHOTO_PATCH_RADIUS - 0.5
                v_inside = p[1] >= PHOTO_PATCH_RADIUS - 0.5 and p[1] < height - PHOTO_PATCH_RADIUS - 0.5
                if p[2] > 0.0 and u_inside and v_inside:  # the whole patch inside the image
                    r = ti.cast(ti.floor(p[1] + 0.5), ti.i32)
                    c = ti.cast(ti.floor(p[0] + 0.5), ti.i32)
                    if occlusion[view, r, c] == 0:
                        patch = patch_vector(0.0)
                        for index in ti.static(range(PHOTO_PATCH_VALUES)):
                            pixel = index // 3
                            row = r + pixel // PHOTO_PATCH_SIDE - PHOTO_PATCH_RADIUS
                            column = c + pixel % PHOTO_PATCH_SIDE - PHOTO_PATCH_RADIUS
                            patch[index] = ti.cast(images[view, row, column, index % 3], ti.f32)
                        patch -= patch.sum() / PHOTO_PATCH_VALUES
                        norm = patch.norm()
                        if norm > PHOTO_FLAT:
                            total += patch / norm
                            used += 1
        score = 1.0
        if used >= 2:
            score = (used * total.dot(total) / (used * used) - 1.0) / (used - 1)
        ncc[n] = score
        n_views[n] = used


@ti.kernel
def mark_occlusion_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=3),
    occlusion: ti.types.ndarray(dtype=ti.u8, ndim=3),
    voxels: ti.types.ndarray(dtype=ti.i32, ndim=2),
    active_views: ti.types.ndarray(dtype=ti.u8, ndim=1),
):
    height, width = occlusion.shape[1], occlusion.shape[2]
    for n, view in ti.ndrange(voxels.shape[0], Q.shape[0]):
        if active_views[view] != 0:
            rect = clipped_footprint(Q, view, ti.math.vec3(voxels[n, 0], voxels[n, 1], voxels[n, 2]), height, width)
            for r, c in ti.ndrange((rect[0], rect[2] + 1), (rect[1], rect[3] + 1)):
                occlusion[view, r, c] = ti.u8(1)


@dataclass
class PhotoViews:
    """The views of one colouring / carving run (Taichi ndarrays on CUDA); the buffers are updated in place."""

    Q: object
    images: object
    occlusion: object
    depth: object
    owner: object
    background: object
    rects: object = None  # (N, V, 4) footprints of the layer last splatted, and their depths (N, V)
    zs: object = None


def upload_photo_views(Q, images, background, *, device="cpu") -> PhotoViews:
    shape = images.shape[:3]
    arrays = [
        np.ascontiguousarray(Q, np.float32),
        np.ascontiguousarray(images),
        background.copy(),
        np.full(shape, np.inf, np.float32),  # cleared again by layer_consistency
        np.full(shape, NO_OWNER, np.int32),
        np.ascontiguousarray(background),
    ]
    if device == "cpu":  # NumPy arrays are used in place on the CPU
        return PhotoViews(*arrays)
    dtypes = [ti.f32, ti.u8, ti.u8, ti.f32, ti.i32, ti.u8]
    return PhotoViews(*(to_device(array, dtype) for array, dtype in zip(arrays, dtypes, strict=True)))


def reset_occlusion(views, *, device="cpu") -> None:
    if isinstance(views.occlusion, np.ndarray):
        views.occlusion[...] = views.background
    else:
        views.occlusion.copy_from(views.background)


def splat_layer(views, voxels, active_views, *, device="cpu") -> None:
    n_views = views.Q.shape[0]
    views.rects = np.empty((len(voxels), n_views, 4), np.int32)
    views.zs = np.empty((len(voxels), n_views), np.float32)
    if len(voxels):
        if device != "cpu":  # keep the layer's footprints on the GPU between its passes
            views.rects, views.zs = ti.ndarray(ti.i32, views.rects.shape), ti.ndarray(ti.f32, views.zs.shape)
        splat_depth_kernel(
            views.Q,
            views.occlusion,
            np.ascontiguousarray(voxels, np.int32),
            np.ascontiguousarray(active_views, np.uint8),
            views.depth,
            views.rects,
            views.zs,
        )
        splat_owner_kernel(views.occlusion, views.rects, views.zs, views.depth, views.owner)


def layer_ncc(views, voxels, active_views, *, device="cpu"):
    ncc = np.ones(len(voxels), np.float32)
    n_views = np.zeros(len(voxels), np.int32)
    if len(voxels):
        layer_ncc_kernel(
            views.Q,
            views.images,
            views.occlusion,
            views.owner,
            np.ascontiguousarray(voxels, np.int32),
            np.ascontiguousarray(active_views, np.uint8),
            ncc,
            n_views,
        )
    return ncc, n_views


def layer_consistency(views, voxels, active_views, *, device="cpu"):
    n = len(voxels)
    mean = np.zeros((n, 3), np.float32)
    spread = np.zeros(n, np.float32)
    n_pixels = np.zeros(n, np.int32)
    n_views = np.zeros(n, np.int32)
    if n:
        layer_consistency_kernel(
            views.Q,
            views.images,
            views.occlusion,
            views.depth,
            views.owner,
            views.rects,
            np.ascontiguousarray(active_views, np.uint8),
            mean,
            spread,
            n_pixels,
            n_views,
        )
    return mean, spread, n_pixels, n_views


def mark_occlusion(views, voxels, active_views, *, device="cpu") -> None:
    if len(voxels):
        mark_occlusion_kernel(
            views.Q,
            views.occlusion,
            np.ascontiguousarray(voxels, np.int32),
            np.ascontiguousarray(active_views, np.uint8),
        )
