"""Volumetric graph-cut energy reference, float64: distance transform, per-voxel photo-consistency, n-link weights.

All three backends share this contract (module ``graphcut``, same names and arguments):

- ``distance_pass(f, axis)``: ``f`` (nx, ny, nz) float32 squared distances (+inf: nothing there); returns
  ``g[.., i, ..] = min_j f[.., j, ..] + (i - j)^2`` along ``axis`` (+inf on a line with no finite value). Three
  passes, one per axis, turn 0 / +inf feature indicators into the squared Euclidean distance transform in voxel
  units (Felzenszwalb & Huttenlocher's separable transform; the kernels use its lower envelope of parabolas,
  O(n) per line, the reference the direct minimum).
- ``photo_consistency(Q, grey, centres, pixel_size, distance, voxels, cos_max_angle, cos_pair_angle,
  min_spacing)``: for each listed voxel (N, 3) int32 (centre ``x = voxels + 0.5`` in index coordinates, projected
  by ``Q`` (V, 3, 4) as in ``visual_hull``): the outward normal ``n`` is minus the central-difference gradient of
  ``distance`` (nx, ny, nz) float32, the distance inside the hull (one-sided at the grid border). A view is a
  candidate when its direction ``d_v`` (unit, from x to its centre ``centres[v]``, index coordinates) is within
  the angle of n, ``d_v . n > cos_max_angle``: the paper's visibility from the hull. The patch is the
  (2 R + 1)^2 grid ``x + (a e1 + b e2) s``, a, b in -R..R (R = ``GRAPHCUT_PATCH_RADIUS``, a slowest), on the
  tangent plane: ``e1`` the normalised part of (1, 0, 0) (or (0, 1, 0) when |n_x| >= 0.9) orthogonal to n,
  ``e2 = n x e1``; ``s`` is one pixel of the nearest candidate, ``min depth * pixel_size`` (``pixel_size`` (V,):
  index units per pixel at unit depth), but at least ``min_spacing`` (a patch much smaller than a voxel, misplaced
  by up to half a voxel, would not correlate even at the surface). A candidate's patch is valid when every sample
  projects in front and inside ``[0, W - 1] x [0, H - 1]`` and its zero-mean bilinear samples of ``grey``
  (V, H, W) have norm > ``GRAPHCUT_FLAT``.
  Each valid view in turn is a reference, its partners the other valid views within the pair angle of it
  (``d_v . d_ref > cos_pair_angle``: wide baselines do not correlate); the score is the best reference's mean
  NCC with its partners (the first best; robust to the views the hull wrongly calls visible, e.g. into a
  concavity), ``score`` (N,) float32, 0 when no reference has a partner; ``n_views`` (N,) int32 counts its
  partners.
- ``edge_weights(rho, offsets, factors)``: (K, nx, ny, nz) float32, ``w[k, p] = factors[k] * (rho[p] +
  rho[p + offsets[k]]) / 2`` for the edge from voxel p to its neighbour at ``offsets`` (K, 3) int32 (rho
  interpolated to the edge midpoint); 0 where that neighbour is off the grid.
"""

import numpy as np

from ..contract import GRAPHCUT_FLAT, GRAPHCUT_PATCH_RADIUS, neighbour_slices

VOXELS_PER_BLOCK = 8192  # the reference keeps (block, V, patch) samples


def distance_pass(f, axis, *, device="cpu"):
    """One axis of the squared distance transform: (nx, ny, nz) float32 ``min_j f_j + (i - j)^2`` along ``axis``."""
    values = np.moveaxis(np.asarray(f, np.float64), axis, -1)
    n = values.shape[-1]
    positions = np.arange(n, dtype=np.float64)
    out = np.empty_like(values)
    for i in range(n):
        out[..., i] = np.min(values + (positions - i) ** 2, axis=-1)
    return np.moveaxis(out, -1, axis).astype(np.float32)


def outward_normals(distance, voxels):
    """(N, 3) unit outward normals (zeros where the gradient vanishes): minus the central-difference gradient."""
    d = np.asarray(distance, np.float64)
    shape = np.array(d.shape)
    gradient = np.zeros((len(voxels), 3))
    for axis in range(3):
        step = np.zeros(3, np.int64)
        step[axis] = 1
        ahead = np.minimum(voxels + step, shape - 1)
        behind = np.maximum(voxels - step, 0)
        span = (ahead[:, axis] - behind[:, axis]).astype(np.float64)
        difference = d[tuple(ahead.T)] - d[tuple(behind.T)]
        gradient[:, axis] = np.where(span > 0, difference / np.maximum(span, 1), 0.0)
    length = np.linalg.norm(gradient, axis=1)
    return np.where(length[:, None] > 0, -gradient / np.where(length > 0, length, 1)[:, None], 0.0)


def tangent_basis(normals):
    """(N, 3), (N, 3): the patch axes e1, e2 of each unit normal (see the module docstring)."""
    helper = np.where((np.abs(normals[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = helper - np.sum(helper * normals, axis=1, keepdims=True) * normals
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-12)
    return e1, np.cross(normals, e1)


def bilinear(image, u, v):
    """Bilinear samples of a (H, W) image at (u, v) inside ``[0, W - 1] x [0, H - 1]``."""
    height, width = image.shape
    u0 = np.minimum(np.floor(u).astype(np.int64), width - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), height - 2)
    fu, fv = u - u0, v - v0
    return (1 - fv) * ((1 - fu) * image[v0, u0] + fu * image[v0, u0 + 1]) + fv * (
        (1 - fu) * image[v0 + 1, u0] + fu * image[v0 + 1, u0 + 1]
    )


def photo_consistency(
    Q, grey, centres, pixel_size, distance, voxels, cos_max_angle, cos_pair_angle, min_spacing, *, device="cpu"
):
    """Best mean NCC (N,) float32 of each voxel's tangent patch between a view and its nearby views, and that
    view's partner count (N,) int32."""
    voxels = np.asarray(voxels, np.int64).reshape(-1, 3)
    score, used = np.zeros(len(voxels), np.float32), np.zeros(len(voxels), np.int32)
    for start in range(0, len(voxels), VOXELS_PER_BLOCK):
        block = slice(start, start + VOXELS_PER_BLOCK)
        score[block], used[block] = _photo_consistency_block(
            np.asarray(Q, np.float64),
            np.asarray(grey, np.float64),
            centres,
            pixel_size,
            distance,
            voxels[block],
            cos_max_angle,
            cos_pair_angle,
            min_spacing,
        )
    return score, used


def _photo_consistency_block(
    Q, grey, centres, pixel_size, distance, voxels, cos_max_angle, cos_pair_angle, min_spacing
):
    n_views, height, width = grey.shape
    X = voxels + 0.5
    normals = outward_normals(distance, voxels)
    e1, e2 = tangent_basis(normals)
    towards = np.asarray(centres, np.float64)[None] - X[:, None]  # (N, V, 3)
    directions = towards / np.maximum(np.linalg.norm(towards, axis=2, keepdims=True), 1e-12)
    facing = np.sum(directions * normals[:, None], axis=2)
    candidate = facing > cos_max_angle
    depth = np.einsum("vc,nc->nv", Q[:, 2, :3], X) + Q[:, 2, 3]
    spacing = np.min(np.where(candidate & (depth > 0), depth * np.asarray(pixel_size)[None], np.inf), axis=1)
    spacing = np.where(np.isfinite(spacing), np.maximum(spacing, min_spacing), 0.0)
    offsets = np.arange(-GRAPHCUT_PATCH_RADIUS, GRAPHCUT_PATCH_RADIUS + 1, dtype=np.float64)
    a, b = (grid.ravel() for grid in np.meshgrid(offsets, offsets, indexing="ij"))  # (K,)
    points = X[:, None] + (a[None, :, None] * e1[:, None] + b[None, :, None] * e2[:, None]) * spacing[:, None, None]
    units = np.zeros((len(X), n_views, len(a)))
    valid = np.zeros((len(X), n_views), bool)
    for view in range(n_views):
        h = np.einsum("rc,nkc->nkr", Q[view, :, :3], points) + Q[view, :, 3]
        in_front = np.all(h[..., 2] > 0, axis=1)
        safe = np.where(h[..., 2] > 0, h[..., 2], 1.0)
        u, v = h[..., 0] / safe, h[..., 1] / safe
        inside = in_front & np.all((u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1), axis=1)
        ok = candidate[:, view] & inside
        samples = bilinear(grey[view], np.where(ok[:, None], u, 0.0), np.where(ok[:, None], v, 0.0))
        samples -= samples.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(samples, axis=1)
        valid[:, view] = ok & (norm > GRAPHCUT_FLAT)
        units[:, view] = samples / np.where(norm > 0, norm, 1.0)[:, None]
    ncc = np.einsum("nvk,nwk->nvw", units, units)
    near = np.einsum("nvc,nwc->nvw", directions, directions) > cos_pair_angle
    pair = valid[:, :, None] & valid[:, None, :] & near & ~np.eye(n_views, dtype=bool)[None]
    count = pair.sum(axis=2)
    mean = np.where(count > 0, np.sum(np.where(pair, ncc, 0.0), axis=2) / np.maximum(count, 1), -np.inf)
    best = np.argmax(mean, axis=1)  # the first best reference
    rows = np.arange(len(X))
    found = np.isfinite(mean[rows, best])
    score = np.where(found, mean[rows, best], 0.0)
    used = np.where(found, count[rows, best], 0)
    return score.astype(np.float32), used.astype(np.int32)


def edge_weights(rho, offsets, factors, *, device="cpu"):
    """(K, nx, ny, nz) float32 n-link weights ``factors[k] * (rho[p] + rho[p + offsets[k]]) / 2`` (0 off the grid)."""
    rho = np.asarray(rho, np.float64)
    weights = np.zeros((len(offsets), *rho.shape))
    for k, offset in enumerate(np.asarray(offsets, np.int64)):
        here, there = neighbour_slices(rho.shape, offset)
        weights[k][here] = factors[k] * (rho[here] + rho[there]) / 2
    return weights.astype(np.float32)
