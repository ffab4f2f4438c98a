"""Two-view geometry kernels (Taichi): hypothesis scoring (one iteration per model and correspondence block) and
batched linear triangulation (one iteration per point). Contract: ``ibmgpu.kernels.numpy.geometry``; float64, since
a fundamental matrix's entries span many orders of magnitude in pixel coordinates."""

import numpy as np
import taichi as ti

from ..contract import AT_INFINITY, FUNDAMENTAL, LINEAR, MIDPOINT, NONLINEAR, SCORE_BLOCK, SINGULAR

vec3d = ti.types.vector(3, ti.f64)
vec4d = ti.types.vector(4, ti.f64)
mat3d = ti.types.matrix(3, 3, ti.f64)
mat4d = ti.types.matrix(4, 4, ti.f64)


@ti.func
def model_error(models: ti.template(), m, u1, v1, u2, v2, kind) -> ti.f64:
    M = mat3d([[models[m, i, j] for j in ti.static(range(3))] for i in ti.static(range(3))])
    h1 = vec3d(u1, v1, 1.0)
    h2 = vec3d(u2, v2, 1.0)
    mapped = M @ h1
    error = ti.f64(ti.math.inf)
    if kind == FUNDAMENTAL:
        back = M.transpose() @ h2
        numerator = mapped.dot(h2) ** 2
        denominator = mapped[0] ** 2 + mapped[1] ** 2 + back[0] ** 2 + back[1] ** 2
        if denominator > 0.0:
            error = numerator / denominator
    elif ti.abs(mapped[2]) > AT_INFINITY:
        du = mapped[0] / mapped[2] - u2
        dv = mapped[1] / mapped[2] - v2
        error = du * du + dv * dv
    return error


@ti.kernel
def score_kernel(
    models: ti.types.ndarray(dtype=ti.f64, ndim=3),
    x1: ti.types.ndarray(dtype=ti.f64, ndim=2),
    x2: ti.types.ndarray(dtype=ti.f64, ndim=2),
    kind: ti.i32,
    limit: ti.f64,
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
    costs: ti.types.ndarray(dtype=ti.f64, ndim=1),
):
    n_points = x1.shape[0]
    for m, block in ti.ndrange(models.shape[0], (n_points + SCORE_BLOCK - 1) // SCORE_BLOCK):
        count = 0
        cost = ti.f64(0.0)
        for n in range(block * SCORE_BLOCK, ti.min(block * SCORE_BLOCK + SCORE_BLOCK, n_points)):
            error = model_error(models, m, x1[n, 0], x1[n, 1], x2[n, 0], x2[n, 1], kind)
            if error < limit:
                count += 1
            cost += ti.min(error, limit)
        ti.atomic_add(counts[m], count)
        ti.atomic_add(costs[m], cost)


@ti.func
def solvable(A) -> ti.i32:
    trace = A.trace()
    return ti.abs(A.determinant()) > SINGULAR * ti.abs(trace * trace * trace)


@ti.func
def linear_point(P: ti.template(), pixels: ti.template(), visible: ti.template(), n) -> vec4d:
    """(X, 1) by the inhomogeneous DLT, or zeros when singular."""
    A = mat4d(0.0)
    for view in range(P.shape[0]):
        if visible[n, view] != 0:
            for coordinate in ti.static(range(2)):
                row = vec4d(
                    [pixels[n, view, coordinate] * P[view, 2, c] - P[view, coordinate, c] for c in ti.static(range(4))]
                )
                length = row.norm()
                if length > 0.0:
                    row = row / length
                A += row.outer_product(row)
    lhs = mat3d([[A[i, j] for j in ti.static(range(3))] for i in ti.static(range(3))])
    result = vec4d(0.0)
    if solvable(lhs):
        X = lhs.inverse() @ vec3d(-A[0, 3], -A[1, 3], -A[2, 3])
        result = vec4d(X[0], X[1], X[2], 1.0)
    return result


@ti.func
def midpoint_point(P: ti.template(), pixels: ti.template(), visible: ti.template(), n) -> vec4d:
    A = mat3d(0.0)
    b = vec3d(0.0)
    for view in range(P.shape[0]):
        if visible[n, view] != 0:
            M = mat3d([[P[view, i, j] for j in ti.static(range(3))] for i in ti.static(range(3))])
            inverse = M.inverse()
            centre = -(inverse @ vec3d(P[view, 0, 3], P[view, 1, 3], P[view, 2, 3]))
            ray = (inverse @ vec3d(pixels[n, view, 0], pixels[n, view, 1], 1.0)).normalized()
            projector = ti.Matrix.identity(ti.f64, 3) - ray.outer_product(ray)
            A += projector
            b += projector @ centre
    result = vec4d(0.0)
    if solvable(A):
        X = A.inverse() @ b
        result = vec4d(X[0], X[1], X[2], 1.0)
    return result


@ti.kernel
def triangulate_kernel(
    P: ti.types.ndarray(dtype=ti.f64, ndim=3),
    pixels: ti.types.ndarray(dtype=ti.f64, ndim=3),
    visible: ti.types.ndarray(dtype=ti.u8, ndim=2),
    method: ti.i32,
    iterations: ti.i32,
    out: ti.types.ndarray(dtype=ti.f64, ndim=2),
):
    for n in range(pixels.shape[0]):
        seen = 0
        for view in range(P.shape[0]):
            if visible[n, view] != 0:
                seen += 1
        X = vec3d(ti.math.nan, ti.math.nan, ti.math.nan)
        if seen >= 2:
            found = midpoint_point(P, pixels, visible, n) if method == MIDPOINT else linear_point(P, pixels, visible, n)
            if found[3] != 0.0:
                X = vec3d(found[0], found[1], found[2])
                if method == NONLINEAR:
                    for _ in range(iterations):
                        JtJ = mat3d(0.0)
                        Jtr = vec3d(0.0)
                        for view in range(P.shape[0]):
                            if visible[n, view] != 0:
                                p3 = vec3d(P[view, 2, 0], P[view, 2, 1], P[view, 2, 2])
                                w = p3.dot(X) + P[view, 2, 3]
                                if w == 0.0:
                                    w = 1.0
                                for coordinate in ti.static(range(2)):
                                    pc = vec3d(P[view, coordinate, 0], P[view, coordinate, 1], P[view, coordinate, 2])
                                    predicted = (pc.dot(X) + P[view, coordinate, 3]) / w
                                    row = (pc - predicted * p3) / w
                                    JtJ += row.outer_product(row)
                                    Jtr += row * (predicted - pixels[n, view, coordinate])
                        if solvable(JtJ):
                            X -= JtJ.inverse() @ Jtr
        for c in ti.static(range(3)):
            out[n, c] = X[c]


def score_hypotheses(models, x1, x2, kind, threshold, *, device="cpu"):
    counts = np.zeros(len(models), np.int32)
    costs = np.zeros(len(models), np.float64)
    if len(models) and len(x1):
        score_kernel(
            np.ascontiguousarray(models, np.float64),
            np.ascontiguousarray(x1, np.float64),
            np.ascontiguousarray(x2, np.float64),
            int(kind),
            float(threshold) ** 2,
            counts,
            costs,
        )
    return counts, costs


def triangulate(P, pixels, visible, method=LINEAR, iterations=10, *, device="cpu"):
    out = np.empty((len(pixels), 3), np.float64)
    if len(pixels):
        triangulate_kernel(
            np.ascontiguousarray(P, np.float64),
            np.ascontiguousarray(pixels, np.float64),
            np.ascontiguousarray(visible, np.uint8),
            int(method),
            int(iterations),
            out,
        )
    return out
