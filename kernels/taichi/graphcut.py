"""Volumetric graph-cut energy kernels (Taichi, float32): distance transform, photo-consistency, n-link weights.

Contract: ``ibmgpu.kernels.numpy.graphcut``. The distance pass runs one iteration per line with Felzenszwalb &
Huttenlocher's lower envelope of parabolas (O(n) per line; its vertices and boundaries in scratch arrays); the
photo-consistency runs one iteration per voxel with its 5 x 5 patch in registers.
"""

import numpy as np
import taichi as ti

from ..contract import FAR_DISTANCE, GRAPHCUT_FLAT, GRAPHCUT_PATCH_RADIUS, GRAPHCUT_PATCH_SAMPLES, GRAPHCUT_PATCH_SIDE
from ._common import bilinear, project

patch_vector = ti.types.vector(GRAPHCUT_PATCH_SAMPLES, ti.f32)


@ti.func
def line_voxel(axis: ti.i32, a: ti.i32, b: ti.i32, position: ti.i32) -> ti.math.ivec3:
    """Voxel ``position`` of the line along ``axis`` through (a, b) in the two other axes (in order)."""
    voxel = ti.math.ivec3(a, b, position)
    if axis == 0:
        voxel = ti.math.ivec3(position, a, b)
    elif axis == 1:
        voxel = ti.math.ivec3(a, position, b)
    return voxel


@ti.kernel
def distance_pass_kernel(
    f: ti.types.ndarray(dtype=ti.f32, ndim=3),
    axis: ti.i32,
    length: ti.i32,
    first: ti.i32,
    second: ti.i32,
    vertices: ti.types.ndarray(dtype=ti.i32, ndim=2),
    bounds: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    for a, b in ti.ndrange(first, second):
        line = a * second + b
        k = -1  # index of the rightmost parabola of the lower envelope
        for q in range(length):
            fq = f[line_voxel(axis, a, b, q)]
            if fq < FAR_DISTANCE:
                if k < 0:
                    k = 0
                    vertices[line, 0] = q
                    bounds[line, 0] = -ti.math.inf
                    bounds[line, 1] = ti.math.inf
                else:
                    s = 0.0
                    searching = True
                    while searching:
                        p = vertices[line, k]
                        fp = f[line_voxel(axis, a, b, p)]
                        s = ((fq + ti.cast(q * q, ti.f32)) - (fp + ti.cast(p * p, ti.f32))) / ti.cast(
                            2 * q - 2 * p, ti.f32
                        )
                        if s <= bounds[line, k]:
                            k -= 1  # bounds[line, 0] is -inf: k stays >= 0
                        else:
                            searching = False
                    k += 1
                    vertices[line, k] = q
                    bounds[line, k] = s
                    bounds[line, k + 1] = ti.math.inf
        j = 0
        for q in range(length):
            target = line_voxel(axis, a, b, q)
            if k < 0:
                out[target] = ti.math.inf
            else:
                while bounds[line, j + 1] < q:
                    j += 1
                p = vertices[line, j]
                out[target] = ti.cast((q - p) * (q - p), ti.f32) + f[line_voxel(axis, a, b, p)]


@ti.func
def outward_normal(distance: ti.template(), voxel: ti.math.ivec3) -> ti.math.vec3:
    """Minus the central-difference gradient of the inside distance, normalised (zero where it vanishes)."""
    gradient = ti.math.vec3(0.0)
    for axis in ti.static(range(3)):
        ahead, behind = voxel, voxel
        ahead[axis] = ti.min(voxel[axis] + 1, distance.shape[axis] - 1)
        behind[axis] = ti.max(voxel[axis] - 1, 0)
        span = ahead[axis] - behind[axis]
        if span > 0:
            gradient[axis] = (distance[ahead] - distance[behind]) / span
    length = gradient.norm()
    normal = ti.math.vec3(0.0)
    if length > 0.0:
        normal = -gradient / length
    return normal


@ti.func
def unit_patch(Q: ti.template(), images: ti.template(), view, X, e1, e2, spacing) -> patch_vector:
    """The zero-mean, unit-length samples of the tangent patch in one view; zeros when the patch leaves the image
    (or goes behind the camera) or is flat."""
    height, width = ti.cast(images.shape[1], ti.f32), ti.cast(images.shape[2], ti.f32)
    samples = patch_vector(0.0)
    inside = True
    for index in ti.static(range(GRAPHCUT_PATCH_SAMPLES)):
        a = index // GRAPHCUT_PATCH_SIDE - GRAPHCUT_PATCH_RADIUS
        b = index % GRAPHCUT_PATCH_SIDE - GRAPHCUT_PATCH_RADIUS
        p = project(Q, view, X + (a * e1 + b * e2) * spacing)
        if p[2] > 0.0 and p[0] >= 0.0 and p[0] <= width - 1.0 and p[1] >= 0.0 and p[1] <= height - 1.0:
            samples[index] = bilinear(images, view, p[0], p[1])
        else:
            inside = False
    result = patch_vector(0.0)
    if inside:
        samples -= samples.sum() / GRAPHCUT_PATCH_SAMPLES
        norm = samples.norm()
        if norm > GRAPHCUT_FLAT:
            result = samples / norm
    return result


@ti.kernel
def photo_consistency_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=3),
    grey: ti.types.ndarray(dtype=ti.f32, ndim=3),
    centres: ti.types.ndarray(dtype=ti.f32, ndim=2),
    pixel_size: ti.types.ndarray(dtype=ti.f32, ndim=1),
    distance: ti.types.ndarray(dtype=ti.f32, ndim=3),
    voxels: ti.types.ndarray(dtype=ti.i32, ndim=2),
    cos_max_angle: ti.f32,
    cos_pair_angle: ti.f32,
    min_spacing: ti.f32,
    score: ti.types.ndarray(dtype=ti.f32, ndim=1),
    n_views: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    for n in range(voxels.shape[0]):
        voxel = ti.math.ivec3(voxels[n, 0], voxels[n, 1], voxels[n, 2])
        X = ti.cast(voxel, ti.f32) + 0.5
        normal = outward_normal(distance, voxel)
        helper = ti.math.vec3(1.0, 0.0, 0.0)
        if ti.abs(normal[0]) >= 0.9:
            helper = ti.math.vec3(0.0, 1.0, 0.0)
        e1 = helper - helper.dot(normal) * normal
        e1 = e1 / ti.max(e1.norm(), 1.0e-12)
        e2 = normal.cross(e1)
        spacing = ti.math.inf
        for view in range(Q.shape[0]):
            if direction_to(centres, view, X).dot(normal) > cos_max_angle:
                depth = Q[view, 2, 0] * X[0] + Q[view, 2, 1] * X[1] + Q[view, 2, 2] * X[2] + Q[view, 2, 3]
                if depth > 0.0:
                    spacing = ti.min(spacing, depth * pixel_size[view])
        best = -ti.math.inf
        best_count = 0
        if spacing < ti.math.inf:
            spacing = ti.max(spacing, min_spacing)
            for ref in range(Q.shape[0]):
                ref_direction = direction_to(centres, ref, X)
                if ref_direction.dot(normal) > cos_max_angle:
                    reference = unit_patch(Q, grey, ref, X, e1, e2, spacing)
                    if reference.dot(reference) >= 0.5:
                        total = 0.0
                        count = 0
                        for view in range(Q.shape[0]):
                            direction = direction_to(centres, view, X)
                            if view != ref and direction.dot(normal) > cos_max_angle:
                                if direction.dot(ref_direction) > cos_pair_angle:
                                    patch = unit_patch(Q, grey, view, X, e1, e2, spacing)
                                    if patch.dot(patch) > 0.5:
                                        total += patch.dot(reference)
                                        count += 1
                        if count > 0 and total / count > best:
                            best, best_count = total / count, count
        score[n] = best if best_count > 0 else 0.0
        n_views[n] = best_count


@ti.func
def direction_to(centres: ti.template(), view, X) -> ti.math.vec3:
    """Unit direction from X to a camera centre (zero when they coincide)."""
    towards = ti.math.vec3(centres[view, 0], centres[view, 1], centres[view, 2]) - X
    length = towards.norm()
    result = ti.math.vec3(0.0)
    if length > 0.0:
        result = towards / length
    return result


@ti.kernel
def edge_weights_kernel(
    rho: ti.types.ndarray(dtype=ti.f32, ndim=3),
    offsets: ti.types.ndarray(dtype=ti.i32, ndim=2),
    factors: ti.types.ndarray(dtype=ti.f32, ndim=1),
    weights: ti.types.ndarray(dtype=ti.f32, ndim=4),
):
    for e, i, j, k in ti.ndrange(offsets.shape[0], rho.shape[0], rho.shape[1], rho.shape[2]):
        a, b, c = i + offsets[e, 0], j + offsets[e, 1], k + offsets[e, 2]
        weights[e, i, j, k] = 0.0
        if a >= 0 and a < rho.shape[0] and b >= 0 and b < rho.shape[1] and c >= 0 and c < rho.shape[2]:
            weights[e, i, j, k] = factors[e] * (rho[i, j, k] + rho[a, b, c]) * 0.5


def distance_pass(f, axis, *, device="cpu"):
    f = np.ascontiguousarray(f, np.float32)
    others = [n for a, n in enumerate(f.shape) if a != axis]
    length = f.shape[axis]
    source = f  # +inf (and anything >= FAR_DISTANCE) is "nothing here"
    vertices = np.empty((others[0] * others[1], length), np.int32)
    bounds = np.empty((others[0] * others[1], length + 1), np.float32)
    out = np.empty(f.shape, np.float32)
    distance_pass_kernel(source, int(axis), length, others[0], others[1], vertices, bounds, out)
    return out


def photo_consistency(
    Q, grey, centres, pixel_size, distance, voxels, cos_max_angle, cos_pair_angle, min_spacing, *, device="cpu"
):
    n = len(voxels)
    score = np.zeros(n, np.float32)
    n_views = np.zeros(n, np.int32)
    if n:
        photo_consistency_kernel(
            np.ascontiguousarray(Q, np.float32),
            np.ascontiguousarray(grey, np.float32),
            np.ascontiguousarray(centres, np.float32),
            np.ascontiguousarray(pixel_size, np.float32),
            np.ascontiguousarray(distance, np.float32),
            np.ascontiguousarray(voxels, np.int32),
            float(cos_max_angle),
            float(cos_pair_angle),
            float(min_spacing),
            score,
            n_views,
        )
    return score, n_views


def edge_weights(rho, offsets, factors, *, device="cpu"):
    weights = np.empty((len(offsets), *rho.shape), np.float32)
    edge_weights_kernel(
        np.ascontiguousarray(rho, np.float32),
        np.ascontiguousarray(offsets, np.int32),
        np.ascontiguousarray(factors, np.float32),
        weights,
    )
    return weights
