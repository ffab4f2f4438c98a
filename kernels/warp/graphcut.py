"""Volumetric graph-cut energy kernels (Warp, float32): distance transform, photo-consistency, n-link weights.

Contract: ``ibmgpu.kernels.numpy.graphcut``. The distance pass runs one thread per line with Felzenszwalb &
Huttenlocher's lower envelope of parabolas (O(n) per line; its vertices and boundaries in scratch arrays); the
photo-consistency runs one thread per voxel with its 5 x 5 patch in registers.
"""

import numpy as np
import warp as wp

from ..contract import FAR_DISTANCE, GRAPHCUT_FLAT, GRAPHCUT_PATCH_RADIUS, GRAPHCUT_PATCH_SAMPLES, GRAPHCUT_PATCH_SIDE
from ._common import bilinear, project, to_device

patch_vector = wp.types.vector(length=GRAPHCUT_PATCH_SAMPLES, dtype=wp.float32)


@wp.func
def line_voxel(axis: int, a: int, b: int, position: int) -> wp.vec3i:
    """Voxel ``position`` of the line along ``axis`` through (a, b) in the two other axes (in order)."""
    if axis == 0:
        return wp.vec3i(position, a, b)
    if axis == 1:
        return wp.vec3i(a, position, b)
    return wp.vec3i(a, b, position)


@wp.func
def value_at(f: wp.array3d(dtype=wp.float32), p: wp.vec3i) -> float:
    return f[p[0], p[1], p[2]]


@wp.kernel
def distance_pass_kernel(
    f: wp.array3d(dtype=wp.float32),
    axis: int,
    length: int,
    second: int,
    vertices: wp.array2d(dtype=wp.int32),
    bounds: wp.array2d(dtype=wp.float32),
    out: wp.array3d(dtype=wp.float32),
):
    a, b = wp.tid()
    line = a * second + b
    k = int(-1)  # index of the rightmost parabola of the lower envelope
    for q in range(length):
        fq = value_at(f, line_voxel(axis, a, b, q))
        if fq >= FAR_DISTANCE:
            continue
        if k < 0:
            k = 0
            vertices[line, 0] = q
            bounds[line, 0] = -wp.inf
            bounds[line, 1] = wp.inf
            continue
        s = float(0.0)
        searching = int(1)
        while searching != 0:
            p = int(vertices[line, k])
            fp = value_at(f, line_voxel(axis, a, b, p))
            s = ((fq + float(q * q)) - (fp + float(p * p))) / float(2 * q - 2 * p)
            if s <= bounds[line, k]:
                k = k - 1  # bounds[line, 0] is -inf: k stays >= 0
            else:
                searching = 0
        k = k + 1
        vertices[line, k] = q
        bounds[line, k] = s
        bounds[line, k + 1] = wp.inf
    j = int(0)
    for q in range(length):
        target = line_voxel(axis, a, b, q)
        if k < 0:
            out[target[0], target[1], target[2]] = wp.inf
        else:
            while bounds[line, j + 1] < float(q):
                j = j + 1
            p = int(vertices[line, j])
            out[target[0], target[1], target[2]] = float((q - p) * (q - p)) + value_at(f, line_voxel(axis, a, b, p))


@wp.func
def outward_normal(distance: wp.array3d(dtype=wp.float32), i: int, j: int, k: int) -> wp.vec3:
    """Minus the central-difference gradient of the inside distance, normalised (zero where it vanishes)."""
    voxel = wp.vec3i(i, j, k)
    gradient = wp.vec3(0.0)
    for axis in range(3):
        ahead = voxel
        behind = voxel
        ahead[axis] = wp.min(voxel[axis] + 1, distance.shape[axis] - 1)
        behind[axis] = wp.max(voxel[axis] - 1, 0)
        span = ahead[axis] - behind[axis]
        if span > 0:
            gradient[axis] = (
                distance[ahead[0], ahead[1], ahead[2]] - distance[behind[0], behind[1], behind[2]]
            ) / float(span)
    length = wp.length(gradient)
    if length > 0.0:
        return -gradient / length
    return wp.vec3(0.0)


@wp.func
def unit_patch(
    Q: wp.array3d(dtype=wp.float32),
    grey: wp.array3d(dtype=wp.float32),
    view: int,
    X: wp.vec3,
    e1: wp.vec3,
    e2: wp.vec3,
    spacing: float,
) -> patch_vector:
    """The zero-mean, unit-length samples of the tangent patch in one view; zeros when the patch leaves the image
    (or goes behind the camera) or is flat."""
    height = float(grey.shape[1])
    width = float(grey.shape[2])
    samples = patch_vector()
    mean = float(0.0)
    for index in range(GRAPHCUT_PATCH_SAMPLES):
        a = float(index // GRAPHCUT_PATCH_SIDE - GRAPHCUT_PATCH_RADIUS)
        b = float(index % GRAPHCUT_PATCH_SIDE - GRAPHCUT_PATCH_RADIUS)
        p = project(Q, view, X + (a * e1 + b * e2) * spacing)
        if not (p[2] > 0.0 and p[0] >= 0.0 and p[0] <= width - 1.0 and p[1] >= 0.0 and p[1] <= height - 1.0):
            return patch_vector()
        samples[index] = bilinear(grey, view, p[0], p[1])
        mean += samples[index]
    mean = mean / float(GRAPHCUT_PATCH_SAMPLES)
    norm = float(0.0)
    for index in range(GRAPHCUT_PATCH_SAMPLES):
        samples[index] = samples[index] - mean
        norm += samples[index] * samples[index]
    norm = wp.sqrt(norm)
    if norm <= GRAPHCUT_FLAT:
        return patch_vector()
    return samples / norm


@wp.kernel
def photo_consistency_kernel(
    Q: wp.array3d(dtype=wp.float32),
    grey: wp.array3d(dtype=wp.float32),
    centres: wp.array(dtype=wp.vec3),
    pixel_size: wp.array(dtype=wp.float32),
    distance: wp.array3d(dtype=wp.float32),
    voxels: wp.array2d(dtype=wp.int32),
    cos_max_angle: float,
    cos_pair_angle: float,
    min_spacing: float,
    score: wp.array(dtype=wp.float32),
    n_views: wp.array(dtype=wp.int32),
):
    n = wp.tid()
    score[n] = 0.0
    n_views[n] = 0
    X = wp.vec3(float(voxels[n, 0]) + 0.5, float(voxels[n, 1]) + 0.5, float(voxels[n, 2]) + 0.5)
    normal = outward_normal(distance, voxels[n, 0], voxels[n, 1], voxels[n, 2])
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(normal[0]) >= 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    e1 = helper - wp.dot(helper, normal) * normal
    e1 = e1 / wp.max(wp.length(e1), 1.0e-12)
    e2 = wp.cross(normal, e1)
    spacing = float(wp.inf)
    for view in range(Q.shape[0]):
        if wp.dot(wp.normalize(centres[view] - X), normal) > cos_max_angle:
            depth = Q[view, 2, 0] * X[0] + Q[view, 2, 1] * X[1] + Q[view, 2, 2] * X[2] + Q[view, 2, 3]
            if depth > 0.0:
                spacing = wp.min(spacing, depth * pixel_size[view])
    if spacing == wp.inf:
        return
    spacing = wp.max(spacing, min_spacing)
    best = float(-wp.inf)
    best_count = int(0)
    for ref in range(Q.shape[0]):
        ref_direction = wp.normalize(centres[ref] - X)
        if wp.dot(ref_direction, normal) <= cos_max_angle:
            continue
        reference = unit_patch(Q, grey, ref, X, e1, e2, spacing)
        if wp.dot(reference, reference) < 0.5:
            continue
        total = float(0.0)
        count = int(0)
        for view in range(Q.shape[0]):
            direction = wp.normalize(centres[view] - X)
            if view == ref or wp.dot(direction, normal) <= cos_max_angle:
                continue
            if wp.dot(direction, ref_direction) <= cos_pair_angle:
                continue
            patch = unit_patch(Q, grey, view, X, e1, e2, spacing)
            if wp.dot(patch, patch) > 0.5:
                total += wp.dot(patch, reference)
                count += 1
        if count > 0:
            mean = total / float(count)
            if mean > best:
                best = mean
                best_count = count
    if best_count > 0:
        score[n] = best
        n_views[n] = best_count


@wp.kernel
def edge_weights_kernel(
    rho: wp.array3d(dtype=wp.float32),
    offsets: wp.array2d(dtype=wp.int32),
    factors: wp.array(dtype=wp.float32),
    weights: wp.array4d(dtype=wp.float32),
):
    e, i, j, k = wp.tid()
    a = i + offsets[e, 0]
    b = j + offsets[e, 1]
    c = k + offsets[e, 2]
    weights[e, i, j, k] = 0.0
    if a >= 0 and a < rho.shape[0] and b >= 0 and b < rho.shape[1] and c >= 0 and c < rho.shape[2]:
        weights[e, i, j, k] = factors[e] * (rho[i, j, k] + rho[a, b, c]) * 0.5


def distance_pass(f, axis, *, device="cpu"):
    f = np.ascontiguousarray(f, np.float32)
    others = [n for a, n in enumerate(f.shape) if a != axis]
    length = f.shape[axis]
    source = to_device(f, wp.float32, device)  # +inf (and anything >= FAR_DISTANCE) is "nothing here"
    vertices = wp.empty((others[0] * others[1], length), dtype=wp.int32, device=device)
    bounds = wp.empty((others[0] * others[1], length + 1), dtype=wp.float32, device=device)
    out = wp.empty(f.shape, dtype=wp.float32, device=device)
    wp.launch(
        distance_pass_kernel,
        dim=tuple(others),
        inputs=[source, int(axis), length, others[1], vertices, bounds],
        outputs=[out],
        device=device,
    )
    return out.numpy()


def photo_consistency(
    Q, grey, centres, pixel_size, distance, voxels, cos_max_angle, cos_pair_angle, min_spacing, *, device="cpu"
):
    n = len(voxels)
    score = wp.zeros(n, dtype=wp.float32, device=device)
    n_views = wp.zeros(n, dtype=wp.int32, device=device)
    if n:
        inputs = [
            to_device(Q, wp.float32, device),
            to_device(grey, wp.float32, device),
            to_device(centres, wp.vec3, device),
            to_device(pixel_size, wp.float32, device),
            to_device(distance, wp.float32, device),
            to_device(voxels, wp.int32, device),
            float(cos_max_angle),
            float(cos_pair_angle),
            float(min_spacing),
        ]
        wp.launch(photo_consistency_kernel, dim=n, inputs=inputs, outputs=[score, n_views], device=device)
    return score.numpy(), n_views.numpy()


def edge_weights(rho, offsets, factors, *, device="cpu"):
    weights = wp.empty((len(offsets), *rho.shape), dtype=wp.float32, device=device)
    wp.launch(
        edge_weights_kernel,
        dim=(len(offsets), *rho.shape),
        inputs=[
            to_device(rho, wp.float32, device),
            to_device(offsets, wp.int32, device),
            to_device(factors, wp.float32, device),
        ],
        outputs=[weights],
        device=device,
    )
    return weights.numpy()
