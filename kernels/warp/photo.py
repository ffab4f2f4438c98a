"""Photo-consistency kernels (Warp): colour statistics of unoccluded voxel footprints, occlusion marking.

Contract: ``ibmgpu.kernels.numpy.photo``. Per-view colour sums are integers (exact); the statistics across views
are float32.
"""

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..contract import NO_OWNER, PHOTO_FLAT, PHOTO_PATCH_RADIUS, PHOTO_PATCH_SIDE, PHOTO_PATCH_VALUES
from ._common import pixel_span, project, projected_bounds, to_device


@wp.func
def clipped_footprint(Q: wp.array3d(dtype=wp.float32), view: int, i: int, j: int, k: int, height: int, width: int):
    """(valid, r0, c0, r1, c1): the voxel's footprint clipped to the image; invalid behind or off the image."""
    n_front, umin, umax, vmin, vmax = projected_bounds(Q, view, float(i), float(j), float(k), 1.0)
    c0, c1 = pixel_span(umin, umax, width)
    r0, r1 = pixel_span(vmin, vmax, height)
    r0 = wp.max(r0, 0)
    c0 = wp.max(c0, 0)
    r1 = wp.min(r1, height - 1)
    c1 = wp.min(c1, width - 1)
    valid = n_front == 8 and r0 <= r1 and c0 <= c1
    return valid, r0, c0, r1, c1


@wp.kernel
def layer_consistency_kernel(
    Q: wp.array3d(dtype=wp.float32),
    images: wp.array4d(dtype=wp.uint8),
    occlusion: wp.array3d(dtype=wp.uint8),
    depth: wp.array3d(dtype=wp.float32),
    owner: wp.array3d(dtype=wp.int32),
    rects: wp.array3d(dtype=wp.int32),
    active_views: wp.array(dtype=wp.uint8),
    mean: wp.array2d(dtype=wp.float32),
    spread: wp.array(dtype=wp.float32),
    n_pixels: wp.array(dtype=wp.int32),
    n_views: wp.array(dtype=wp.int32),
):
    n = wp.tid()
    # sums over views of the per-view mean colours, shifted by the first view's (no float32 cancellation when the
    # views agree: the spread of identical colours stays 0)
    shift = wp.vec3(0.0, 0.0, 0.0)
    total = wp.vec3(0.0, 0.0, 0.0)
    total_sq = wp.vec3(0.0, 0.0, 0.0)
    count = int(0)
    views_used = int(0)
    for view in range(Q.shape[0]):
        if active_views[view] == wp.uint8(0):
            continue
        r0, c0, r1, c1 = rects[n, view, 0], rects[n, view, 1], rects[n, view, 2], rects[n, view, 3]
        view_sum = wp.vec3i(0, 0, 0)
        view_count = int(0)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if occlusion[view, r, c] == wp.uint8(0) and owner[view, r, c] == n:
                    owner[view, r, c] = NO_OWNER  # read once: leave the buffers clean for the next layer
                    depth[view, r, c] = wp.inf
                    view_sum = view_sum + wp.vec3i(
                        int(images[view, r, c, 0]), int(images[view, r, c, 1]), int(images[view, r, c, 2])
                    )
                    view_count += 1
        if view_count > 0:
            view_mean = wp.vec3(float(view_sum[0]), float(view_sum[1]), float(view_sum[2])) / float(view_count)
            if views_used == 0:
                shift = view_mean
            total = total + (view_mean - shift)
            total_sq = total_sq + wp.cw_mul(view_mean - shift, view_mean - shift)
            count += view_count
            views_used += 1
    safe = float(wp.max(views_used, 1))
    m = total / safe
    variance = total_sq / safe - wp.cw_mul(m, m)
    m = m + shift
    variance = wp.vec3(wp.max(variance[0], 0.0), wp.max(variance[1], 0.0), wp.max(variance[2], 0.0))
    mean[n, 0] = m[0]
    mean[n, 1] = m[1]
    mean[n, 2] = m[2]
    spread[n] = wp.sqrt((variance[0] + variance[1] + variance[2]) / 3.0)
    n_pixels[n] = count
    n_views[n] = views_used


@wp.func
def centre_depth(Q: wp.array3d(dtype=wp.float32), view: int, i: int, j: int, k: int) -> float:
    return (
        Q[view, 2, 0] * (float(i) + 0.5)
        + Q[view, 2, 1] * (float(j) + 0.5)
        + Q[view, 2, 2] * (float(k) + 0.5)
        + Q[view, 2, 3]
    )


@wp.kernel
def splat_depth_kernel(
    Q: wp.array3d(dtype=wp.float32),
    occlusion: wp.array3d(dtype=wp.uint8),
    voxels: wp.array2d(dtype=wp.int32),
    active_views: wp.array(dtype=wp.uint8),
    depth: wp.array3d(dtype=wp.float32),
    rects: wp.array3d(dtype=wp.int32),
    zs: wp.array2d(dtype=wp.float32),
):
    """Nearest depth per pixel; each (voxel, view) footprint and depth are kept so the later passes of the layer
    use exactly these values (recomputing them in another kernel could round differently)."""
    n, view = wp.tid()
    rects[n, view, 0] = 1  # empty rectangle unless the view sees the voxel
    rects[n, view, 1] = 0
    rects[n, view, 2] = 0
    rects[n, view, 3] = -1
    if active_views[view] == wp.uint8(0):
        return
    i, j, k = voxels[n, 0], voxels[n, 1], voxels[n, 2]
    valid, r0, c0, r1, c1 = clipped_footprint(Q, view, i, j, k, occlusion.shape[1], occlusion.shape[2])
    if valid:
        z = centre_depth(Q, view, i, j, k)
        rects[n, view, 0] = r0
        rects[n, view, 1] = c0
        rects[n, view, 2] = r1
        rects[n, view, 3] = c1
        zs[n, view] = z
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if occlusion[view, r, c] == wp.uint8(0):
                    wp.atomic_min(depth, view, r, c, z)


@wp.kernel
def splat_owner_kernel(
    occlusion: wp.array3d(dtype=wp.uint8),
    rects: wp.array3d(dtype=wp.int32),
    zs: wp.array2d(dtype=wp.float32),
    depth: wp.array3d(dtype=wp.float32),
    owner: wp.array3d(dtype=wp.int32),
):
    n, view = wp.tid()
    z = zs[n, view]
    for r in range(rects[n, view, 0], rects[n, view, 2] + 1):
        for c in range(rects[n, view, 1], rects[n, view, 3] + 1):
            if occlusion[view, r, c] == wp.uint8(0) and depth[view, r, c] == z:
                wp.atomic_max(owner, view, r, c, n)  # ties: the highest index, as in the reference


patch_vector = wp.types.vector(length=PHOTO_PATCH_VALUES, dtype=wp.float32)  # RGB, pixel by pixel


@wp.kernel
def layer_ncc_kernel(
    Q: wp.array3d(dtype=wp.float32),
    images: wp.array4d(dtype=wp.uint8),
    occlusion: wp.array3d(dtype=wp.uint8),
    owner: wp.array3d(dtype=wp.int32),
    voxels: wp.array2d(dtype=wp.int32),
    active_views: wp.array(dtype=wp.uint8),
    ncc: wp.array(dtype=wp.float32),
    n_views: wp.array(dtype=wp.int32),
):
    n = wp.tid()
    height = float(images.shape[1])
    width = float(images.shape[2])
    radius = float(PHOTO_PATCH_RADIUS)
    total = patch_vector()
    used = int(0)
    X = wp.vec3(float(voxels[n, 0]) + 0.5, float(voxels[n, 1]) + 0.5, float(voxels[n, 2]) + 0.5)
    for view in range(Q.shape[0]):
        if active_views[view] == wp.uint8(0):
            continue
        p = project(Q, view, X)
        u_inside = p[0] >= radius - 0.5 and p[0] < width - radius - 0.5
        v_inside = p[1] >= radius - 0.5 and p[1] < height - radius - 0.5
        if not (p[2] > 0.0 and u_inside and v_inside):  # the whole patch inside the image
            continue
        r = int(wp.floor(p[1] + 0.5))
        c = int(wp.floor(p[0] + 0.5))
        if occlusion[view, r, c] != wp.uint8(0):
            continue
        patch = patch_vector()
        mean = float(0.0)
        for index in range(PHOTO_PATCH_VALUES):
            pixel = index // 3
            row = r + pixel // PHOTO_PATCH_SIDE - PHOTO_PATCH_RADIUS
            column = c + pixel % PHOTO_PATCH_SIDE - PHOTO_PATCH_RADIUS
            value = float(images[view, row, column, index % 3])
            patch[index] = value
            mean += value
        mean = mean / float(PHOTO_PATCH_VALUES)
        norm = float(0.0)
        for index in range(PHOTO_PATCH_VALUES):
            patch[index] = patch[index] - mean
            norm += patch[index] * patch[index]
        norm = wp.sqrt(norm)
        if norm > PHOTO_FLAT:
            total = total + patch / norm
            used += 1
    score = float(1.0)
    if used >= 2:
        score = (float(used) * wp.dot(total, total) / float(used * used) - 1.0) / float(used - 1)
    ncc[n] = score
    n_views[n] = used


@wp.kernel
def mark_occlusion_kernel(
    Q: wp.array3d(dtype=wp.float32),
    occlusion: wp.array3d(dtype=wp.uint8),
    voxels: wp.array2d(dtype=wp.int32),
    active_views: wp.array(dtype=wp.uint8),
):
    n, view = wp.tid()
    if active_views[view] == wp.uint8(0):
        return
    valid, r0, c0, r1, c1 = clipped_footprint(
        Q, view, voxels[n, 0], voxels[n, 1], voxels[n, 2], occlusion.shape[1], occlusion.shape[2]
    )
    if valid:
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                occlusion[view, r, c] = wp.uint8(1)


@dataclass
class PhotoViews:
    """The views of one colouring / carving run, resident on the device; the buffers are updated in place."""

    Q: wp.array
    images: wp.array
    occlusion: wp.array
    depth: wp.array
    owner: wp.array
    background: wp.array
    rects: wp.array | None = None  # (N, V, 4) footprints of the layer last splatted, and their depths (N, V)
    zs: wp.array | None = None


def upload_photo_views(Q, images, background, *, device="cpu") -> PhotoViews:
    shape = images.shape[:3]
    images_device = wp.array(np.ascontiguousarray(images), dtype=wp.uint8, device=device)
    background_device = wp.array(np.ascontiguousarray(background), dtype=wp.uint8, device=device)
    return PhotoViews(
        to_device(Q, wp.float32, device),
        images_device,
        wp.clone(background_device),
        wp.full(shape, float("inf"), dtype=wp.float32, device=device),  # cleared again by layer_consistency
        wp.full(shape, NO_OWNER, dtype=wp.int32, device=device),
        background_device,
    )


def reset_occlusion(views, *, device="cpu") -> None:
    wp.copy(views.occlusion, views.background)


def splat_layer(views, voxels, active_views, *, device="cpu") -> None:
    n_views = views.Q.shape[0]
    views.rects = wp.empty((len(voxels), n_views, 4), dtype=wp.int32, device=device)
    views.zs = wp.empty((len(voxels), n_views), dtype=wp.float32, device=device)
    if len(voxels):
        dim = (len(voxels), n_views)
        inputs = [
            views.Q,
            views.occlusion,
            to_device(voxels, wp.int32, device),
            to_device(active_views, wp.uint8, device),
        ]
        wp.launch(
            splat_depth_kernel, dim=dim, inputs=inputs, outputs=[views.depth, views.rects, views.zs], device=device
        )
        wp.launch(
            splat_owner_kernel,
            dim=dim,
            inputs=[views.occlusion, views.rects, views.zs, views.depth],
            outputs=[views.owner],
            device=device,
        )


def layer_ncc(views, voxels, active_views, *, device="cpu"):
    ncc = wp.ones(len(voxels), dtype=wp.float32, device=device)
    n_views = wp.zeros(len(voxels), dtype=wp.int32, device=device)
    if len(voxels):
        inputs = [
            views.Q,
            views.images,
            views.occlusion,
            views.owner,
            to_device(voxels, wp.int32, device),
            to_device(active_views, wp.uint8, device),
        ]
        wp.launch(layer_ncc_kernel, dim=len(voxels), inputs=inputs, outputs=[ncc, n_views], device=device)
    return ncc.numpy(), n_views.numpy()


def layer_consistency(views, voxels, active_views, *, device="cpu"):
    n = len(voxels)
    mean = wp.zeros((n, 3), dtype=wp.float32, device=device)
    spread = wp.zeros(n, dtype=wp.float32, device=device)
    n_pixels = wp.zeros(n, dtype=wp.int32, device=device)
    n_views = wp.zeros(n, dtype=wp.int32, device=device)
    if n:
        wp.launch(
            layer_consistency_kernel,
            dim=n,
            inputs=[
                views.Q,
                views.images,
                views.occlusion,
                views.depth,
                views.owner,
                views.rects,
                to_device(active_views, wp.uint8, device),
            ],
            outputs=[mean, spread, n_pixels, n_views],
            device=device,
        )
    return mean.numpy(), spread.numpy(), n_pixels.numpy(), n_views.numpy()


def mark_occlusion(views, voxels, active_views, *, device="cpu") -> None:
    if len(voxels):
        wp.launch(
            mark_occlusion_kernel,
            dim=(len(voxels), views.Q.shape[0]),
            inputs=[
                views.Q,
                views.occlusion,
                to_device(voxels, wp.int32, device),
                to_device(active_views, wp.uint8, device),
            ],
            device=device,
        )
