"""Photo-consistency reference, float64: voxel footprints, occlusion bitmaps and colour statistics per layer.

All three backends share this contract (module ``photo``, same names and arguments):

- ``Q`` (V, 3, 4) projects voxel *index* coordinates (as in ``visual_hull``); ``images`` (V, H, W, 3) uint8 RGB;
  ``occlusion`` (V, H, W) uint8, 1 = the pixel is already explained: by a voxel nearer to that camera, or, when
  silhouettes are given, by the background (``reset_occlusion`` starts each sweep from the background).
- A voxel's footprint in a view is the rounded bounding rectangle of its eight projected corners (the pixels
  ``floor(min + 0.5) .. floor(max + 0.5)``) clipped to the image; a view with a corner at depth <= 0 is skipped.
- ``layer_consistency`` gathers, for each listed voxel and each view whose ``active_views`` flag is set, the mean
  colour of its unoccluded footprint pixels (the voxel as that view sees it); across the views that saw any pixel
  it returns the mean of those colours, their spread (the RMS over channels of the per-channel standard deviation
  across views, 0..255 levels) and how many pixels and views contributed. Texture inside one footprint is not an
  inconsistency; disagreement between views is. Voxels of one layer do not occlude each other: occlusion is read
  here and written only by ``mark_occlusion``.
- Within a layer, voxels can hide each other from grazing views, so each pixel of a footprint belongs to the
  nearest voxel of the layer that covers it: ``splat_layer`` writes a per-view depth buffer (minimum camera
  depth of the voxel centres, over unoccluded pixels) and then an item buffer (the voxel's index in the layer
  where its depth is the minimum: nearest wins). ``layer_consistency`` then uses only the pixels a voxel owns,
  and clears them (depth +inf, owner -1): every pixel a layer writes has an owner, so the buffers are clean for
  the next layer without touching whole images.
- ``layer_ncc`` (the "ncc" test): in each active view whose pixel at the projected centre (``floor(u + 0.5),
  floor(v + 0.5)``) no earlier layer has explained (occlusion only: in-layer ownership goes to overlapping
  neighbours' footprints as often as to the voxel itself, so it would hide most centres), the 3 x 3 RGB patch
  around it, made zero-mean and unit-length (views where
  it falls off the image or is flat are skipped); the score is the mean pairwise correlation of those patches,
  ``(n |mean of the unit patches|^2 - 1) / (n - 1)``, with n the number of views used (score 1 when n < 2).
- ``mark_occlusion`` sets the footprint pixels of the listed voxels in the active views.
"""

from typing import NamedTuple

import numpy as np

from ..contract import NO_OWNER, PHOTO_FLAT, PHOTO_PATCH_RADIUS

_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.float64)


class PhotoViews(NamedTuple):
    """The views of one colouring / carving run; ``occlusion``, ``depth`` and ``owner`` are state the passes update.

    Attributes:
        Q (V, 3, 4), images (V, H, W, 3) uint8, occlusion (V, H, W) uint8, depth (V, H, W) float32 (the layer's
        nearest voxel depth per pixel, +inf where none), owner (V, H, W) int32 (that voxel's index, -1 where none).
    """

    Q: np.ndarray
    images: np.ndarray
    occlusion: np.ndarray
    depth: np.ndarray
    owner: np.ndarray
    background: np.ndarray


def upload_photo_views(Q, images, background, *, device="cpu") -> PhotoViews:
    """Keep ``Q`` (V, 3, 4) float64, ``images`` (V, H, W, 3) uint8 and ``background`` (V, H, W) uint8 (1 = not the
    object; all zeros without silhouettes), with buffers ready for a sweep."""
    shape = images.shape[:3]
    return PhotoViews(
        np.asarray(Q, np.float64),
        images,
        background.copy(),
        np.full(shape, np.inf, np.float32),
        np.full(shape, NO_OWNER, np.int32),
        background,
    )


def reset_occlusion(views, *, device="cpu") -> None:
    """Start every view's occlusion bitmap from its background (the start of a sweep)."""
    views.occlusion[...] = views.background


def footprints(Q: np.ndarray, voxels: np.ndarray, height: int, width: int):
    """Clipped footprint rectangles of voxels (N, 3) in one view.

    Returns:
        r0, c0, r1, c1 (N,) int64 inclusive bounds, and valid (N,) bool (all corners in front and a non-empty
        rectangle inside the image).
    """
    X = voxels[:, None, :].astype(np.float64) + _CORNERS[None]
    h = X @ Q[:, :3].T + Q[:, 3]
    w = h[..., 2]
    in_front = np.all(w > 0, axis=1)
    safe_w = np.where(w > 0, w, 1.0)
    u, v = h[..., 0] / safe_w, h[..., 1] / safe_w
    c0 = np.floor(np.clip(u.min(1), -1.0, width) + 0.5).astype(np.int64)
    c1 = np.floor(np.clip(u.max(1), -1.0, width) + 0.5).astype(np.int64)
    r0 = np.floor(np.clip(v.min(1), -1.0, height) + 0.5).astype(np.int64)
    r1 = np.floor(np.clip(v.max(1), -1.0, height) + 0.5).astype(np.int64)
    r0, c0 = np.maximum(r0, 0), np.maximum(c0, 0)
    r1, c1 = np.minimum(r1, height - 1), np.minimum(c1, width - 1)
    valid = in_front & (r0 <= r1) & (c0 <= c1)
    return r0, c0, r1, c1, valid


def _footprint_pixels(r0, c0, r1, c1, valid):
    """(voxel index, row, column) of every pixel of every valid footprint."""
    heights, widths = np.where(valid, r1 - r0 + 1, 0), np.where(valid, c1 - c0 + 1, 0)
    sizes = heights * widths
    owner = np.repeat(np.arange(len(sizes)), sizes)
    offset = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    rows = r0[owner] + offset // np.maximum(widths[owner], 1)
    cols = c0[owner] + offset % np.maximum(widths[owner], 1)
    return owner, rows, cols


def _centre_depth(Q: np.ndarray, voxels: np.ndarray) -> np.ndarray:
    """(N,) float32 camera depth of the voxel centres (the third row of Q)."""
    return ((voxels + 0.5) @ Q[2, :3] + Q[2, 3]).astype(np.float32)


def splat_layer(views, voxels, active_views, *, device="cpu") -> None:
    """Fill the depth and owner buffers with the layer's voxels (N, 3) int32: nearest wins on unoccluded pixels."""
    Q, images, occlusion, depth, owner, _ = views
    height, width = images.shape[1:3]
    for view in np.flatnonzero(active_views):
        index, rows, cols = _footprint_pixels(*footprints(Q[view], voxels, height, width))
        free = occlusion[view, rows, cols] == 0
        index, rows, cols = index[free], rows[free], cols[free]
        z = _centre_depth(Q[view], voxels)[index]
        np.minimum.at(depth[view], (rows, cols), z)
        nearest = z == depth[view, rows, cols]
        # ties (equal depths) go to the highest index, as a deterministic rule every backend can follow
        np.maximum.at(owner[view], (rows[nearest], cols[nearest]), index[nearest].astype(np.int32))


def layer_ncc(views, voxels, active_views, *, device="cpu"):
    """Mean pairwise normalised cross-correlation of the voxels' patches over the views that see their centres.

    Returns:
        ncc (N,) float32 in [-1, 1] (1 when fewer than two views qualify), n_views (N,) int32.
    """
    Q, images, occlusion, _, owner, _ = views
    n = len(voxels)
    height, width = images.shape[1:3]
    radius = PHOTO_PATCH_RADIUS
    offsets = np.arange(-radius, radius + 1)
    total = np.zeros((n, (2 * radius + 1) ** 2 * 3))
    n_views = np.zeros(n, np.int64)
    centres = voxels.astype(np.float64) + 0.5
    for view in np.flatnonzero(active_views):
        h = centres @ Q[view, :, :3].T + Q[view, :, 3]
        in_front = h[:, 2] > 0
        safe = np.where(in_front, h[:, 2], 1.0)
        u, v = h[:, 0] / safe, h[:, 1] / safe
        inside = (
            in_front
            & (u >= radius - 0.5)
            & (u < width - radius - 0.5)
            & (v >= radius - 0.5)
            & (v < height - radius - 0.5)
        )
        r = np.floor(np.where(inside, v, radius) + 0.5).astype(np.int64)
        c = np.floor(np.where(inside, u, radius) + 0.5).astype(np.int64)
        visible = inside & (occlusion[view, r, c] == 0)
        patch = images[view][r[:, None, None] + offsets[None, :, None], c[:, None, None] + offsets[None, None, :]]
        patch = patch.reshape(n, -1).astype(np.float64)
        patch -= patch.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(patch, axis=1)
        use = visible & (norm > PHOTO_FLAT)
        total[use] += patch[use] / norm[use, None]
        n_views += use
    mean = total / np.maximum(n_views, 1)[:, None]
    score = (n_views * (mean * mean).sum(axis=1) - 1) / np.maximum(n_views - 1, 1)
    return np.where(n_views >= 2, score, 1.0).astype(np.float32), n_views.astype(np.int32)


def layer_consistency(views, voxels, active_views, *, device="cpu"):
    """Colour statistics of the unoccluded footprint pixels of each voxel.

    Args:
        voxels: (N, 3) int32 voxel indices of one layer. active_views: (V,) uint8, 1 = use the view.

    Returns:
        mean (N, 3) float32 colour, spread (N,) float32, n_pixels (N,) int32, n_views (N,) int32 (views with at
        least one unoccluded footprint pixel).
    """
    Q, images, occlusion, depth, owner, _ = views
    n = len(voxels)
    height, width = images.shape[1:3]
    total = np.zeros((n, 3))  # sums over views of the per-view mean colours
    total_sq = np.zeros((n, 3))
    n_pixels = np.zeros(n, np.int64)
    n_views = np.zeros(n, np.int64)
    for view in np.flatnonzero(active_views):
        index, rows, cols = _footprint_pixels(*footprints(Q[view], voxels, height, width))
        mine = (occlusion[view, rows, cols] == 0) & (owner[view, rows, cols] == index)
        index, rows, cols = index[mine], rows[mine], cols[mine]
        depth[view, rows, cols], owner[view, rows, cols] = np.inf, NO_OWNER
        sums = np.zeros((n, 3))
        np.add.at(sums, index, images[view, rows, cols].astype(np.float64))
        counts = np.bincount(index, minlength=n)
        seen = counts > 0
        view_mean = sums[seen] / counts[seen, None]
        total[seen] += view_mean
        total_sq[seen] += view_mean * view_mean
        n_pixels += counts
        n_views += seen
    safe = np.maximum(n_views, 1)[:, None]
    mean = total / safe
    variance = np.maximum(total_sq / safe - mean * mean, 0.0)
    spread = np.sqrt(variance.mean(axis=1))
    return mean.astype(np.float32), spread.astype(np.float32), n_pixels.astype(np.int32), n_views.astype(np.int32)


def mark_occlusion(views, voxels, active_views, *, device="cpu") -> None:
    """Set the footprint pixels of ``voxels`` (M, 3) int32 in every active view's occlusion bitmap."""
    Q, images, occlusion = views[:3]
    height, width = images.shape[1:3]
    for view in np.flatnonzero(active_views):
        _, rows, cols = _footprint_pixels(*footprints(Q[view], voxels, height, width))
        occlusion[view, rows, cols] = 1
